"""Scripted insertion: align above the socket, then descend with compliance.

Uses only the actor observation (fingertip pose and goal fingertip pose), so it is a policy like
any other: `scripted_insertion_action(env, state)` works on one state or a batch (leading axes).
The rotation error is commanded away each step and the lateral error `lateral_gain` times over
(the impedance loop alone leaves ~0.3 mm, enough to land on the rim of a 0.2 mm-clearance hole),
both clipped to the action range. Once the fingertip is within `align_tolerance` of the goal's
vertical line it pushes down by one action step (otherwise it holds its height, so a plug resting
on the rim slides instead of being pressed), which with the impedance controller is a compliant
push of about kp * action_scale_pos (5 N at the defaults) rather than a position command, so the
plug slides into the chamfer-free hole.
"""

import sys
import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import collision, pose, scene
from envs.insertion import default_config, make_env
from srsa_jax.config import add_override_option

ALIGN_TOLERANCE = 0.0003  # m; at 1 mm the plug landed on the rim of 0.5 mm-clearance holes
LATERAL_GAIN = 3.0  # x the error: cuts the impedance loop's ~0.3 mm steady-state lateral error
LIFT_ABOVE = 0.003  # m lateral error beyond which the plug rises a little while it aligns


def scripted_insertion_action(
    env, state, align_tolerance: float = ALIGN_TOLERANCE, lateral_gain: float = LATERAL_GAIN
) -> jax.Array:
    """(…, 6) actions in [-1, 1] from state.obs["state"] (…, 28)."""
    obs = state.obs["state"]
    cfg = env.config
    ft_pos, ft_quat = obs[..., 7:10], obs[..., 10:14]
    goal_pos, goal_quat = obs[..., 14:17], obs[..., 17:21]
    error = goal_pos - ft_pos
    lateral = jnp.linalg.norm(error[..., :2], axis=-1, keepdims=True)
    move_xy = lateral_gain * error[..., :2] / cfg.action_scale_pos
    aligned = lateral < align_tolerance
    descend = jnp.where(aligned, -1.0, jnp.where(lateral > LIFT_ABOVE, 0.3, 0.0))
    rot = pose.rotation_error(goal_quat, ft_quat) / cfg.action_scale_rot
    action = jnp.concatenate([move_xy, descend, rot], axis=-1)
    return jnp.clip(action, -1.0, 1.0)


class EpisodeTrace(struct.PyTreeNode):
    """What the episode runner records after every policy step, (T, B) each."""

    plug_spin: jax.Array  # rad/s
    active_contacts: jax.Array  # contacts inside their margin


def episode_trace(env, state) -> EpisodeTrace:
    d = state.pipeline_state
    return EpisodeTrace(env.plug_spin(d), jax.vmap(collision.active_contacts)(d))


_RUNNERS = {}


def episode_runner(env, policy=None, trace=episode_trace):
    """A jitted `run(keys (B, 2), task_indices (B,))`: B episodes of `policy(env, state)` (the
    scripted insertion by default), env e of task task_indices[e] reset from keys[e]; returns
    the final states and `trace(env, state)` (an `EpisodeTrace` by default) of every policy
    step."""
    policy = policy or scripted_insertion_action
    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)

    @jax.jit
    def run(keys, task_indices):
        def body(state, _):
            state = step(state, policy(env, state))
            return state, trace(env, state)

        return jax.lax.scan(body, reset(keys, task_indices), None, length=env.config.episode_length)

    return run


def runner(env, policy=None):
    """The one compiled rollout (`episode_runner`) of `env` and `policy` (the scripted insertion
    by default) that the scripted table and its diagnosis (srsa_jax.tools.diagnose) share: same
    program, so the same episodes end the same way in both."""
    key = (id(env), policy)
    if key not in _RUNNERS:  # keeps env alive so its id is not reused
        _RUNNERS[key] = (env, episode_runner(env, policy))
    return _RUNNERS[key][1]


def release_runners():
    """Frees the envs and compiled rollouts `runner` keeps (between the envs of a per-task run)."""
    _RUNNERS.clear()


@dataclass(frozen=True)
class EpisodeBatch:
    seed_offset: int  # the call's keys are split from PRNGKey(seed + seed_offset)
    task_indices: np.ndarray  # (envs a call,) the task of each env; padding repeats task 0
    episodes: int  # the first this many envs are real episodes, the rest padding

    def keys(self, seed: int) -> jax.Array:
        return jax.random.split(jax.random.PRNGKey(seed + self.seed_offset), len(self.task_indices))


def episode_batches(num_tasks: int, episodes: int, batch_size: int) -> list[EpisodeBatch]:
    """`episodes` episodes of each task, task by task, in calls of `batch_size` envs (fewer if
    that is all there are); the last call padded so every call has the same shape. Every tool
    that replays the scripted table's episodes (srsa_jax.tools.diagnose) takes them from here."""
    order = np.repeat(np.arange(num_tasks, dtype=np.int32), episodes)
    size = min(batch_size, len(order))
    out = []
    for start in range(0, len(order), size):
        chunk = order[start : start + size]
        padded = np.concatenate([chunk, np.zeros(size - len(chunk), dtype=chunk.dtype)])
        out.append(EpisodeBatch(start, padded, len(chunk)))
    return out


def insertion_success_table(
    task_ids,
    episodes: int = 32,
    seed: int = 0,
    config=None,
    batch_size: int = 256,
    progress: bool = False,
    per_task: bool = False,
    on_task=None,
    load_task=None,
) -> dict:
    """Scripted success rate per task id: {task_id: fraction of `episodes` episodes succeeded}.

    One multi-task env (one compile) runs every task's episodes side by side, `batch_size` envs
    at a time (the last batch padded, so every batch has the same shape). With `per_task`, each
    task gets its own env and compile instead: slower for many small tasks, but it keeps an
    AutoMate task's padding and memory to its own pieces (ten of them in one env exhausted 24 GB
    compiling on the CPU); `load_task(id)`, if given, builds each task only when its turn comes,
    and `on_task(rates so far)` is called after each task.
    """

    if per_task:
        rates = {}
        for k, task in enumerate(task_ids, 1):
            t0 = time.perf_counter()
            if load_task is not None:
                task = load_task(task)
            rates.update(
                insertion_success_table([task], episodes, seed, config, min(batch_size, episodes))
            )
            release_runners()  # the task's env and compiled rollout, before the next one
            if on_task is not None:
                on_task(rates)
            if progress:
                name = getattr(task, "id", task)
                print(
                    f"task {k}/{len(task_ids)} {name}: success {rates[name]:.3f} "
                    f"({time.perf_counter() - t0:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
        return rates
    return success_rates(make_env(list(task_ids), config), episodes, seed, batch_size, progress)


def success_rates(env, episodes: int, seed: int, batch_size: int, progress: bool = False) -> dict:
    """{task id: scripted success rate} of every task of `env`, `episodes` each (the table's
    episodes, in calls of `batch_size` envs)."""
    batches = episode_batches(env.num_tasks, episodes, batch_size)
    successes = []
    t0 = time.perf_counter()
    for done, batch in enumerate(batches, 1):
        state, _ = runner(env)(batch.keys(seed), jnp.asarray(batch.task_indices))
        successes.append(np.asarray(state.metrics["success"])[: batch.episodes])
        if progress:
            elapsed = time.perf_counter() - t0
            rate = float(np.concatenate(successes).mean())
            left = elapsed / done * (len(batches) - done)
            print(
                f"batch {done}/{len(batches)}: success so far {rate:.3f}, "
                f"{elapsed:.0f} s elapsed, about {left:.0f} s left",
                file=sys.stderr,
                flush=True,
            )
    # episode_batches runs each task's episodes one after another, in task order
    rates = np.concatenate(successes).reshape(env.num_tasks, episodes).mean(axis=1)
    return {t: float(rate) for t, rate in zip(env.task_ids, rates, strict=True)}


def task_details(task, config=None) -> dict:
    """The columns `--details` adds for `task` in its own scene: piece counts, the pieces'
    overlap along the insertion path (`scene.path_interference`) and the plug x socket pairs
    sent to the exact collision test (`scene.exact_mesh_pairs`)."""

    config = config or default_config()
    layout = scene.layout_for([task])
    pairs = len(task.plug_pieces) * len(task.socket_pieces)
    exact = scene.exact_mesh_pairs(config.physics, layout)
    interference = scene.path_interference(scene.build_scene(task, config, layout), task)
    return {
        "pieces": f"{len(task.plug_pieces)} x {len(task.socket_pieces)}",
        "path_interference_mm": round(1000 * interference, 3),
        "exact_pairs": f"all {pairs}" if exact == -1 else f"{exact} of {pairs}",
    }


def success_table_markdown(rates: dict, tasks, episodes: int, details: dict | None = None) -> str:
    """A markdown table of scripted success per task (tasks: Task objects keyed like rates);
    `details` ({task id: task_details(task)}) adds their columns."""
    extra = " plug x socket pieces | path interference mm | exact pairs |" if details else ""
    lines = [
        f"| task | source | clearance mm | depth mm |{extra} success | episodes |",
        "|---|---|---|---|" + ("---|---|---|" if details else "") + "---|---|",
    ]
    for task in tasks:
        rate = rates[task.id]
        cells = ""
        if details:
            d = details[task.id]
            cells = f" {d['pieces']} | {d['path_interference_mm']:.3f} | {d['exact_pairs']} |"
        lines.append(
            f"| {task.id} | {task.source} | {1000 * task.clearance:.2f} | "
            f"{1000 * task.insertion_depth:.1f} |{cells} {rate:.3f} | {episodes} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    """`python -m envs.scripted --tasks SET --episodes N [--out FILE.md]`: the per-task table."""
    import argparse
    import json

    from srsa_jax.config import apply_overrides
    from srsa_jax.io import atomic_write_text
    from srsa_jax.tasks import get_task, task_set

    parser = argparse.ArgumentParser(prog="python -m envs.scripted", description=main.__doc__)
    parser.add_argument("--tasks", default="procedural", help="task set or comma-separated ids")
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=0, help="envs a call (0: all episodes)")
    parser.add_argument(
        "--per-task", action="store_true",
        help="one env and compile per task (AutoMate tasks on a CPU)",
    )  # fmt: skip
    parser.add_argument(
        "--details", action="store_true",
        help="add piece counts, path interference and exact pairs (each task's own scene)",
    )  # fmt: skip
    parser.add_argument("--automate-dir", default=None)
    parser.add_argument("--out", default=None, help="write the markdown table here too")
    add_override_option(parser, "--set", "env config", "physics.ls_iterations=4")
    args = parser.parse_args(argv)
    config = apply_overrides(default_config(), args.set)
    ids = task_set(args.tasks, args.automate_dir)
    loaded, details = {}, ({} if args.details else None)

    def load_task(task_id):
        task = loaded[task_id] = get_task(task_id, args.automate_dir)
        if details is not None:
            details[task_id] = task_details(task, config)
        return task

    # per task, each task is loaded (an AutoMate task decomposed) when its turn comes, so the
    # table starts at once; together, one env needs them all first
    tasks = ids if args.per_task else [load_task(t) for t in ids]
    t0 = time.perf_counter()
    batch = args.batch or len(ids) * args.episodes

    def write_partial(rates):  # a killed per-task run keeps the tasks it finished
        if args.out:
            done = [loaded[t] for t in ids if t in rates]
            table = success_table_markdown(rates, done, args.episodes, details)
            atomic_write_text(args.out, table + "\n")

    rates = insertion_success_table(
        tasks, args.episodes, args.seed, config, batch, progress=True, per_task=args.per_task,
        on_task=write_partial, load_task=load_task,
    )  # fmt: skip
    tasks = [loaded[t] for t in ids]
    wall = time.perf_counter() - t0
    table = success_table_markdown(rates, tasks, args.episodes, details)
    wide = [t for t in tasks if t.clearance >= 0.0003 - 1e-9 and t.source == "procedural"]
    summary = {
        "tasks": len(tasks),
        "episodes_per_task": args.episodes,
        "mean_success": float(np.mean(list(rates.values()))),
        "procedural_clearance_ge_0.3mm_mean": (
            float(np.mean([rates[t.id] for t in wide])) if wide else None
        ),
        "tasks_below_0.9": [t for t, r in rates.items() if r < 0.9],
        "wall_s": round(wall, 1),
        "backend": jax.default_backend(),
        "overrides": args.set,
    }
    print(table)
    print(json.dumps(summary))
    if args.out:
        atomic_write_text(args.out, table + "\n\n" + json.dumps(summary) + "\n")
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m envs.scripted")
