"""The scripted disassembly plan: waypoints that lift a plug out of its socket and carry it to a
random pose, and the saved demonstration files (envs.disassembly records them through the env)."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import struct

from envs import pose
from srsa_jax.errors import SrsaError
from srsa_jax.io import load_npz

TRAJECTORY_KEYS = ("fingertip_pos", "fingertip_quat", "joint_pos", "action", "plug_pose")
FORMAT = "srsa_jax.disassembly/1"


def plan_config() -> ml_collections.ConfigDict:
    """The plan's and the collection's settings (envs.disassembly.default_config adds the env)."""
    cfg = ml_collections.ConfigDict()
    cfg.steps = 128  # policy steps a trajectory
    cfg.lift_steps = 64  # of which the lift
    cfg.move_fraction = 0.8  # of each phase spent moving; the rest holds the waypoint
    cfg.lift_factor = 3.0
    cfg.lift_extra = 0.02  # m: lift at least insertion depth + this
    cfg.goal_height = 0.05  # m above the lifted pose
    cfg.goal_position_noise = 0.05  # m, +- per axis
    cfg.goal_rotation_noise_deg = 10.0  # +- per world axis
    cfg.position_gain = 1.0
    cfg.rotation_gain = 1.0
    cfg.clear_margin = 0.001  # m above the insertion depth counts as cleared
    cfg.hold_tolerance = 0.01  # m the plug may slip in the hand and still count as held
    cfg.oversample = 1.28  # envs per trajectory wanted (128 envs for 100 trajectories)
    cfg.max_rounds = 3  # rollouts per task at most while successes are short
    # Tasks rolled out side by side in one call; 0 = automatic (1 on CPU, 64 on an accelerator,
    # i.e. 8192 envs for 100 trajectories a task).
    cfg.tasks_per_call = 0
    return cfg


class DisassemblyPlan(struct.PyTreeNode):
    """Waypoints of one trajectory (world frame)."""

    start_pos: jax.Array  # (3,) fingertip at the assembled grasp
    start_quat: jax.Array  # (4,)
    lifted_pos: jax.Array  # (3,) after the lift
    goal_pos: jax.Array  # (3,) the random final pose
    goal_quat: jax.Array  # (4,)


def lift_distance(insertion_depth: jax.Array, cfg: ml_collections.ConfigDict) -> jax.Array:
    return jnp.maximum(cfg.lift_factor * insertion_depth, insertion_depth + cfg.lift_extra)


def sample_plan(
    rng: jax.Array,
    start_pos: jax.Array,
    start_quat: jax.Array,
    insertion_depth: jax.Array,
    cfg: ml_collections.ConfigDict,
) -> DisassemblyPlan:
    """The waypoints of one trajectory from the assembled fingertip pose."""
    position_rng, rotation_rng = jax.random.split(rng)
    lifted_pos = start_pos + jnp.array([0.0, 0.0, 1.0]) * lift_distance(insertion_depth, cfg)
    offset = jax.random.uniform(
        position_rng, (3,), minval=-cfg.goal_position_noise, maxval=cfg.goal_position_noise
    )
    goal_pos = lifted_pos + jnp.array([0.0, 0.0, cfg.goal_height]) + offset
    max_angle = math.radians(cfg.goal_rotation_noise_deg)
    rotvec = jax.random.uniform(rotation_rng, (3,), minval=-max_angle, maxval=max_angle)
    goal_quat = pose.quat_mul(pose.quat_from_axis_angle(rotvec), start_quat)
    return DisassemblyPlan(
        start_pos=start_pos,
        start_quat=start_quat,
        lifted_pos=lifted_pos,
        goal_pos=goal_pos,
        goal_quat=goal_quat,
    )


def _smoothstep(x: jax.Array) -> jax.Array:
    x = jnp.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def waypoint(
    plan: DisassemblyPlan, t: jax.Array, cfg: ml_collections.ConfigDict
) -> tuple[jax.Array, jax.Array]:
    """Fingertip waypoint (pos (3,), quat (4,)) the action of step t aims at (reached at t + 1)."""
    lift_steps = cfg.lift_steps
    move_steps = cfg.steps - lift_steps
    lift_phase = _smoothstep((t + 1.0) / (cfg.move_fraction * lift_steps))
    move_phase = _smoothstep((t + 1.0 - lift_steps) / (cfg.move_fraction * move_steps))
    pos = (
        plan.start_pos
        + (plan.lifted_pos - plan.start_pos) * lift_phase
        + (plan.goal_pos - plan.lifted_pos) * move_phase
    )
    turn = pose.quat_to_axis_angle(pose.quat_mul(plan.goal_quat, pose.quat_conj(plan.start_quat)))
    quat = pose.quat_mul(pose.quat_from_axis_angle(turn * move_phase), plan.start_quat)
    return pos, quat


def load_disassembly(path) -> dict[str, np.ndarray]:
    """The arrays of one saved task."""
    path = Path(path)
    if not path.is_file():
        raise SrsaError(
            f"no disassembly file at {path}: run `srsa disassembly` for this task first"
        )
    fix = "delete it and run `srsa disassembly` for this task again"
    return load_npz(path, "disassembly file", fix=fix)
