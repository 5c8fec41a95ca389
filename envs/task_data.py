"""Per-task arrays of the insertion env (`TaskData`), computed once from a `Task` on the host:
the grasp, keypoints and surface samples of the plug, the success test's depth and clearance,
the start lift, and the AutoMate reward's SDF grid and demo paths."""

from __future__ import annotations

import jax
import numpy as np
from flax import struct

from envs import rewards
from srsa_jax.tasks.base import Task


class TaskData(struct.PyTreeNode):
    """Per-task arrays, stacked over the env's tasks along axis 0 (T)."""

    grasp_pos: jax.Array  # (T, 3) fingertip in the plug frame
    grasp_quat: jax.Array  # (T, 4)
    insertion_depth: jax.Array  # (T,)
    clearance: jax.Array  # (T,)
    grasp_half_width: jax.Array  # (T,) finger opening at the grasp, m
    keypoints: jax.Array  # (T, K, 3) along the plug axis, plug frame
    surface_points: jax.Array  # (T, N, 3) on the plug surface, plug frame
    # (T,) height of the socket frame above the table, m: 0 unless a piece of the assembly
    # reaches below the socket frame's base (AutoMate 00471's plug, 3.1 mm), which would then
    # rest on the table short of full insertion.
    socket_lift: jax.Array
    # (T,) lift above the assembled pose from which the plug starts (`start_clear_lift`): the
    # insertion depth, or more where the lateral start noise could put a part of the plug into
    # the socket.
    start_lift: jax.Array
    # AutoMate reward ("automate" mode; one-element placeholders otherwise): the plug's SDF
    # grid in the plug frame, its surface samples, and reversed demo fingertip paths relative
    # to the goal in the socket frame.
    sdf_grid: jax.Array  # (T, R, R, R)
    sdf_origin: jax.Array  # (T, 3)
    sdf_spacing: jax.Array  # (T, 3)
    sdf_points: jax.Array  # (T, N, 3) plug frame
    demo_paths: jax.Array  # (T, D, L, 3)


def _quat_np(q):
    return np.asarray(q, dtype=np.float64) / np.linalg.norm(q)


def _rotate_np(q, v):
    w, u = q[0], q[1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _grasp_half_width(task: Task) -> float:
    """Half the plug width between the pads: max |y| near the pads, in the fingertip frame."""
    gpos, gquat = np.asarray(task.grasp_pose[:3]), _quat_np(task.grasp_pose[3:])
    inv = gquat * np.array([1.0, -1.0, -1.0, -1.0])
    verts = np.concatenate(task.plug_pieces, axis=0)
    local = np.stack([_rotate_np(inv, v - gpos) for v in verts])
    near = np.abs(local[:, 2]) < 0.009  # the pads' half height
    sel = local[near] if near.any() else local
    return float(np.abs(sel[:, 1]).max())


def start_clear_lift(task: Task, lateral_noise: float) -> float:
    """The lift (m) from the assembled pose at which no plug piece, moved sideways by up to
    `lateral_noise` on each axis, can overlap a socket piece (their bounding boxes): at least
    the insertion depth, more where a part of the plug hangs beside a taller part of the
    socket (AutoMate 00308's side plate beside the post)."""
    lift = float(task.insertion_depth)
    for plug in task.plug_pieces:
        p_lo, p_hi = plug.min(axis=0), plug.max(axis=0)
        for socket in task.socket_pieces:
            s_lo, s_hi = socket.min(axis=0), socket.max(axis=0)
            beside = np.all(p_lo[:2] - lateral_noise < s_hi[:2]) and np.all(
                p_hi[:2] + lateral_noise > s_lo[:2]
            )
            if beside:
                lift = max(lift, float(s_hi[2] - p_lo[2]))
    return lift


def _automate_arrays(task: Task, config) -> dict:
    """The SDF grid, SDF samples and demo paths of the "automate" reward (placeholders in the
    other modes)."""
    if rewards.canonical_mode(config.reward_mode) != "automate":
        return rewards.automate_placeholder_arrays()
    ac = config.reward_automate
    demo_file = f"{ac.demo_dir}/{task.id}.npz" if ac.demo_dir else None
    return rewards.automate_task_arrays(
        task.plug_mesh, task.plug_pieces, task.insertion_depth, ac, demo_file
    )


def task_arrays(task: Task, config) -> dict:
    """The TaskData fields of one task (numpy), under the env config `config`."""
    verts = np.concatenate(task.plug_pieces, axis=0)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    lowest = min(float(lo[2]), min(float(np.min(p[:, 2])) for p in task.socket_pieces))
    centre = 0.5 * (lo + hi)
    zs = np.linspace(lo[2], hi[2], config.num_keypoints)
    keypoints = np.stack([np.full_like(zs, centre[0]), np.full_like(zs, centre[1]), zs], axis=1)
    rng = np.random.default_rng(0)
    points, _ = rewards.sample_surface(task.plug_mesh, config.num_surface_points, rng)
    return dict(
        grasp_pos=np.asarray(task.grasp_pose[:3], np.float32),
        grasp_quat=_quat_np(task.grasp_pose[3:]).astype(np.float32),
        insertion_depth=np.float32(task.insertion_depth),
        clearance=np.float32(task.clearance),
        grasp_half_width=np.float32(_grasp_half_width(task)),
        keypoints=keypoints.astype(np.float32),
        surface_points=points.astype(np.float32),
        socket_lift=np.float32(max(0.0, -lowest)),
        start_lift=np.float32(start_clear_lift(task, config.reset.lateral_noise)),
        **_automate_arrays(task, config),
    )
