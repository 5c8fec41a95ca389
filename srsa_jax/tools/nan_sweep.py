"""NaN and penetration sweep: random actions on every task of a set, `make bench-nan`.

Envs of one batch take the tasks in turn (env slot i runs task i mod T), each episode starts from
a fresh randomised reset and runs `episode_length` policy steps of uniform random actions in
[-1, 1]. After every policy step each env is checked: a state whose qpos or qvel is not finite
counts once per episode in `nan_count`; the deepest penetration is the deepest constraint depth
(mjx contact `includemargin - dist`, from the collision of the step's last substep) of a finite
state, as the reward's interpenetration term reads it: a socket piece eroded to restore the
clearance its convex hull takes from the hole (envs/scene.py, `erode_socket`) counts from its
eroded surface. It is also kept per pair kind (PAIR_KINDS: plug-socket, plug-finger,
finger-socket, table for a contact of the table with anything, other), and plug-socket hull
overlap (`-dist`, from the uneroded hulls) beside it.
Procedural and AutoMate tasks run as separate envs (the AutoMate ones have more convex pieces,
so sharing a scene layout would slow the procedural ones down), with the physics steps split by
task count. Writes <out>/nan-sweep.json: card, commit, date, tasks, steps (physics steps),
nan_count, max_penetration_mm, and per group the deepest per pair kind and the worst tasks; it is
rewritten after every group, with complete false until the last one.

AutoMate tasks not yet in the cache ($SRSA_CACHE) are decomposed first, in `--build-workers`
processes; every AutoMate task is swept, whatever its hole opening.
"""

import argparse
import datetime
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from srsa_jax import compile_cache, provenance
from srsa_jax.config import add_override_option, apply_overrides
from srsa_jax.errors import SrsaError

DEFAULT_GPU_STEPS = 100_000_000  # physics steps
DEFAULT_CPU_STEPS = 512
PENETRATION_LIMIT_MM = 1.0  # env-episodes deeper than this are counted apart
MAX_DEEP_LISTED = 200  # of them, listed by episode and slot for nan_replay
RESULT_FILE = "nan-sweep.json"
# Which geoms a contact joins: the table with anything, else the two sides' roles (finger: a pad)
PAIR_KINDS = ("plug-socket", "plug-finger", "finger-socket", "table", "other")
# What a contact's penetration is: its constraint depth (records without this key read -dist)
DEPTH = "includemargin - dist"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m srsa_jax.tools.nan_sweep", description=__doc__.split("\n")[0]
    )
    p.add_argument("--tasks", default="all", help="all (procedural + automate), a set or ids")
    p.add_argument(
        "--steps", type=float, default=None, help="physics steps in all (GPU 1e8, CPU 512)"
    )
    p.add_argument("--batch", type=int, default=None, help="envs a group (GPU 8192, CPU 4)")
    p.add_argument("--episode-length", type=int, default=None, help="policy steps an episode")
    p.add_argument("--minutes", type=float, default=None, help="stop a group's episodes then")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("results/bench"), help="writes nan-sweep.json")
    p.add_argument("--commit", default=None, help="recorded commit ($SRSA_COMMIT, else git's HEAD)")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="sweep every group again (default: keep the groups "
        "an earlier record in --out has with the same card and settings)",
    )
    p.add_argument("--automate-dir", default=None)
    p.add_argument("--build-workers", type=int, default=None, help="AutoMate builds in parallel")
    p.add_argument("--cache", type=Path, default=None, help="sets $SRSA_CACHE")
    add_override_option(p, "--set", "env config", "physics.iterations=2")
    when = p.add_mutually_exclusive_group()
    when.add_argument(
        "--build-only", action="store_true", help="decompose the missing AutoMate tasks, then stop"
    )
    when.add_argument(
        "--cached-only",
        action="store_true",
        help="sweep only the AutoMate tasks in the cache (the rest are listed as not swept)",
    )
    args = p.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return args


def task_groups(name: str, automate_dir) -> list[tuple[str, list[str]]]:
    """[(group name, task ids)]: "all" is the procedural set and the AutoMate set apart."""
    from srsa_jax.tasks import registry

    if name == "all":
        groups = [("procedural", registry.task_set("procedural"))]
        automate = registry.list_task_ids("automate", automate_dir)  # SrsaError if none
        return groups + [("automate", automate)]
    ids = registry.task_set(name, automate_dir)
    procedural = set(registry.task_set("procedural"))
    return [
        (group, members)
        for group, members in (
            ("procedural", [t for t in ids if t in procedural]),
            ("automate", [t for t in ids if t not in procedural]),
        )
        if members
    ]


def _build_one(args: tuple[str, str | None]) -> tuple[str, float]:
    from srsa_jax.tasks import automate

    asset_id, root = args
    start = time.perf_counter()
    automate.build_automate_task(asset_id, root)
    return asset_id, time.perf_counter() - start


def uncached_automate(ids: list[str], automate_dir) -> list[str]:
    """The AutoMate tasks of `ids` not in the cache yet."""
    from srsa_jax.tasks import automate

    missing = []
    for asset_id in ids:
        try:
            automate.build_automate_task(asset_id, automate_dir, cached_only=True)
        except SrsaError:
            missing.append(asset_id)
    return missing


def build_missing_automate(ids: list[str], automate_dir, workers: int | None, print_fn=print):
    """Decomposes the AutoMate tasks of `ids` not in the cache yet, in parallel processes."""
    import concurrent.futures
    import multiprocessing

    missing = uncached_automate(ids, automate_dir)
    if not missing:
        return
    workers = max(1, workers or os.cpu_count() or 1)
    print_fn(
        f"decomposing {len(missing)} AutoMate tasks not in the cache, {workers} at a time "
        "(coacd; tens of seconds to minutes each, once: later runs read the cache)"
    )
    root = None if automate_dir is None else str(automate_dir)
    start = time.perf_counter()
    context = multiprocessing.get_context("spawn")  # no fork of a process that may run jax
    # the lowest CPU priority: a build beside a training run must not slow its XLA compiles
    with concurrent.futures.ProcessPoolExecutor(
        workers, mp_context=context, initializer=os.nice, initargs=(19,)
    ) as pool:
        jobs = [pool.submit(_build_one, (asset_id, root)) for asset_id in missing]
        for done, job in enumerate(concurrent.futures.as_completed(jobs), 1):
            asset_id, seconds = job.result()
            elapsed = time.perf_counter() - start
            print_fn(
                f"  built {asset_id} in {seconds:.0f} s ({done}/{len(missing)}, {elapsed:.0f} s)"
            )


def pair_kinds(env) -> np.ndarray:
    """[num_geoms, num_geoms] index into PAIR_KINDS of a contact between two geoms."""
    roles = ("other", "plug", "socket", "finger", "table")
    role = np.zeros(env.num_geoms, np.int32)
    sides = (env.plug_geoms, env.socket_geoms, env.finger_geoms, env.table_geoms)
    for r, geoms in enumerate(sides, 1):
        role[list(geoms)] = r
    by_roles = np.full((len(roles),) * 2, PAIR_KINDS.index("other"), np.int32)
    for k, name in enumerate(PAIR_KINDS[:3]):
        a, b = (roles.index(side) for side in name.split("-"))
        by_roles[a, b] = by_roles[b, a] = k
    table = roles.index("table")
    by_roles[table, :] = by_roles[:, table] = PAIR_KINDS.index("table")
    return by_roles[role[:, None], role[None, :]]


def episode_draws(key, batch: int, episode_length: int):
    """(reset keys [B], action keys [L]) of the episode whose key is `key`: env slot b's reset
    and actions depend only on (key, batch, b), so nan_replay reruns one slot alone."""
    import jax

    key_reset, key_actions = jax.random.split(key)
    return jax.random.split(key_reset, batch), jax.random.split(key_actions, episode_length)


def random_actions(key, batch: int, action_size: int):
    """[B, A] uniform actions in [-1, 1] of one policy step."""
    import jax

    return jax.random.uniform(key, (batch, action_size), minval=-1.0, maxval=1.0)


def make_check(env, batch: int):
    """fn(batched state) -> (non-finite [B], deepest penetration [B] m, deepest by pair kind
    [B, K] m, deepest plug-socket hull overlap [B] m), zero where not finite; `env` has the
    geom facts of insertion_geoms."""
    import jax.numpy as jnp

    from envs.rewards import constraint_depth

    kinds = jnp.asarray(pair_kinds(env))

    def check(state):
        d = state.pipeline_state
        finite = jnp.isfinite(d.qpos).all(-1) & jnp.isfinite(d.qvel).all(-1)
        contact = d._impl.contact
        dist = contact.dist.reshape(batch, -1)
        depth = constraint_depth(dist, contact.includemargin.reshape(batch, -1))
        geom = contact.geom.reshape(batch, -1, 2)
        of_kind = kinds[geom[..., 0], geom[..., 1]][..., None] == jnp.arange(len(PAIR_KINDS))
        deepest = jnp.max(depth, axis=-1, initial=0.0)
        by_kind = jnp.max(jnp.where(of_kind, depth[..., None], 0.0), axis=1, initial=0.0)
        plug_socket = of_kind[..., PAIR_KINDS.index("plug-socket")]
        overlap = jnp.max(jnp.where(plug_socket, -dist, 0.0), axis=-1, initial=0.0)
        return (
            ~finite,
            jnp.where(finite, deepest, 0.0),
            jnp.where(finite[:, None], by_kind, 0.0),
            jnp.where(finite, overlap, 0.0),
        )

    return check


def make_episode(env, batch: int, episode_length: int):
    """jitted fn(key, task_index [B]) -> (nan [B] bool, penetration [B] m, penetration by pair
    kind [B, K] m (PAIR_KINDS), plug-socket hull overlap [B] m): one episode of random actions
    on `batch` envs on their tasks (`slot_tasks`). `env` has num_geoms and plug, socket, finger
    and table geoms (insertion_geoms). The task index is an argument, not a constant of the
    program: XLA would fold the per-task tables gathered by a constant index into [B, ...]
    constants (minutes of compile for the 100 AutoMate tasks)."""
    import jax
    import jax.numpy as jnp

    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)
    check = make_check(env, batch)

    @jax.jit
    def episode(key, task_index):
        reset_keys, action_keys = episode_draws(key, batch, episode_length)
        state = reset(reset_keys, task_index)

        def body(carry, key):
            state, (nan, *deepest) = carry
            state = step(state, random_actions(key, batch, env.action_size))
            nan_now, *deepest_now = check(state)
            deepest = [jnp.maximum(a, b) for a, b in zip(deepest, deepest_now, strict=True)]
            return (state, (nan | nan_now, *deepest)), None

        (_, worst), _ = jax.lax.scan(body, (state, check(state)), action_keys)
        return worst

    return episode


def slot_tasks(env, batch: int):
    """[B] int32: env slot i runs task i mod T."""
    return np.arange(batch, dtype=np.int32) % env.num_tasks


def sweep_group(
    env,
    steps: int,
    batch: int,
    episode_length: int,
    seed: int,
    minutes,
    print_fn,
    deep_mm: float = PENETRATION_LIMIT_MM,
):
    """Runs episodes until `steps` physics steps (or `minutes` of them, after the compile) are
    done; per-task results, and the first MAX_DEEP_LISTED env-episodes deeper than `deep_mm`
    as (episode, slot, task, depth) for nan_replay."""
    import jax

    physics_per_episode = batch * episode_length * env.n_substeps
    episodes = max(1, math.ceil(steps / physics_per_episode))
    episode = make_episode(env, batch, episode_length)
    t0 = time.perf_counter()
    key = jax.random.PRNGKey(seed)
    tasks_in = slot_tasks(env, batch)
    compiled = episode.lower(key, tasks_in).compile()
    compile_s = time.perf_counter() - t0
    print_fn(
        f"  compiled in {compile_s:.0f} s; {episodes} episodes of {physics_per_episode:,} steps"
    )
    nan_by_task = np.zeros(env.num_tasks, np.int64)
    pen_by_task = np.zeros(env.num_tasks)
    by_kind = np.zeros(len(PAIR_KINDS))
    hull_overlap = 0.0
    deep_by_task = np.zeros(env.num_tasks, np.int64)
    deep_listed = []
    done = 0
    start = time.perf_counter()
    for k in range(episodes):
        nan, pen, pen_kinds, overlap = jax.device_get(
            compiled(jax.random.fold_in(key, k), tasks_in)
        )
        hull_overlap = max(hull_overlap, float(overlap.max()))
        np.add.at(nan_by_task, tasks_in, nan.astype(np.int64))
        np.maximum.at(pen_by_task, tasks_in, pen)
        by_kind = np.maximum(by_kind, pen_kinds.max(axis=0))
        deep = pen * 1e3 > deep_mm
        np.add.at(deep_by_task, tasks_in, deep.astype(np.int64))
        for slot in np.flatnonzero(deep)[: max(0, MAX_DEEP_LISTED - len(deep_listed))]:
            deep_listed.append(
                {
                    "episode": k,
                    "slot": int(slot),
                    "task": env.task_ids[tasks_in[slot]],
                    "depth_mm": round(float(pen[slot]) * 1e3, 4),
                }
            )
        done += 1
        elapsed = time.perf_counter() - start
        if done == 1 or done == episodes or done % 10 == 0:
            rate = done * physics_per_episode / max(elapsed, 1e-9)
            print_fn(
                f"  episode {done}/{episodes}: {int(nan_by_task.sum())} NaN, deepest "
                f"{pen_by_task.max() * 1e3:.3f} mm, {rate:,.0f} physics steps/s"
            )
        if minutes is not None and elapsed >= 60.0 * minutes and done < episodes:
            print_fn(f"  stopped after {done} episodes: --minutes {minutes:g} reached")
            break
    by_pair = {n: round(float(m) * 1e3, 4) for n, m in zip(PAIR_KINDS, by_kind, strict=True)}
    return {
        "tasks": env.num_tasks,
        "steps": done * physics_per_episode,
        "stopped_by_minutes": done < episodes,
        "episodes": done * batch,
        "nan_count": int(nan_by_task.sum()),
        "max_penetration_mm": round(float(pen_by_task.max()) * 1e3, 4),
        "max_plug_socket_penetration_mm": by_pair["plug-socket"],
        "max_penetration_by_pair_mm": by_pair,
        "max_plug_socket_hull_overlap_mm": round(hull_overlap * 1e3, 4),
        "episodes_over_1mm": int(deep_by_task.sum()),
        "episodes_over_1mm_by_task": {
            t: int(n) for t, n in zip(env.task_ids, deep_by_task, strict=True) if n
        },
        "deep_episodes": deep_listed,
        "compile_s": round(compile_s, 1),
        "run_s": round(time.perf_counter() - start, 1),
        "nan_by_task": {t: int(n) for t, n in zip(env.task_ids, nan_by_task, strict=True) if n},
        "deepest_tasks_mm": {
            env.task_ids[i]: round(float(pen_by_task[i]) * 1e3, 4)
            for i in np.argsort(-pen_by_task)[:5]
        },
    }


def insertion_geoms(env):
    """`env` (an InsertionEnv) with the geom facts make_episode reads."""
    from envs import panda, scene

    env.num_geoms = int(env.mj_model.ngeom)
    env.plug_geoms, env.socket_geoms = env.index.plug_geoms, env.index.socket_geoms
    env.finger_geoms = tuple(env.mj_model.geom(name).id for name in panda.PAD_GEOMS)
    env.table_geoms = (env.mj_model.geom(scene.TABLE_GEOM).id,)
    return env


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.cache is not None:
        os.environ["SRSA_CACHE"] = str(args.cache.absolute())
    from srsa_jax.tasks import automate

    os.environ[automate.MAX_HOLE_OPENING_ENV] = "inf"  # the sweep is about the physics of all

    def say(line):
        print(line, flush=True)

    if args.build_only:  # no accelerator is touched: it can run beside a sweep
        for name, ids in task_groups(args.tasks, args.automate_dir):
            if name == "automate":
                build_missing_automate(ids, args.automate_dir, args.build_workers, say)
        say("the AutoMate tasks are in the cache; run again without --build-only to sweep")
        return 0
    compile_cache.enable()
    import jax

    import srsa_jax  # noqa: F401  (XLA flags before the backend starts)
    from envs.insertion import default_config, make_env
    from srsa_jax.io import atomic_write_json, atomic_write_text
    from srsa_jax.tasks import get_task

    on_cpu = jax.default_backend() == "cpu"
    steps = int(
        args.steps
        if args.steps is not None
        else (DEFAULT_CPU_STEPS if on_cpu else DEFAULT_GPU_STEPS)
    )
    batch = args.batch or (4 if on_cpu else 8192)
    if steps <= 0 or batch <= 0:
        raise SrsaError("--steps and --batch must be positive")
    config = apply_overrides(default_config(), args.set)
    episode_length = args.episode_length or (8 if on_cpu else int(config.episode_length))
    groups = task_groups(args.tasks, args.automate_dir)
    total_tasks = sum(len(ids) for _, ids in groups)
    device = jax.devices()[0]
    say(
        f"NaN sweep: {total_tasks} tasks, {steps:,} physics steps, batch {batch}, "
        f"{episode_length}-step episodes, on {device.device_kind}"
    )
    not_swept: list[str] = []
    swept = []
    for name, ids in groups:
        if name == "automate" and args.cached_only:
            not_swept = uncached_automate(ids, args.automate_dir)
            ids = [t for t in ids if t not in set(not_swept)]
            if not_swept:
                say(f"{len(not_swept)} AutoMate tasks not in the cache are not swept")
        elif name == "automate":
            build_missing_automate(ids, args.automate_dir, args.build_workers, say)
        if ids:
            swept.append((name, ids))
    results = {}
    swept_tasks = sum(len(ids) for _, ids in swept)
    if not swept:
        raise SrsaError("no task to sweep: --tasks names none, or none is in the cache")
    path = args.out.absolute() / RESULT_FILE
    kept = {} if args.fresh else earlier_groups(path, args, device, steps, batch, episode_length)
    args.commit = args.commit or provenance.commit()
    for name, ids in swept:
        if name in kept and kept[name]["tasks"] == len(ids):
            results[name] = kept[name]
            say(f"{name}: kept from {path} (commit {kept[name].get('commit')}); --fresh redoes it")
        else:
            t0 = time.perf_counter()
            env = insertion_geoms(make_env([get_task(t, args.automate_dir) for t in ids], config))
            say(
                f"{name}: {len(ids)} tasks, env built in {time.perf_counter() - t0:.0f} s; "
                "compiling reset and step (minutes on a CPU, about a minute on a GPU)"
            )
            build_s = round(time.perf_counter() - t0, 1)
            share = max(1, round(steps * len(ids) / swept_tasks))
            group = sweep_group(env, share, batch, episode_length, args.seed, args.minutes, say)
            group.update(env_build_s=build_s, commit=args.commit)
            group["date"] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")
            results[name] = group
        result = sweep_record(results, args, device, steps, batch, episode_length, not_swept)
        result["complete"] = len(results) == len(swept)
        atomic_write_json(path, result)  # after every group: a later kill keeps the groups done
        atomic_write_text(path.with_suffix(".md"), markdown(result))
    say(
        f"{result['steps']:,} physics steps over {result['tasks']} tasks: "
        f"{result['nan_count']} NaN, deepest penetration {result['max_penetration_mm']:.3f} mm; "
        f"{path}"
    )
    return 0


def earlier_groups(path: Path, args, device, steps, batch, episode_length) -> dict:
    """Groups of an earlier record at `path` swept with the same card and settings (a sweep
    continues over calls: the groups done are kept, the rest run; one --minutes stopped short
    runs again)."""
    from srsa_jax.io import read_json

    if not path.is_file():
        return {}
    record = read_json(path, "NaN sweep record", "delete it or pass --fresh")
    record.setdefault("seed", 0)  # a record from before the seed was written: the default seed
    same = sweep_settings(args, device, steps, batch, episode_length)
    if any(record.get(k) != v for k, v in same.items()):
        return {}
    groups = record.get("groups", {})
    return {n: g for n, g in groups.items() if not g.get("stopped_by_minutes")}


def sweep_settings(args, device, steps, batch, episode_length) -> dict:
    """What a sweep's groups depend on: a record's groups serve a later sweep that has these."""
    from envs import scene

    return {
        "card": device.device_kind,
        "task_set": args.tasks,
        "steps_requested": steps,
        "batch": batch,
        "episode_length": episode_length,
        "env_overrides": list(args.set),
        "seed": args.seed,
        "scene": scene.SCENE_VERSION,
        "depth": DEPTH,
    }


def _short_note(record: dict) -> str:
    """Names the groups that --minutes stopped short of their share of the steps."""
    short = [n for n, g in record.get("groups", {}).items() if g.get("stopped_by_minutes")]
    if not short:
        return ""
    return (
        f" {record['steps_requested']:,} were asked for; --minutes stopped "
        f"{', '.join(short)} short of its share."
    )


def markdown(record: dict) -> str:
    """The record as a table, one row a group."""
    lines = [
        f"# NaN and penetration sweep ({record['tasks']} tasks)",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`"
        + ("" if record.get("complete", True) else " (not complete: groups still to come)"),
        "",
        f"{record['steps']:,} physics steps of uniform random actions, batch {record['batch']}, "
        f"{record['episode_length']}-step episodes: **{record['nan_count']} NaN, deepest "
        f"penetration {record['max_penetration_mm']:.3f} mm** (plug into socket "
        f"{record['max_plug_socket_penetration_mm']:.3f} mm); {record['episodes_over_1mm']} "
        f"env-episodes deeper than {PENETRATION_LIMIT_MM:g} mm." + _short_note(record),
        "",
        "| group | tasks | physics steps | NaN | deepest (mm) | deepest by pair (mm) | deepest "
        "tasks (mm) | physics steps/s | env build s | compile s | commit, date |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, g in record["groups"].items():
        worst = sorted(g["deepest_tasks_mm"].items(), key=lambda kv: -kv[1])[:3]
        deepest = ", ".join(f"{t} {mm:.3f}" for t, mm in worst)
        pairs = g.get("max_penetration_by_pair_mm", {})  # absent from records before it
        by_pair = ", ".join(f"{k} {mm:.3f}" for k, mm in pairs.items() if mm > 0) or "-"
        if "max_plug_socket_hull_overlap_mm" in g:
            by_pair += f" (plug-socket hull overlap {g['max_plug_socket_hull_overlap_mm']:.3f})"
        rate = g["steps"] / max(g["run_s"], 1e-9)
        lines.append(
            f"| {name} | {g['tasks']} | {g['steps']:,} | {g['nan_count']} | "
            f"{g['max_penetration_mm']:.3f} | {by_pair} | {deepest} | {rate:,.0f} | "
            f"{g.get('env_build_s', '-')} | {g['compile_s']} | "
            f"{g.get('commit', record['commit'])}, {g.get('date', record['date'][:10])} |"
        )
    deep = {}  # absent from records before it
    for g in record["groups"].values():
        deep.update(g.get("episodes_over_1mm_by_task", {}))
    if deep:
        most = sorted(deep.items(), key=lambda kv: -kv[1])
        listed = ", ".join(f"{t} {n}" for t, n in most[:12])
        more = f" and {len(most) - 12} more" if len(most) > 12 else ""
        lines += [
            "",
            f"Env-episodes deeper than {PENETRATION_LIMIT_MM:g} mm by task: {listed}{more}.",
        ]
    if record.get("not_swept"):
        lines += ["", f"Not swept (not in the cache): {', '.join(record['not_swept'])}."]
    return "\n".join(lines) + "\n"


def sweep_record(results, args, device, steps, batch, episode_length, not_swept) -> dict:
    """The nan-sweep.json record of the groups swept so far."""
    import jax

    return {
        **sweep_settings(args, device, steps, batch, episode_length),
        "backend": jax.default_backend(),
        "commit": args.commit,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "tasks": sum(r["tasks"] for r in results.values()),
        "command": "python -m srsa_jax.tools.nan_sweep " + " ".join(args.argv),
        "steps": sum(r["steps"] for r in results.values()),
        "nan_count": sum(r["nan_count"] for r in results.values()),
        "max_penetration_mm": max(r["max_penetration_mm"] for r in results.values()),
        "max_plug_socket_penetration_mm": max(
            r["max_plug_socket_penetration_mm"] for r in results.values()
        ),
        "episodes_over_1mm": sum(r["episodes_over_1mm"] for r in results.values()),
        "groups": results,
        "not_swept": not_swept,
    }


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(lambda: main(sys.argv[1:]), "python -m srsa_jax.tools.nan_sweep")
