"""One env-episode of the NaN sweep again, step by step: when its contact went deep, and which.

    python -m srsa_jax.tools.nan_replay --record results/bench/nan-sweep.json --group automate \
        --episode 3 --slot 1234 [--automate-dir DIR] [--cache DIR] [--json out.json]

The sweep draws an env slot's reset and actions from (seed, episode, slot) alone
(`nan_sweep.episode_draws`), so one env-episode that a GPU sweep lists under `deep_episodes`
reruns here, alone, on any backend: the group's env is rebuilt from the record (its tasks, batch,
episode length, seed and env overrides) and the slot's episode is stepped one policy step at a
time. Prints each step whose deepest contact is over --mm and the geom pair of that contact;
the last line compares the episode's deepest with the record's. Whether a CPU finds the depth a
GPU found tells a collider fault (both) from a numerical one (the GPU alone). `--save-state F`
also writes the state before the deepest step and its action; `--from-state F` runs only that
step, on another backend than the one that saved it if you like. Alone is not
bit-identical to inside the batch (other kernel shapes): on a CPU an AutoMate env's qpos alone
and in a batch of 8 stay within 1e-6 over 128 steps.
"""

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_save_npz, atomic_write_json, load_npz, read_json


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.nan_replay", description=__doc__.split("\n")[0]
    )
    p.add_argument("--record", type=Path, required=True, help="a nan-sweep.json")
    p.add_argument("--group", default="automate", help="procedural or automate")
    p.add_argument("--episode", type=int, default=None, help="with --slot; else the deepest listed")
    p.add_argument("--slot", type=int, default=None)
    p.add_argument("--mm", type=float, default=1.0, help="print the steps deeper than this")
    p.add_argument("--automate-dir", default=None)
    p.add_argument("--cache", type=Path, default=None, help="sets $SRSA_CACHE")
    p.add_argument("--json", type=Path, default=None, help="write every step's depth here")
    p.add_argument(
        "--save-state", type=Path, default=None, help="npz: the state before the deepest step"
    )
    p.add_argument(
        "--from-state", type=Path, default=None, help="run only the step a --save-state file holds"
    )
    return p.parse_args(argv)


def read_record(path: Path) -> dict:
    return read_json(path, "sweep record", "give the nan-sweep.json the sweep wrote")


def pick_episode(record: dict, group: str, episode, slot) -> dict:
    """The listed deep env-episode to replay: `episode` and `slot` when given (the listed entry
    if there is one), else the group's deepest listed one."""
    groups = record.get("groups", {})
    if group not in groups:
        raise SrsaError(f"--group {group!r}: the record has {', '.join(groups) or 'no group'}")
    listed = groups[group].get("deep_episodes", [])
    if (episode is None) != (slot is None):
        raise SrsaError("--episode and --slot go together; leave both out for the deepest listed")
    if episode is None:
        if not listed:
            raise SrsaError(f"the {group} group lists no deep env-episode; give --episode --slot")
        return max(listed, key=lambda e: e["depth_mm"])
    if not 0 <= slot < int(record["batch"]):
        raise SrsaError(f"--slot {slot}: the sweep's batch is {record['batch']}")
    for entry in listed:
        if entry["episode"] == episode and entry["slot"] == slot:
            return entry
    return {"episode": episode, "slot": slot, "task": None, "depth_mm": None}


def group_tasks(record: dict, group: str, automate_dir) -> list[str]:
    """The task ids of the record's `group`, in the sweep's order (not-swept ones left out)."""
    from srsa_jax.tools.nan_sweep import task_groups

    ids = dict(task_groups(record["task_set"], automate_dir)).get(group, [])
    skipped = set(record.get("not_swept", []))
    ids = [t for t in ids if t not in skipped]
    swept = int(record["groups"][group]["tasks"])
    if len(ids) != swept:
        raise SrsaError(
            f"the {group} group here has {len(ids)} tasks, the record's {swept}: give the "
            "--automate-dir the sweep read"
        )
    return ids


Step = tuple[bool, float, float, tuple[int, int]]  # non-finite, deepest m, overlap m, geom pair


def make_replay(env, batch: int, episode_length: int, seed: int):
    """fn(episode, slot, keep=False) -> [L + 1] Steps of that env-episode of a sweep of `batch`
    envs (its reset, then each policy step), and with `keep` also the host state before each
    step and its action ([L] each); fn.one_step(state, action) -> (state, Step) from a state of
    one env. One compile serves every slot."""
    import jax
    import jax.numpy as jnp

    from envs.rewards import constraint_depth
    from srsa_jax.tools import nan_sweep

    tasks = jnp.asarray(nan_sweep.slot_tasks(env, batch))
    check = nan_sweep.make_check(env, 1)

    def measured(state):
        nan, deepest, _, overlap = check(state)
        contact = state.pipeline_state._impl.contact
        depth = constraint_depth(contact.dist, contact.includemargin).reshape(-1)
        return nan[0], deepest[0], overlap[0], contact.geom.reshape(-1, 2)[depth.argmax()]

    def host(out) -> Step:
        n, d, o, pair = jax.device_get(out)
        return bool(n), float(d), float(o), (int(pair[0]), int(pair[1]))

    @jax.jit
    def reset(key, slot):
        reset_keys, _ = nan_sweep.episode_draws(key, batch, episode_length)
        state = jax.vmap(env.reset_task)(reset_keys[slot][None], tasks[slot][None])
        return state, measured(state)

    @jax.jit
    def step(state, action):
        state = jax.vmap(env.step)(state, action)
        return state, measured(state)

    def replay(episode: int, slot: int, keep: bool = False):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), episode)
        _, action_keys = nan_sweep.episode_draws(key, batch, episode_length)
        state, out = reset(key, slot)
        steps, states, actions = [host(out)], [], []
        for t in range(episode_length):
            action = nan_sweep.random_actions(action_keys[t], batch, env.action_size)[slot][None]
            if keep:
                states.append(jax.device_get(state))
                actions.append(np.asarray(action))
            state, out = step(state, action)
            steps.append(host(out))
        return (steps, states, actions) if keep else steps

    def one_step(state, action):
        state, out = step(state, jnp.asarray(action))
        return state, host(out)

    replay.one_step = one_step
    replay.template = lambda: jax.device_get(reset(jax.random.PRNGKey(0), 0)[0])
    return replay


def save_state(path: Path, state, action, meta: dict) -> None:
    """The env state before a step, its action and `meta`, as one npz (written atomically)."""
    import jax

    leaves = {f"leaf_{i:04d}": np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
    atomic_save_npz(path, action=np.asarray(action), meta=np.asarray(json.dumps(meta)), **leaves)


def load_state(path: Path, template):
    """(state, action, meta) that save_state wrote, in `template`'s structure (a state of the
    same env); SrsaError when it is missing, corrupt or saved from another env."""
    import jax

    fix = "write it again with --save-state"
    data = load_npz(path, "saved state", required=("action", "meta"), fix=fix)
    leaves = [data[k] for k in sorted(k for k in data if k.startswith("leaf_"))]
    reference = jax.tree.leaves(template)
    if [np.shape(x) for x in reference] != [x.shape for x in leaves]:
        raise SrsaError(
            f"--from-state {path} holds a state of another env ({len(leaves)} arrays against "
            f"{len(reference)}): give the record and group it was saved from"
        )
    state = jax.tree.unflatten(jax.tree.structure(template), leaves)
    return state, data["action"], json.loads(str(data["meta"]))


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.cache is not None:
        os.environ["SRSA_CACHE"] = str(args.cache.absolute())
    record = read_record(args.record)
    if args.from_state is None:
        entry = pick_episode(record, args.group, args.episode, args.slot)
    from srsa_jax.tasks import automate

    os.environ[automate.MAX_HOLE_OPENING_ENV] = "inf"  # as the sweep: every task's physics
    import jax

    import srsa_jax  # noqa: F401  (XLA flags before the backend starts)
    from envs.insertion import default_config, make_env
    from srsa_jax.config import apply_overrides
    from srsa_jax.tasks import get_task
    from srsa_jax.tools.nan_sweep import insertion_geoms, slot_tasks

    ids = group_tasks(record, args.group, args.automate_dir)
    config = apply_overrides(default_config(), record.get("env_overrides", []))
    env = insertion_geoms(make_env([get_task(t, args.automate_dir) for t in ids], config))
    replay = make_replay(
        env, int(record["batch"]), int(record["episode_length"]), int(record["seed"])
    )
    names = [env.mj_model.geom(i).name for i in range(env.mj_model.ngeom)]
    backend = jax.devices()[0].device_kind
    if args.from_state is not None:
        state, action, meta = load_state(args.from_state, replay.template())
        _, (nan, depth, overlap, pair) = replay.one_step(state, action)
        print(
            f"step {meta['step']} of episode {meta['episode']} slot {meta['slot']} "
            f"({meta['task']}) from {args.from_state} on {backend}: "
            f"{'NaN' if nan else f'{depth * 1e3:.3f} mm deep'}, {names[pair[0]]} x "
            f"{names[pair[1]]}, hull overlap {overlap * 1e3:.3f} mm; on {meta['backend']} it was "
            f"{meta['depth_mm']:.3f} mm"
        )
        return 0
    task = env.task_ids[slot_tasks(env, int(record["batch"]))[entry["slot"]]]
    print(
        f"replaying episode {entry['episode']} slot {entry['slot']} ({task}) of {args.record} "
        f"on {backend}",
        flush=True,
    )
    # the states are kept (brought to the host each step) only to save one of them
    keep = args.save_state is not None
    replayed = replay(entry["episode"], entry["slot"], keep=keep)
    steps, states, actions = replayed if keep else (replayed, None, None)
    for t, (nan, depth, overlap, pair) in enumerate(steps):
        if nan or depth * 1e3 > args.mm:
            what = "NaN" if nan else f"{depth * 1e3:.3f} mm deep"
            print(
                f"  step {t}: {what}, {names[pair[0]]} x {names[pair[1]]}, "
                f"hull overlap {overlap * 1e3:.3f} mm"
            )
    deepest_step = max(range(1, len(steps)), key=lambda t: steps[t][1])
    deepest = steps[deepest_step][1] * 1e3
    recorded = entry["depth_mm"]
    against = f"; the record has {recorded:.3f} mm" if recorded is not None else ""
    print(f"deepest {deepest:.3f} mm (step {deepest_step}) over {len(steps) - 1} steps{against}")
    summary = {**entry, "task": task, "backend": jax.default_backend()}
    if args.save_state is not None:
        meta = {**summary, "step": deepest_step, "depth_mm": round(deepest, 4)}
        save_state(args.save_state, states[deepest_step - 1], actions[deepest_step - 1], meta)
        print(f"the state before step {deepest_step} is in {args.save_state}")
    if args.json is not None:
        atomic_write_json(
            args.json,
            {
                **summary,
                "replayed_depth_mm": round(max(d for _, d, _, _ in steps) * 1e3, 4),
                "steps": [
                    {"nan": n, "depth_mm": round(d * 1e3, 4), "overlap_mm": round(o * 1e3, 4)}
                    for n, d, o, _ in steps
                ],
            },
        )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except SrsaError as e:
        sys.exit(f"nan_replay: {e}")
