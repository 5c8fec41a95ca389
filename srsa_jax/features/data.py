"""Data for the feature networks: point clouds, disassembly trajectories, segments, the transfer
matrix and task splits.

Point clouds (`srsa_jax.tasks.sample_point_clouds`, metres, task frame) are normalised per cloud:
centred on the cloud's centroid and divided by a fixed length `cloud_scale` (default 0.02 m), not by
the cloud's own size, so absolute part size (which matters for insertion) stays in the feature.

Trajectories (`<dataset>/<task_id>.npz`: fingertip_pos (N,T,3), fingertip_quat (N,T,4) wxyz,
joint_pos (N,T,7), action (N,T,6), plug_pose (N,T,7)) become states s = fingertip position relative
to the trajectory's first fingertip position (the assembled grasp, so the socket's placement drops
out) and the fingertip quaternion with x >= 0 (7-D), plus the 7 joint positions when
`include_joint_pos`. States and actions are z-scored with statistics of the training data, kept with
the trained encoders.
"""

import dataclasses
import os
import re
from collections.abc import Sequence
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from envs import pose
from srsa_jax.errors import SrsaError
from srsa_jax.io import load_npz

PARTS = ("plug", "socket", "assembled")
TRAJECTORY_KEYS = ("fingertip_pos", "fingertip_quat", "joint_pos", "action", "plug_pose")


# ----------------------------------------------------------------------------- normalisation


@flax.struct.dataclass
class Normalizer:
    mean: jax.Array
    std: jax.Array

    def __call__(self, x: jax.Array) -> jax.Array:
        return (x - self.mean) / self.std

    def invert(self, x: jax.Array) -> jax.Array:
        return x * self.std + self.mean


def fit_normalizer(x: np.ndarray, min_std: float = 1e-6) -> Normalizer:
    """z-scoring over every axis but the last. x: (..., D)."""
    flat = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
    return Normalizer(
        mean=jnp.asarray(flat.mean(0), jnp.float32),
        std=jnp.asarray(np.maximum(flat.std(0), min_std), jnp.float32),
    )


# ----------------------------------------------------------------------------- point clouds


def normalize_cloud(points: np.ndarray | jax.Array, scale: float):
    """Centre on the centroid, divide by the fixed length `scale`. points: (..., N, 3)."""
    return (points - points.mean(axis=-2, keepdims=True)) / scale


def sample_from_pool(key: jax.Array, pool: jax.Array, num_points: int) -> jax.Array:
    """A fresh random subset of `num_points` (without replacement) of each cloud in the pool.

    Args:
      pool: (..., P, 3) points sampled densely from the surfaces.
    Returns:
      (..., num_points, 3).
    """
    scores = jax.random.uniform(key, pool.shape[:-1])
    _, indices = jax.lax.top_k(scores, num_points)
    return jnp.take_along_axis(pool, indices[..., None], axis=-2)


def random_rotations(key: jax.Array, shape: tuple[int, ...], mode: str) -> jax.Array:
    """Rotation matrices (*shape, 3, 3): "none", "yaw" (about z) or "so3" (uniform)."""
    if mode == "none":
        return jnp.broadcast_to(jnp.eye(3), (*shape, 3, 3))
    if mode == "yaw":
        angle = jax.random.uniform(key, shape, minval=-jnp.pi, maxval=jnp.pi)
        c, s = jnp.cos(angle), jnp.sin(angle)
        zero, one = jnp.zeros_like(c), jnp.ones_like(c)
        rows = [jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1)]
        return jnp.stack([*rows, jnp.stack([zero, zero, one], -1)], -2)
    if mode == "so3":
        q = jax.random.normal(key, (*shape, 4))
        w, x, y, z = jnp.moveaxis(q / jnp.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
        return jnp.stack(
            [
                jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
            ],
            -2,
        )
    raise SrsaError(f"unknown rotation augmentation {mode!r}; use none, yaw or so3")


def task_cloud_pool(task, pool_points: int, scale: float, seed: int = 0) -> np.ndarray:
    """(3, pool_points, 3) normalised clouds of plug, socket and assembled state of one task."""
    from srsa_jax.tasks import sample_point_clouds

    clouds = sample_point_clouds(task, n=pool_points, seed=seed)
    return np.stack([normalize_cloud(np.asarray(clouds[p], np.float32), scale) for p in PARTS])


# ----------------------------------------------------------------------------- trajectories


def load_trajectory_file(path: str | os.PathLike) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise SrsaError(
            f"no disassembly trajectories at {path}: generate them for this task first "
            "(one <task_id>.npz per task in the dataset directory)"
        )
    data = load_npz(
        path,
        "disassembly trajectories",
        required=("fingertip_pos", "fingertip_quat", "action"),
        fix="delete it and generate the task's trajectories again",
    )
    arrays = {k: np.asarray(data[k], np.float32) for k in TRAJECTORY_KEYS if k in data}
    n, t = arrays["fingertip_pos"].shape[:2]
    for key, value in arrays.items():
        if value.shape[:2] != (n, t):
            raise SrsaError(f"{path}: {key} has shape {value.shape}, expected ({n}, {t}, ...)")
    return arrays


def load_trajectories(dataset_dir: str | os.PathLike, task_ids: Sequence[str]):
    """{task_id: arrays} for every task, each read from `<dataset_dir>/<task_id>.npz`."""
    dataset_dir = Path(dataset_dir)
    if not dataset_dir.is_dir():
        raise SrsaError(f"dataset directory {dataset_dir} does not exist: pass --dataset DIR")
    return {tid: load_trajectory_file(dataset_dir / f"{tid}.npz") for tid in task_ids}


def trajectory_states(arrays: dict[str, np.ndarray], include_joint_pos: bool) -> np.ndarray:
    """(N, T, 7 or 14): fingertip position minus its first value, quaternion, joints.

    The quaternion's sign is the env's (on the fingertip-down side), so a pose near w = 0 keeps
    one sign.
    """
    pos = arrays["fingertip_pos"] - arrays["fingertip_pos"][:, :1]
    quat = np.asarray(
        pose.canonical_quat(jnp.asarray(arrays["fingertip_quat"]), pose.FINGERTIP_DOWN_QUAT)
    )
    parts = [pos, quat]
    if include_joint_pos:
        if "joint_pos" not in arrays:
            raise SrsaError("include_joint_pos is set but the trajectories have no joint_pos")
        parts.append(arrays["joint_pos"])
    return np.concatenate(parts, axis=-1).astype(np.float32)


@flax.struct.dataclass
class TrajectoryBatch:
    """Trajectories of K tasks, equal N and T (raw, un-normalised)."""

    states: jax.Array  # (K, N, T, ds)
    actions: jax.Array  # (K, N, T, da)


def stack_trajectories(
    trajectories: dict[str, dict[str, np.ndarray]], task_ids: Sequence[str], include_joint_pos: bool
) -> TrajectoryBatch:
    states = [trajectory_states(trajectories[t], include_joint_pos) for t in task_ids]
    actions = [trajectories[t]["action"] for t in task_ids]
    n = min(s.shape[0] for s in states)
    steps = min(s.shape[1] for s in states)
    return TrajectoryBatch(
        states=jnp.asarray(np.stack([s[:n, :steps] for s in states])),
        actions=jnp.asarray(np.stack([a[:n, :steps] for a in actions])),
    )


@flax.struct.dataclass
class Segments:
    """Transition segments: context tau_{t-1} = (s_{t-h}, a_{t-h}, ..., s_{t-1}, a_{t-1}) and the
    transition (s_t, a_t, s_{t+1}) that follows it; all normalised."""

    context: jax.Array  # (B, h * (ds + da))
    context_actions: jax.Array  # (B, h * da), the actions of the context
    state: jax.Array  # (B, ds)
    action: jax.Array  # (B, da)
    next_state: jax.Array  # (B, ds)


def gather_segments(
    states: jax.Array, actions: jax.Array, traj: jax.Array, start: jax.Array, horizon: int
) -> Segments:
    """Segments of one task's normalised trajectories.

    Args:
      states: (N, T, ds); actions: (N, T, da).
      traj, start: (B,) int; the context covers steps start .. start + horizon - 1 and the
        transition is step t = start + horizon -> t + 1 (so start <= T - horizon - 2).
    """

    def one(n, t0):
        s = jax.lax.dynamic_slice_in_dim(states[n], t0, horizon + 2, axis=0)
        a = jax.lax.dynamic_slice_in_dim(actions[n], t0, horizon + 1, axis=0)
        context = jnp.concatenate([s[:horizon], a[:horizon]], axis=-1).reshape(-1)
        return Segments(context, a[:horizon].reshape(-1), s[horizon], a[horizon], s[horizon + 1])

    return jax.vmap(one)(traj, start)


def sample_segments(
    key: jax.Array, states: jax.Array, actions: jax.Array, batch: int, horizon: int
) -> Segments:
    """Random segments from random tasks. states: (K, N, T, ds) normalised."""
    num_tasks, num_traj, steps = states.shape[:3]
    task_key, traj_key, start_key = jax.random.split(key, 3)
    task = jax.random.randint(task_key, (batch,), 0, num_tasks)
    traj = jax.random.randint(traj_key, (batch,), 0, num_traj)
    start = jax.random.randint(start_key, (batch,), 0, steps - horizon - 1)

    def one(k, n, t0):
        return gather_segments(states[k], actions[k], n[None], t0[None], horizon)

    segments = jax.vmap(one)(task, traj, start)
    return jax.tree.map(lambda x: x[:, 0], segments)


def all_segment_starts(num_traj: int, steps: int, horizon: int, stride: int = 1):
    """(traj, start) index arrays covering every trajectory at every `stride`-th start."""
    starts = np.arange(0, steps - horizon - 1, stride)
    traj, start = np.meshgrid(np.arange(num_traj), starts, indexing="ij")
    return jnp.asarray(traj.reshape(-1)), jnp.asarray(start.reshape(-1))


# ----------------------------------------------------------------------------- transfer matrix


@dataclasses.dataclass(frozen=True)
class TransferMatrix:
    """Zero-shot success of source policy i on target task j."""

    success: np.ndarray  # (S, T) in [0, 1]
    counts: np.ndarray  # (S, T) episodes behind each entry; 0 = not measured
    source_ids: tuple[str, ...]
    target_ids: tuple[str, ...]

    def entry(self, source: str, target: str) -> float:
        return float(self.success[self.source_ids.index(source), self.target_ids.index(target)])


def load_transfer_matrix(path: str | os.PathLike) -> TransferMatrix:
    path = Path(path)
    if not path.is_file():
        raise SrsaError(f"no transfer matrix at {path}: run `srsa transfer-matrix` first")
    data = load_npz(
        path,
        "transfer matrix",
        required=("success", "source_ids", "target_ids"),
        fix="delete it (or pass --fresh) and rerun `srsa transfer-matrix`",
    )
    success = np.asarray(data["success"], np.float32)
    counts = np.asarray(data["counts"], np.float32) if "counts" in data else None
    sources = tuple(str(s) for s in data["source_ids"])
    targets = tuple(str(t) for t in data["target_ids"])
    if success.shape != (len(sources), len(targets)):
        raise SrsaError(
            f"transfer matrix {path}: success has shape {success.shape}, expected "
            f"({len(sources)}, {len(targets)}) from source_ids and target_ids"
        )
    if counts is None:
        counts = np.ones_like(success)
    counts = np.where(np.isfinite(success), counts, 0.0)
    return TransferMatrix(np.nan_to_num(success), counts, sources, targets)


# ----------------------------------------------------------------------------- splits


@dataclasses.dataclass(frozen=True)
class TaskSplit:
    train: tuple[str, ...]
    test: tuple[str, ...]


def split_tasks(ids: Sequence[str], test_fraction: float, seed: int) -> TaskSplit:
    """Random split of `ids` (order-independent: ids are sorted first), at least one test task."""
    if not 0.0 < test_fraction < 1.0:
        raise SrsaError(f"test fraction {test_fraction} must be in (0, 1), e.g. random:0.1:seed0")
    ordered = sorted(ids)
    if len(ordered) < 2:
        raise SrsaError(f"cannot split {len(ordered)} task(s) into train and test")
    num_test = min(len(ordered) - 1, max(1, int(round(test_fraction * len(ordered)))))
    order = np.random.default_rng(seed).permutation(len(ordered))
    test = sorted(ordered[i] for i in order[:num_test])
    return TaskSplit(train=tuple(t for t in ordered if t not in set(test)), test=tuple(test))


def parse_split(text: str, ids: Sequence[str]) -> TaskSplit:
    """'random:FRACTION:seedN' (e.g. random:0.1:seed0) or 'test:ID,ID,...'."""
    match = re.fullmatch(r"random:([0-9.]+):seed(\d+)", text.strip())
    if match:
        return split_tasks(ids, float(match.group(1)), int(match.group(2)))
    if text.startswith("test:"):
        test = tuple(t for t in text[5:].split(",") if t)
        unknown = sorted(set(test) - set(ids))
        if unknown or not test:
            raise SrsaError(f"split {text!r}: test ids {unknown or '(none)'} are not target tasks")
        return TaskSplit(tuple(t for t in sorted(ids) if t not in test), tuple(sorted(test)))
    raise SrsaError(f"split {text!r} is not 'random:FRACTION:seedN' or 'test:ID,ID,...'")
