"""Scripted disassembly demonstrations (paper A.4.1): lift the grasped plug out of its socket and
carry it to a random pose, recording the path for the dynamics and action features.

A trajectory starts from the assembled, grasped state (the env's reset with
`reset.start_inserted_fraction = 1`) and follows waypoints through the env's own action interface,
so every action is a valid policy action: a lift along the socket axis, then a move to a random
pose above it (smoothstep in time, then hold). Step t holds the state before action a_t and a_t.
A trajectory is kept when the plug is clear of the socket and held at its end and every number
is finite. A task where fewer clear (a deep, tight or sticky fit the arm lifts too slowly) is
filled up with its held paths that ended highest, and its `.json` counts them as `uncleared`.
Output: `<dataset_dir>/<task_id>.npz` (fingertip pose, joints, action, plug and socket poses,
world frame, quaternions wxyz with w >= 0) and its `.json`; tasks whose `.npz` exists are
skipped (resumable).
"""

import dataclasses
import math
import time
import zlib
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from envs import controller as ctl
from envs import insertion, pose
from envs.disassembly_plan import (  # noqa: F401  (re-exported: the plan is part of this API)
    FORMAT,
    TRAJECTORY_KEYS,
    DisassemblyPlan,
    _smoothstep,
    lift_distance,
    load_disassembly,
    plan_config,
    sample_plan,
    waypoint,
)
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_save_npz, atomic_write_json
from srsa_jax.progress import format_duration


def default_config() -> ml_collections.ConfigDict:
    cfg = plan_config()
    cfg.env = disassembly_env_config()
    return cfg


def disassembly_env_config(
    base: ml_collections.ConfigDict | None = None,
) -> ml_collections.ConfigDict:
    """The insertion env config with the assembled start and room to carry the plug away."""
    cfg = ml_collections.ConfigDict(
        (base if base is not None else insertion.default_config()).to_dict()
    )
    cfg.reset.start_inserted_fraction = 1.0
    # The env keeps its target within target_box of the goal (the assembled fingertip pose);
    # the lift (up to ~0.2 m for the deepest AutoMate parts) plus the random pose goes beyond.
    cfg.target_box = 1.0
    return cfg


# ----------------------------------------------------------------------------- the scripted path


class Trajectory(struct.PyTreeNode):
    """Recorded steps of a batch; leading axes (..., T)."""

    fingertip_pos: jax.Array  # (..., T, 3)
    fingertip_quat: jax.Array  # (..., T, 4) wxyz, w >= 0
    joint_pos: jax.Array  # (..., T, 7)
    action: jax.Array  # (..., T, 6)
    plug_pose: jax.Array  # (..., T, 7)


class Outcome(struct.PyTreeNode):
    """Per-trajectory verdicts; leading axes (...)."""

    cleared: jax.Array  # bool: plug above depth + margin at the end
    cleared_at_lift: jax.Array  # bool: already clear at the end of the lift phase
    held: jax.Array  # bool: plug still in the hand at the end
    finite: jax.Array  # bool: no NaN/inf recorded
    success: jax.Array  # bool: all three
    final_height: jax.Array  # m, plug origin above its assembled height, socket frame
    socket_pose: jax.Array  # (..., 7)


def _norm_clip(x: jax.Array) -> jax.Array:
    """x scaled down as a whole so its largest component is at most 1 in magnitude."""
    return x / jnp.maximum(1.0, jnp.max(jnp.abs(x)))


def disassembly_action(
    env_config: ml_collections.ConfigDict,
    fingertip_pos: jax.Array,
    fingertip_quat: jax.Array,
    plan: DisassemblyPlan,
    t: jax.Array,
    cfg: ml_collections.ConfigDict,
) -> jax.Array:
    """(6,) action in [-1, 1] towards the waypoint of step t."""
    target_pos, target_quat = waypoint(plan, t, cfg)
    move = cfg.position_gain * (target_pos - fingertip_pos) / env_config.action_scale_pos
    turn = (
        cfg.rotation_gain
        * pose.rotation_error(target_quat, fingertip_quat)
        / env_config.action_scale_rot
    )
    return jnp.clip(jnp.concatenate([_norm_clip(move), _norm_clip(turn)]), -1.0, 1.0)


def _plug_in_hand(ft_pos, ft_quat, plug_pos):
    """Plug position in the fingertip frame."""
    return pose.quat_rotate(pose.quat_conj(ft_quat), plug_pos - ft_pos)


class _Carry(struct.PyTreeNode):
    state: object  # brax State
    cleared_at_lift: jax.Array


def make_rollout(env: insertion.InsertionEnv, cfg: ml_collections.ConfigDict) -> Callable:
    """jitted fn(keys (B, 2), task_indices (B,)) -> (Trajectory (B, T, ...), Outcome (B,)).

    One vmapped scan over all B trajectories; the env's config must start assembled
    (`disassembly_env_config`).
    """
    if float(env.config.reset.start_inserted_fraction) != 1.0:
        raise SrsaError(
            "disassembly needs the assembled start: build the env with "
            "envs.disassembly.disassembly_env_config() (reset.start_inserted_fraction=1)"
        )
    if not 0 < cfg.lift_steps < cfg.steps:
        raise SrsaError(
            f"lift_steps={cfg.lift_steps} must lie strictly between 0 and steps={cfg.steps}"
        )
    env_cfg = env.config
    robot = env.index.robot

    def one(key, task_index):
        reset_rng, plan_rng = jax.random.split(key)
        state = env.reset_task(reset_rng, task_index)
        d = state.pipeline_state
        ft_pos, ft_quat = ctl.fingertip_pose(d, robot)
        plug_pos0, _ = env.plug_pose(d)
        in_hand0 = _plug_in_hand(ft_pos, ft_quat, plug_pos0)
        depth = env.task_data.insertion_depth[task_index]
        plan = sample_plan(plan_rng, ft_pos, ft_quat, depth, cfg)
        clear_height = depth + cfg.clear_margin

        def body(carry, t):
            d = carry.state.pipeline_state
            pos, quat = ctl.fingertip_pose(d, robot)
            plug_pos, plug_quat = env.plug_pose(d)
            action = disassembly_action(env_cfg, pos, quat, plan, t, cfg)
            record = Trajectory(
                fingertip_pos=pos,
                fingertip_quat=pose.canonical_quat(quat, pose.FINGERTIP_DOWN_QUAT),
                joint_pos=d.qpos[:7],
                action=action,
                plug_pose=jnp.concatenate([plug_pos, pose.canonical_quat(plug_quat)]),
            )
            state = env.step(carry.state, action)
            at_lift_end = t == cfg.lift_steps - 1
            cleared = jnp.where(
                at_lift_end, state.metrics["plug_height"] > clear_height, carry.cleared_at_lift
            )
            return _Carry(state=state, cleared_at_lift=cleared), record

        carry, traj = jax.lax.scan(
            body, _Carry(state=state, cleared_at_lift=jnp.bool_(False)), jnp.arange(cfg.steps)
        )
        d = carry.state.pipeline_state
        pos, quat = ctl.fingertip_pose(d, robot)
        plug_pos, _ = env.plug_pose(d)
        slip = jnp.linalg.norm(_plug_in_hand(pos, quat, plug_pos) - in_hand0)
        final_height = carry.state.metrics["plug_height"]
        cleared = final_height > clear_height
        held = slip < cfg.hold_tolerance
        finite = jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(traj)])
        ) & jnp.isfinite(slip)
        info = carry.state.info
        outcome = Outcome(
            cleared=cleared,
            cleared_at_lift=carry.cleared_at_lift,
            held=held,
            finite=finite,
            success=cleared & held & finite,
            final_height=final_height,
            socket_pose=jnp.concatenate([info["socket_pos"], info["socket_quat"]]),
        )
        return traj, outcome

    return jax.jit(jax.vmap(one))


# ----------------------------------------------------------------------------- collection


@dataclasses.dataclass
class TaskProgress:
    """What `collect_disassembly` reports after each task (for the CLI's progress lines)."""

    task_id: str
    done: int
    total: int
    kept: int
    attempted: int
    seconds: float
    eta_seconds: float | None
    skipped: bool
    uncleared: int = 0  # of the kept, held paths whose plug did not clear the socket

    def line(self) -> str:
        """`[done/total] task: kept K of N (R%) in M:SS; ~H:MM:SS left`."""
        left = "" if self.eta_seconds is None else f"; ~{format_duration(self.eta_seconds)} left"
        short = (
            f", {self.uncleared} of them uncleared (the plug stays in the socket: its highest "
            "held paths)"
            if self.uncleared
            else ""
        )
        return (
            f"[{self.done}/{self.total}] {self.task_id}: kept {self.kept} of {self.attempted} "
            f"({self.kept / max(1, self.attempted):.0%}){short} in "
            f"{format_duration(self.seconds)}{left}"
        )


def _task_key(seed: int, task_id: str) -> jax.Array:
    """Per-task key independent of the task list and its order (so resumes draw the same)."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(task_id.encode()) & 0x7FFFFFFF)


def _resolve_config(config, num_trajectories: int, steps: int) -> ml_collections.ConfigDict:
    cfg = ml_collections.ConfigDict((config if config is not None else default_config()).to_dict())
    if steps != cfg.steps:
        # Keep the lift's share of the trajectory.
        cfg.lift_steps = max(1, int(round(cfg.lift_steps * steps / cfg.steps)))
        cfg.steps = int(steps)
    if num_trajectories < 1:
        raise SrsaError(f"num_trajectories={num_trajectories}: ask for at least 1")
    if steps < 2:
        raise SrsaError(f"steps={steps}: a trajectory needs at least 2 steps")
    return cfg


def envs_per_task(num_trajectories: int, cfg: ml_collections.ConfigDict) -> int:
    return int(math.ceil(num_trajectories * max(1.0, float(cfg.oversample))))


def collect_disassembly(
    task_ids: Sequence[str],
    out_dir,
    num_trajectories: int = 100,
    steps: int = 128,
    seed: int = 0,
    config: ml_collections.ConfigDict | None = None,
    progress: Callable[[TaskProgress], None] | None = None,
    env: insertion.InsertionEnv | None = None,
) -> dict[str, Path]:
    """Collects and saves `num_trajectories` successful disassembly paths of `steps` steps for
    every task; returns {task_id: npz path} of every task present afterwards (skipped ones too).

    One multi-task env (one compile) serves all tasks; `config.tasks_per_call` tasks run side by
    side in one call. `env` may be passed to reuse a compiled env built with
    `disassembly_env_config()` holding all of `task_ids`.
    """
    cfg = _resolve_config(config, num_trajectories, steps)
    out_dir = Path(out_dir)
    task_ids = list(dict.fromkeys(task_ids))
    if not task_ids:
        raise SrsaError("collect_disassembly: no task ids given")
    paths = {tid: out_dir / f"{tid}.npz" for tid in task_ids}
    pending = [tid for tid in task_ids if not paths[tid].is_file()]
    result = {tid: p for tid, p in paths.items() if p.is_file()}
    done = len(result)
    if progress is not None:
        for tid in task_ids:
            if tid in result:
                progress(TaskProgress(tid, done, len(task_ids), -1, 0, 0.0, None, True))
    if not pending:
        return result

    if env is None:
        env = insertion.make_env(pending, cfg.env)
    missing = [tid for tid in pending if tid not in env.task_ids]
    if missing:
        raise SrsaError(f"the env passed to collect_disassembly lacks tasks {missing[:3]}")
    rollout = make_rollout(env, cfg)
    per_task = envs_per_task(num_trajectories, cfg)
    group = int(cfg.tasks_per_call) or (1 if jax.default_backend() == "cpu" else 64)
    group = max(1, min(group, len(pending)))
    started = time.perf_counter()
    finished = 0

    for first in range(0, len(pending), group):
        chunk = pending[first : first + group]
        t0 = time.perf_counter()
        kept = {tid: [] for tid in chunk}
        spare = dict.fromkeys(chunk)  # the highest held, uncleared paths so far
        attempted = dict.fromkeys(chunk, 0)
        outcomes = {tid: [] for tid in chunk}
        for round_index in range(int(cfg.max_rounds)):
            short = [tid for tid in chunk if _count(kept[tid]) < num_trajectories]
            if not short:
                break
            # Pad to the chunk's full size so every call has one shape (one compile).
            slots = short + [short[-1]] * (group - len(short))
            keys, indices = [], []
            for tid in slots:
                task_key = jax.random.fold_in(_task_key(seed, tid), round_index)
                keys.append(jax.random.split(task_key, per_task))
                indices.append(np.full(per_task, env.task_ids.index(tid), np.int32))
            traj, outcome = rollout(jnp.concatenate(keys), jnp.asarray(np.concatenate(indices)))
            traj = jax.tree.map(np.asarray, jax.device_get(traj))
            outcome = jax.tree.map(np.asarray, jax.device_get(outcome))
            for k, tid in enumerate(short):
                sl = slice(k * per_task, (k + 1) * per_task)
                ok = outcome.success[sl]
                attempted[tid] += per_task
                kept[tid].append(
                    {
                        "traj": jax.tree.map(lambda x, sl=sl, ok=ok: x[sl][ok], traj),
                        "socket_pose": outcome.socket_pose[sl][ok],
                    }
                )
                outcomes[tid].append(jax.tree.map(lambda x, sl=sl: x[sl], outcome))
                rest = outcome.held[sl] & outcome.finite[sl] & ~ok
                spare[tid] = _highest(
                    spare[tid],
                    {
                        "traj": jax.tree.map(lambda x, sl=sl, r=rest: x[sl][r], traj),
                        "socket_pose": outcome.socket_pose[sl][rest],
                        "height": outcome.final_height[sl][rest],
                    },
                    num_trajectories,
                )
        seconds = time.perf_counter() - t0
        uncleared = {}
        for tid in chunk:
            missing = num_trajectories - _count(kept[tid])
            uncleared[tid] = 0
            if missing > 0 and spare[tid] is not None and len(spare[tid]["height"]):
                fill = jax.tree.map(lambda x, m=missing: x[:m], spare[tid])
                uncleared[tid] = len(fill["height"])
                kept[tid].append({"traj": fill["traj"], "socket_pose": fill["socket_pose"]})
        for tid in chunk:
            path = _save_task(
                out_dir, tid, kept[tid], outcomes[tid], attempted[tid], num_trajectories, cfg,
                seed, env, seconds / len(chunk), uncleared[tid],
            )  # fmt: skip
            if path is not None:
                result[tid] = path
            finished += 1
            done += 1
            elapsed = time.perf_counter() - started
            eta = elapsed / finished * (len(pending) - finished)
            if progress is not None:
                n_kept = min(num_trajectories, _count(kept[tid]))
                progress(
                    TaskProgress(
                        tid, done, len(task_ids), n_kept, attempted[tid], seconds / len(chunk),
                        eta, False, uncleared[tid],
                    )
                )  # fmt: skip
    return result


def _count(kept: list[dict]) -> int:
    return sum(len(k["socket_pose"]) for k in kept)


def _highest(best: dict | None, new: dict, n: int) -> dict:
    """The `n` paths of `best` and `new` whose plug ended highest (dicts of arrays with a
    leading path axis and a "height" entry)."""
    both = new if best is None else jax.tree.map(lambda a, b: np.concatenate([a, b]), best, new)
    order = np.argsort(-both["height"], kind="stable")[:n]
    return jax.tree.map(lambda x: x[order], both)


def _save_task(
    out_dir: Path,
    task_id,
    kept,
    outcomes,
    attempted,
    num_trajectories,
    cfg,
    seed,
    env,
    seconds,
    uncleared=0,
) -> Path | None:
    """Writes `<task_id>.json` then `<task_id>.npz` (the npz marks the task done)."""
    arrays = {
        key: np.concatenate([getattr(k["traj"], key) for k in kept])[:num_trajectories]
        for key in TRAJECTORY_KEYS
    }
    socket_pose = np.concatenate([k["socket_pose"] for k in kept])[:num_trajectories]
    n = int(arrays["action"].shape[0])
    summary = {
        "format": FORMAT,
        "task_id": task_id,
        "trajectories": n,
        "requested": int(num_trajectories),
        "complete": n >= num_trajectories,
        "attempted": int(attempted),
        "succeeded": int(sum(int(o.success.sum()) for o in outcomes)),
        "cleared": int(sum(int(o.cleared.sum()) for o in outcomes)),
        "cleared_at_lift": int(sum(int(o.cleared_at_lift.sum()) for o in outcomes)),
        "uncleared": int(uncleared),
        "held": int(sum(int(o.held.sum()) for o in outcomes)),
        "finite": int(sum(int(o.finite.sum()) for o in outcomes)),
        "steps": int(cfg.steps),
        "seed": int(seed),
        "seconds": round(float(seconds), 3),
        "lift_distance_m": float(
            lift_distance(env.task_data.insertion_depth[env.task_ids.index(task_id)], cfg)
        ),
        "policy_dt_s": float(env.dt),
        "settings": {k: v for k, v in cfg.to_dict().items() if k != "env"},
        "env_config": cfg.env.to_dict(),
        "arrays": {k: list(v.shape) for k, v in arrays.items()},
    }
    summary["success_fraction"] = summary["succeeded"] / max(1, summary["attempted"])
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / f"{task_id}.json", summary)
    if n == 0:
        return None
    path = out_dir / f"{task_id}.npz"
    atomic_save_npz(
        path,
        **{k: v.astype(np.float32) for k, v in arrays.items()},
        socket_pose=socket_pose.astype(np.float32),
    )
    return path
