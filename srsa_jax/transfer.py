"""Batch zero-shot transfer: every source policy on every target task in one vectorised program.

Layout. A chunk is a grid of env slots [sources_per_chunk, slots_per_source]: row r runs source
policy r (parameters stacked on a leading axis, vmapped) on a queue of episodes (target task
index, episode index) of a multi-task env over all targets. A slot runs one episode at a time
and takes the row's next one when it ends: at the time limit, or at success (success latches, so
the rest of the episode cannot change its outcome; half the steps of episodes that insert are
spared). The whole chunk is one jitted loop; the slot and queue axes are sharded over the local
devices.

Seeding. Episode e of every (source, target) pair starts from the key
`fold_in(PRNGKey(seed), e)`, which equals `split(PRNGKey(seed), n)[e]` for any n (jax's default
partitionable threefry), split once more as `InsertionEnv.reset` does before `reset_task`. That is
exactly what `srsa_jax.agents.evaluate.evaluate_policy(make_env([t]), params, n, seed)` feeds its
single-task env, so the matrix's diagonal equals each policy's single-task evaluation; and
because the key depends only on (seed, episode), never on the chunk or slot, every source meets
the same initial states (common random numbers: rows are directly comparable) and a resumed run
computes every episode exactly as an uninterrupted one.

Resume. For each (source, target) pair the episodes run in increasing order, so the state of a run
is just `counts[s, t]` (episodes 0..counts-1 are done) and `success_sum[s, t]`. Both are saved
atomically after every chunk; a rerun with the same sources, targets, seed and env picks up from
there, with any chunk size.
"""

import dataclasses
import functools
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_save_npz, atomic_write_text

MATRIX_FILE = "transfer_matrix.npz"
CSV_FILE = "transfer_matrix.csv"
HEATMAP_FILE = "transfer_matrix.png"
SLOT_AXIS = "slots"


# Policies and seeding.


@dataclasses.dataclass(frozen=True)
class PolicyFns:
    """A deterministic recurrent policy, batched over a leading env axis.

    step(params, carry, obs [B, D], episode_start [B]) -> (carry, action [B, A])
    init_carry(params, batch_size) -> carry
    """

    step: Callable
    init_carry: Callable
    obs_key: str = "state"


@functools.cache
def default_policy_fns() -> PolicyFns:
    """The learner's LSTM actor (srsa_jax.agents.networks), deterministic actions."""
    from srsa_jax.agents import networks

    def init_carry(params, batch_size):
        return networks.init_policy_carry(batch_size, networks.lstm_size_of(params.actor))

    return PolicyFns(
        step=networks.policy_step, init_carry=init_carry, obs_key=networks.ACTOR_OBS_KEY
    )


def _episode_key(seed, episode) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), episode)


def _task_reset_key(episode_key: jax.Array) -> jax.Array:
    # InsertionEnv.reset(key) splits off a task-choice key, then calls reset_task(first half).
    return jax.random.split(episode_key)[0]


def episode_reset_key(seed: int, episode: int) -> jax.Array:
    """The key given to `env.reset_task` for episode `episode` under `seed` (any source, target)."""
    return _task_reset_key(_episode_key(jnp.uint32(seed), jnp.uint32(episode)))


def wilson_interval(successes, trials, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial rate, elementwise; (0, 1) where trials == 0."""
    successes = np.asarray(successes, dtype=float)
    trials = np.asarray(trials, dtype=float)
    n = np.maximum(trials, 1.0)
    rate = successes / n
    denominator = 1.0 + z * z / n
    centre = (rate + z * z / (2 * n)) / denominator
    half = z * np.sqrt(rate * (1 - rate) / n + z * z / (4 * n * n)) / denominator
    low = np.where(trials > 0, np.clip(centre - half, 0.0, 1.0), 0.0)
    high = np.where(trials > 0, np.clip(centre + half, 0.0, 1.0), 1.0)
    return low, high


# The jitted chunk rollout.

# Policy steps between refills of the slots whose episode ended (an episode that succeeds waits
# for the next refill; a refill resets every slot's env once and keeps the reset where needed).
REFILL_EVERY = 8
# A chunk's queue, in episodes per slot, when episodes end at success: longer queues leave a
# smaller share of the chunk to its tail, where slots whose queue is empty wait for the last
# episodes.
QUEUE_PER_SLOT = 8


@struct.dataclass
class SlotCarry:
    """The chunk's state between policy steps; slots [R, M] (env state flat, R * M), queue
    [R, Q]."""

    env_state: Any
    policy_carry: Any
    item: jax.Array  # [R, M] queue index of the slot's episode (Q: none left, idle)
    steps: jax.Array  # [R, M] policy steps into that episode
    running: jax.Array  # [R, M] its outcome is not known yet
    episode_start: jax.Array  # [R, M] the next policy step is the episode's first
    reward_sum: jax.Array  # [R, M]
    handed_out: jax.Array  # [R] queue items given to slots so far
    success: jax.Array  # [R, Q] outcome of every queue item
    returns: jax.Array  # [R, Q]


@struct.dataclass
class EpisodeOutcome:
    success: jax.Array  # [..., Q] latched success at the episode's end, 0 or 1
    reward_sum: jax.Array  # [..., Q] undiscounted return up to the episode's end


def episode_length_of(env) -> int:
    """The env's fixed episode length: its `episode_length` attribute or config entry."""
    for holder in (env, getattr(env, "config", None), getattr(env, "_config", None)):
        value = getattr(holder, "episode_length", None) if holder is not None else None
        if value is not None:
            return int(value)
    raise SrsaError(
        f"{type(env).__name__} has no episode_length (attribute or config): pass episode_length"
    )


def _observation(obs, key: str):
    return obs[key] if isinstance(obs, dict) else obs


# Cached so that repeated runs on one env object (resume, extension, tests) compile once.
@functools.lru_cache(maxsize=4)
def make_chunk_rollout(
    env,
    policy: PolicyFns,
    episode_length: int,
    mesh: Mesh,
    slots_per_source: int,
    stop_at_success: bool = False,
) -> Callable:
    """A jitted fn(stacked_params, target_index [R, Q], episode_index [R, Q], valid [R, Q], seed)
    -> EpisodeOutcome [R, Q]: every valid queue item (a prefix of each row) is one deterministic
    episode of at most `episode_length` steps.

    Row r uses source r of `stacked_params` (leading axis R) on `slots_per_source` (M) env
    slots; a slot whose episode ended takes the row's next queue item at the next refill.
    An episode ends at its time limit or, with `stop_at_success`, at success: success latches,
    so its outcome is that of the full-length episode, and its return is the return up to then.
    The slot and queue axes are split over the devices of `mesh` (M and Q multiples of their
    number), each device running its own part of the queue; parameters are replicated.
    """
    from srsa_jax.agents.wrappers import select

    # The env runs on one flat batch of R * M slots (as in training); only the policy sees the
    # [R, M] grid, vmapped over its source axis R.
    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)
    act = jax.vmap(policy.step)
    refill_every = min(REFILL_EVERY, episode_length) if stop_at_success else episode_length
    slots = slots_per_source // mesh.size

    def reset_key(seed, episode):
        return _task_reset_key(_episode_key(seed, episode))

    def chunk(stacked_params, target_index, episode_index, valid, seed):
        rows, queue = target_index.shape
        row = jnp.arange(rows)[:, None]
        queue_length = valid.sum(axis=1).astype(jnp.int32)

        def started(item, take, env_state):
            """Env states of the slots in `take` reset to their queue `item`, others kept."""
            at = jnp.minimum(item, queue - 1)
            episodes = episode_index[row, at].reshape(-1).astype(jnp.uint32)
            keys = jax.vmap(reset_key, in_axes=(None, 0))(seed, episodes)
            fresh = reset(keys, target_index[row, at].reshape(-1))
            return fresh if env_state is None else select(take.reshape(-1), fresh, env_state)

        def policy_step(carry: SlotCarry, _):
            obs = _observation(carry.env_state.obs, policy.obs_key)
            obs = obs.reshape(rows, slots, *obs.shape[1:])
            policy_carry, action = act(stacked_params, carry.policy_carry, obs, carry.episode_start)
            env_state = step(carry.env_state, action.reshape(rows * slots, *action.shape[2:]))
            reward = env_state.reward.reshape(rows, slots)
            success = env_state.metrics["success"].reshape(rows, slots).astype(jnp.float32)
            steps = carry.steps + 1
            reward_sum = carry.reward_sum + jnp.where(carry.running, reward, 0.0)
            ends = steps >= episode_length
            if stop_at_success:
                ends = ends | (success > 0.5)
            ends = carry.running & ends
            written = jnp.where(ends, carry.item, queue)  # out of range: dropped
            return carry.replace(
                env_state=env_state,
                policy_carry=policy_carry,
                steps=steps,
                running=carry.running & ~ends,
                episode_start=jnp.zeros_like(carry.episode_start),
                reward_sum=reward_sum,
                success=carry.success.at[row, written].set(success, mode="drop"),
                returns=carry.returns.at[row, written].set(reward_sum, mode="drop"),
            ), None

        def refill(carry: SlotCarry) -> SlotCarry:
            free = ~carry.running
            item = carry.handed_out[:, None] + jnp.cumsum(free, axis=1) - 1
            take = free & (item < queue_length[:, None])
            env_state = jax.lax.cond(
                take.any(),
                lambda: started(item, take, carry.env_state),
                lambda: carry.env_state,
            )
            return carry.replace(
                env_state=env_state,
                item=jnp.where(take, item, jnp.where(free, queue, carry.item)),
                steps=jnp.where(take, 0, carry.steps),
                running=carry.running | take,
                episode_start=take,
                reward_sum=jnp.where(take, 0.0, carry.reward_sum),
                handed_out=carry.handed_out + take.sum(axis=1),
            )

        def wave(carry: SlotCarry) -> SlotCarry:
            carry, _ = jax.lax.scan(policy_step, carry, None, length=refill_every)
            return refill(carry)

        item = jnp.broadcast_to(jnp.arange(slots), (rows, slots))
        take = item < queue_length[:, None]
        first = SlotCarry(
            env_state=started(item, take, None),
            policy_carry=jax.vmap(lambda params: policy.init_carry(params, slots))(stacked_params),
            item=jnp.where(take, item, queue),
            steps=jnp.zeros((rows, slots), jnp.int32),
            running=take,
            episode_start=jnp.zeros((rows, slots), bool),
            reward_sum=jnp.zeros((rows, slots), jnp.float32),
            handed_out=take.sum(axis=1),
            success=jnp.zeros((rows, queue), jnp.float32),
            returns=jnp.zeros((rows, queue), jnp.float32),
        )
        last = jax.lax.while_loop(lambda c: c.running.any(), wave, first)
        return EpisodeOutcome(success=last.success, reward_sum=last.returns)

    slot_spec = P(None, SLOT_AXIS)
    sharded = jax.shard_map(
        chunk,
        mesh=mesh,
        in_specs=(P(), slot_spec, slot_spec, slot_spec, P()),
        out_specs=slot_spec,
        # Env code builds constants (zeros, counters) that are not marked as varying over the
        # slot axis; every slot is independent, so the replication check has nothing to prove.
        check_vma=False,
    )
    return jax.jit(sharded)


# Planning: which episodes each chunk runs.


@dataclasses.dataclass(frozen=True)
class ChunkLayout:
    sources_per_chunk: int  # R
    slots_per_source: int  # M env slots a row, a multiple of the device count
    queue_per_source: int = 0  # Q episodes a row runs in one chunk (0: M, one a slot)

    @property
    def size(self) -> int:
        """Env slots of a chunk."""
        return self.sources_per_chunk * self.slots_per_source

    @property
    def queue(self) -> int:
        return self.queue_per_source or self.slots_per_source


def _round_up(value: int, multiple: int) -> int:
    return max(multiple, -(-value // multiple) * multiple)


def plan_layout(
    num_sources: int,
    num_targets: int,
    episodes: int,
    chunk_size: int,
    num_devices: int,
    queue_per_slot: int = 1,
) -> ChunkLayout:
    """R = all sources if they fit; a source's T * E episodes split into equal chunks of at most
    `queue_per_slot` episodes a slot of its M = chunk_size / R slots.

    Equal chunks: with one episode a slot and M the rest of the chunk, a source's last chunk
    could be mostly padding (100 targets x 2 episodes in 163-slot rows: 163 + 37, so 39% of the
    env steps ran empty slots); now it is 100 + 100. The layout depends only on the run's shape
    (not on what is left), so a resumed run compiles the same program as the run it continues.
    """
    if chunk_size < 1:
        raise SrsaError(f"chunk size {chunk_size} must be at least 1 (env slots per chunk)")
    rows = max(1, min(num_sources, chunk_size))
    per_source = num_targets * episodes
    widest = max(1, min(chunk_size // rows, per_source))
    chunks = -(-per_source // (widest * max(1, queue_per_slot)))
    queue = _round_up(-(-per_source // chunks), num_devices)
    slots = _round_up(min(widest, queue), num_devices)
    return ChunkLayout(rows, slots, queue)


def slot_utilisation(
    num_sources: int, num_targets: int, episodes: int, layout: ChunkLayout
) -> float:
    """The share of a whole run's queue places that hold an episode (the rest is padding)."""
    groups = -(-num_sources // layout.sources_per_chunk)
    chunks_per_group = -(-(num_targets * episodes) // layout.queue)
    places = groups * chunks_per_group * layout.sources_per_chunk * layout.queue
    return num_sources * num_targets * episodes / places


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    """One chunk: rows index sources, columns the row's queue of episodes."""

    source_rows: np.ndarray  # [R] source index of each row (repeats a real source as padding)
    target_index: np.ndarray  # [R, Q]
    episode_index: np.ndarray  # [R, Q]
    valid: np.ndarray  # [R, Q] bool, a prefix of each row


def _remaining_units(counts_row: np.ndarray, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(target, episode) of every episode still to run for one source, episode-major.

    Episode-major order keeps all targets progressing together, and each pair's episodes run in
    increasing order, so done episodes are always a prefix per pair.
    """
    num_targets = counts_row.shape[0]
    episode_grid, target_grid = np.meshgrid(
        np.arange(episodes, dtype=np.int64), np.arange(num_targets, dtype=np.int64), indexing="ij"
    )
    todo = episode_grid >= counts_row[None, :]
    return target_grid[todo], episode_grid[todo]


def plan_chunks(counts: np.ndarray, episodes: int, layout: ChunkLayout):
    """Yields the ChunkPlans that finish the run from `counts` [S, T]."""
    num_sources = counts.shape[0]
    rows, queue = layout.sources_per_chunk, layout.queue
    for group_start in range(0, num_sources, rows):
        group = list(range(group_start, min(group_start + rows, num_sources)))
        units = [_remaining_units(counts[s], episodes) for s in group]
        longest = max(len(t) for t, _ in units)
        for offset in range(0, longest, queue):
            target_index = np.zeros((rows, queue), np.int32)
            episode_index = np.zeros((rows, queue), np.int32)
            valid = np.zeros((rows, queue), bool)
            for row, (targets, episode_ids) in enumerate(units):
                take = slice(offset, offset + queue)
                n = len(targets[take])
                target_index[row, :n] = targets[take]
                episode_index[row, :n] = episode_ids[take]
                valid[row, :n] = True
            source_rows = np.array(group + [group[0]] * (rows - len(group)), np.int64)
            if valid.any():
                yield ChunkPlan(source_rows, target_index, episode_index, valid)


# Results.


@dataclasses.dataclass(frozen=True)
class Source:
    """A source policy: the task it was trained on, its parameters and its library entry uid."""

    task_id: str
    params: Any
    uid: str = ""


@dataclasses.dataclass(frozen=True)
class TransferResult:
    source_ids: list[str]
    target_ids: list[str]
    success_sum: np.ndarray  # [S, T] successful episodes
    counts: np.ndarray  # [S, T] episodes run
    return_sum: np.ndarray  # [S, T] sum of episode returns
    seed: int
    episodes: int
    problems: list = dataclasses.field(default_factory=list)  # library Problems skipped
    paths: dict = dataclasses.field(default_factory=dict)
    wall_s: float = 0.0
    episodes_run: int = 0  # by this call (not by the run it resumed)
    layout: ChunkLayout | None = None  # the chunks it ran in (None: not run by this call)

    @property
    def success(self) -> np.ndarray:
        """[S, T] success rate; NaN where no episode ran."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.counts > 0, self.success_sum / np.maximum(self.counts, 1), np.nan)

    @property
    def mean_return(self) -> np.ndarray:
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.counts > 0, self.return_sum / np.maximum(self.counts, 1), np.nan)

    @property
    def complete(self) -> bool:
        return bool(np.all(self.counts >= self.episodes))

    def interval(self, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
        return wilson_interval(self.success_sum, self.counts, z)

    def rate(self, source_id: str, target_id: str) -> float:
        s, t = self.source_ids.index(source_id), self.target_ids.index(target_id)
        return float(self.success[s, t])

    def diagonal(self) -> dict[str, float]:
        """Own-task success of every source that is also a target."""
        return {s: self.rate(s, s) for s in self.source_ids if s in self.target_ids}

    @property
    def episodes_per_s(self) -> float:
        return self.episodes_run / self.wall_s if self.wall_s > 0 else 0.0


@dataclasses.dataclass(frozen=True)
class ProgressInfo:
    pairs_done: int
    pairs_total: int
    episodes_done: int
    episodes_total: int
    episodes_per_s: float  # this call's rate, compile time excluded after the first chunk
    eta_s: float
    elapsed_s: float


def _run_identity(
    sources: Sequence[Source],
    target_ids: Sequence[str],
    seed: int,
    episode_length: int,
    env_config: Any,
) -> dict:
    return {
        "source_ids": [s.task_id for s in sources],
        "source_uids": [s.uid for s in sources],
        "target_ids": list(target_ids),
        "seed": int(seed),
        "episode_length": int(episode_length),
        "env_config": env_config,
    }


def _env_config_of(env) -> Any:
    config = getattr(env, "config", None) or getattr(env, "_config", None)
    if config is None:
        return None
    to_dict = getattr(config, "to_dict", None)
    config = to_dict() if to_dict is not None else config
    return json.loads(json.dumps(config, sort_keys=True, default=str))


def load_partial(path: str | os.PathLike) -> dict | None:
    """A saved (maybe partial) matrix file: a dict of arrays plus `identity`; None if absent."""
    path = Path(path)
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    arrays["identity"] = json.loads(str(arrays["identity"]))
    return arrays


def _save(
    path: Path, identity: dict, episodes: int, success_sum, counts, return_sum, layout: ChunkLayout
) -> None:
    with np.errstate(invalid="ignore", divide="ignore"):
        success = np.where(counts > 0, success_sum / np.maximum(counts, 1), np.nan)
    atomic_save_npz(
        path,
        success=success,
        success_sum=success_sum,
        counts=counts,
        return_sum=return_sum,
        source_ids=np.array(identity["source_ids"], dtype=str),
        target_ids=np.array(identity["target_ids"], dtype=str),
        seed=np.int64(identity["seed"]),
        episodes=np.int64(episodes),
        identity=np.array(json.dumps(identity, sort_keys=True)),
        layout=np.array(
            [layout.sources_per_chunk, layout.slots_per_source, layout.queue], np.int64
        ),
        complete=np.bool_(np.all(counts >= episodes)),
    )


def local_mesh(devices: Sequence | None = None) -> Mesh:
    devices = list(devices) if devices is not None else jax.local_devices()
    return Mesh(np.array(devices), (SLOT_AXIS,))


def evaluate_transfer(
    sources: Sequence[Source],
    target_ids: Sequence[str],
    episodes: int,
    seed: int,
    chunk_size: int,
    out_dir: str | os.PathLike | None = None,
    *,
    env,
    policy: PolicyFns | None = None,
    episode_length: int | None = None,
    devices: Sequence | None = None,
    fresh: bool = False,
    on_chunk: Callable[[int, TransferResult], None] | None = None,
    progress: Callable[[ProgressInfo], None] | None = None,
    write_outputs: bool = True,
    target_indices: Sequence[int] | None = None,
    stop_at_success: bool = True,
) -> TransferResult:
    """Runs every source on every target for `episodes` episodes (resuming `out_dir`'s run).

    With `stop_at_success` an episode ends when it succeeds (its success is latched, so the
    success counts are those of full-length episodes; the returns are those up to success) and
    its slot starts the next one; off, every episode runs its full length.

    `env` is a multi-task env whose task `target_indices[t]` (default t) is target t:
    `reset_task(key, index)`. With `out_dir`, the matrix file is rewritten atomically after every
    chunk, then `on_chunk(chunk_number, partial_result)` is called (a test hook; raising there
    interrupts the run, which the next call resumes).
    """
    if not sources:
        raise SrsaError("no source policies to evaluate: the library has no usable entries")
    if not target_ids:
        raise SrsaError("no target tasks given: pass a task set or ids with --targets")
    if episodes < 1:
        raise SrsaError(f"episodes {episodes} must be at least 1")
    policy = policy or default_policy_fns()
    env_task_index = np.arange(len(target_ids), dtype=np.int32)
    if target_indices is not None:
        env_task_index = np.asarray(target_indices, dtype=np.int32)
        if env_task_index.shape != (len(target_ids),):
            raise SrsaError(f"{len(target_indices)} target indices for {len(target_ids)} targets")
    episode_length = int(episode_length or episode_length_of(env))
    mesh = local_mesh(devices)
    num_sources, num_targets = len(sources), len(target_ids)
    identity = _run_identity(sources, target_ids, seed, episode_length, _env_config_of(env))
    if target_indices is not None and env_task_index.tolist() != list(range(len(target_ids))):
        identity["target_indices"] = env_task_index.tolist()
    if stop_at_success:  # returns end at success: not to be mixed with full-length ones
        identity["stop_at_success"] = True
    matrix_path = Path(out_dir) / MATRIX_FILE if out_dir is not None else None

    success_sum = np.zeros((num_sources, num_targets), np.int64)
    counts = np.zeros((num_sources, num_targets), np.int64)
    return_sum = np.zeros((num_sources, num_targets), np.float64)
    if matrix_path is not None and not fresh:
        saved = load_partial(matrix_path)
        if saved is not None:
            if saved["identity"] != identity:
                raise SrsaError(
                    f"{matrix_path} holds a different run (other sources, targets, seed, env "
                    "or --full-episodes); pass --fresh to start over or choose another --out"
                )
            if np.any(saved["counts"] > episodes):
                raise SrsaError(
                    f"{matrix_path} already has more than {episodes} episodes per pair; "
                    "pass at least its episode count or --fresh"
                )
            success_sum, counts = saved["success_sum"].copy(), saved["counts"].copy()
            return_sum = saved["return_sum"].copy()

    layout = plan_layout(
        num_sources,
        num_targets,
        episodes,
        chunk_size,
        mesh.size,
        QUEUE_PER_SLOT if stop_at_success else 1,
    )
    rollout = make_chunk_rollout(
        env, policy, episode_length, mesh, layout.slots_per_source, stop_at_success
    )
    replicated = NamedSharding(mesh, P())
    slot_sharding = NamedSharding(mesh, P(None, SLOT_AXIS))
    stacked_all = jax.tree.map(lambda *leaves: np.stack(leaves), *[s.params for s in sources])
    seed_array = jnp.uint32(seed)

    def result(wall_s: float, episodes_run: int, paths=None) -> TransferResult:
        return TransferResult(
            source_ids=identity["source_ids"],
            target_ids=list(target_ids),
            success_sum=success_sum.copy(),
            counts=counts.copy(),
            return_sum=return_sum.copy(),
            seed=int(seed),
            episodes=int(episodes),
            paths=dict(paths or {}),
            wall_s=wall_s,
            episodes_run=episodes_run,
            layout=layout,
        )

    def dispatch(plan: ChunkPlan, params_cache: dict):
        key = tuple(plan.source_rows.tolist())
        if key not in params_cache:
            params_cache.clear()
            rows = plan.source_rows
            params_cache[key] = jax.device_put(
                jax.tree.map(lambda leaf: leaf[rows], stacked_all), replicated
            )
        outcome = rollout(
            params_cache[key],
            jax.device_put(env_task_index[plan.target_index], slot_sharding),
            jax.device_put(plan.episode_index, slot_sharding),
            jax.device_put(plan.valid, slot_sharding),
            seed_array,
        )
        return plan, outcome

    start = time.perf_counter()
    steady_start, steady_episodes = None, 0
    episodes_run = 0
    total_episodes = num_sources * num_targets * episodes
    params_cache: dict = {}
    plans = plan_chunks(counts.copy(), episodes, layout)
    in_flight = None
    chunk_number = 0
    for plan in itertools.chain(plans, [None]):
        upcoming = dispatch(plan, params_cache) if plan is not None else None
        try:
            if in_flight is not None:
                done_plan, outcome = in_flight
                success = np.asarray(outcome.success)
                rewards = np.asarray(outcome.reward_sum, dtype=np.float64)
                rows, cols = np.nonzero(done_plan.valid)
                sources_done = done_plan.source_rows[rows]
                targets_done = done_plan.target_index[rows, cols]
                np.add.at(
                    success_sum,
                    (sources_done, targets_done),
                    (success[rows, cols] > 0.5).astype(np.int64),
                )
                np.add.at(counts, (sources_done, targets_done), 1)
                np.add.at(return_sum, (sources_done, targets_done), rewards[rows, cols])
                episodes_run += len(rows)
                chunk_number += 1
                now = time.perf_counter()
                if steady_start is None:
                    steady_start = now
                else:
                    steady_episodes += len(rows)
                if matrix_path is not None:
                    _save(matrix_path, identity, episodes, success_sum, counts, return_sum, layout)
                if progress is not None:
                    steady_rate = steady_episodes / max(now - steady_start, 1e-9)
                    rate = steady_rate if steady_episodes else episodes_run / max(now - start, 1e-9)
                    left = total_episodes - int(counts.sum())
                    progress(
                        ProgressInfo(
                            pairs_done=int(np.sum(counts >= episodes)),
                            pairs_total=num_sources * num_targets,
                            episodes_done=int(counts.sum()),
                            episodes_total=total_episodes,
                            episodes_per_s=rate,
                            eta_s=left / rate if rate > 0 else math.inf,
                            elapsed_s=now - start,
                        )
                    )
                if on_chunk is not None:
                    on_chunk(chunk_number, result(now - start, episodes_run))
        except BaseException:
            # An interrupted run (on_chunk, Ctrl-C) leaves no chunk running on the device: it
            # would share the device with what the process runs next (a bench's timed run).
            if upcoming is not None:
                jax.block_until_ready(upcoming[1])
            raise
        in_flight = upcoming

    wall_s = time.perf_counter() - start
    paths = {}
    if matrix_path is not None:
        _save(matrix_path, identity, episodes, success_sum, counts, return_sum, layout)
        paths["npz"] = matrix_path
    final = result(wall_s, episodes_run, paths)
    if write_outputs and out_dir is not None:
        paths["csv"] = write_csv(final, Path(out_dir) / CSV_FILE)
        paths["png"] = write_heatmap(final, Path(out_dir) / HEATMAP_FILE)
        final = dataclasses.replace(final, paths=paths)
    return final


# Outputs.


def write_csv(result: TransferResult, path: str | os.PathLike) -> Path:
    """One row per pair: source, target, success, successes, episodes, Wilson 95%, mean return."""
    low, high = result.interval()
    success, mean_return = result.success, result.mean_return
    lines = ["source_id,target_id,success,successes,episodes,ci_low,ci_high,mean_return"]
    for s, source_id in enumerate(result.source_ids):
        for t, target_id in enumerate(result.target_ids):
            lines.append(
                f"{source_id},{target_id},{success[s, t]:.6f},{int(result.success_sum[s, t])},"
                f"{int(result.counts[s, t])},{low[s, t]:.6f},{high[s, t]:.6f},"
                f"{mean_return[s, t]:.6g}"
            )
    path = Path(path)
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def write_heatmap(
    result: TransferResult, path: str | os.PathLike, title: str | None = None
) -> Path:
    from srsa_jax.plots import heatmap

    done = int(result.counts.min()) if result.counts.size else 0
    return heatmap(
        result.success,
        result.source_ids,
        result.target_ids,
        path,
        title=title or f"zero-shot transfer success ({done}+ episodes a pair, seed {result.seed})",
        xlabel="target task",
        ylabel="source policy",
        colorbar_label="success rate",
    )


# The library-facing API.


def order_sources(
    source_ids: Sequence[str], target_ids: Sequence[str], reference: Sequence[str] | None = None
) -> list[str]:
    """Sources in task-set order: by position among the targets (or `reference`), then by id."""
    from srsa_jax.plots import order_by_reference

    reference = list(reference) if reference is not None else list(target_ids)
    return [source_ids[i] for i in order_by_reference(list(source_ids), reference)]


def load_sources(library, source_ids: Sequence[str] | None = None, target_ids=()):
    """(sources in task-set order, problems): entries that fail to load or whose network differs
    from the majority are skipped and reported by id."""
    from srsa_jax.library import Problem, network_fingerprint

    entries = library.list()
    problems = list(library.problems)
    by_id = {entry.task_id: entry for entry in entries}
    if source_ids is not None:
        missing = [s for s in source_ids if s not in by_id]
        problems += [
            Problem(s, "not in the library")
            for s in missing
            if not any(p.task_id == s for p in problems)
        ]
        wanted = [s for s in source_ids if s in by_id]
    else:
        wanted = list(by_id)
    loaded = []
    for task_id in order_sources(wanted, list(target_ids)):
        try:
            params = library.load_policy_params(task_id)
        except SrsaError as err:
            problems.append(Problem(task_id, str(err)))
            continue
        loaded.append((Source(task_id, params, by_id[task_id].uid), network_fingerprint(params)))
    if loaded:
        tally: dict[str, int] = {}
        for _, fingerprint in loaded:
            tally[fingerprint] = tally.get(fingerprint, 0) + 1
        majority = max(tally, key=lambda k: tally[k])
        for source, fingerprint in loaded:
            if fingerprint != majority:
                problems.append(
                    Problem(
                        source.task_id,
                        f"mismatched network {fingerprint}, the other sources have {majority}",
                    )
                )
        loaded = [(s, f) for s, f in loaded if f == majority]
    return [source for source, _ in loaded], problems


def default_env_factory(target_ids: Sequence[str]):
    from envs import make_env

    return make_env(list(target_ids))


def transfer_matrix(
    library,
    target_ids: Sequence[str],
    episodes: int,
    seed: int,
    chunk_size: int,
    out_path: str | os.PathLike | None,
    *,
    source_ids: Sequence[str] | None = None,
    env_factory: Callable[[Sequence[str]], Any] | None = None,
    policy: PolicyFns | None = None,
    **kwargs,
) -> TransferResult:
    """Every usable library skill (or `source_ids`) zero-shot on every target task.

    `out_path` is the output directory (transfer_matrix.npz, .csv, .png); None keeps it in
    memory. Bad library entries are reported in `result.problems` and skipped. Other keyword
    arguments go to `evaluate_transfer` (fresh, on_chunk, progress, devices, episode_length).
    """
    sources, problems = load_sources(library, source_ids, target_ids)
    env = (env_factory or default_env_factory)(list(target_ids))
    result = evaluate_transfer(
        sources, target_ids, episodes, seed, chunk_size, out_path, env=env, policy=policy, **kwargs
    )
    return dataclasses.replace(result, problems=problems)


@dataclasses.dataclass(frozen=True)
class PairEvaluation:
    task_id: str
    successes: int
    episodes: int
    rate: float
    interval: tuple[float, float]
    mean_return: float
    seed: int


def evaluate_single(
    params,
    task_id: str,
    episodes: int,
    seed: int,
    *,
    env=None,
    env_factory: Callable[[Sequence[str]], Any] | None = None,
    policy: PolicyFns | None = None,
    chunk_size: int = 4096,
    **kwargs,
) -> PairEvaluation:
    """One policy on one task, with the seeding of the transfer matrix (its diagonal entry).

    `env` may be a multi-task env holding `task_id` (in its `task_ids`); else it is taken to be a
    single-task env of `task_id`. On the matrix's own env the result equals its diagonal entry
    exactly; on a single-task env it can differ where the env's physics is not bitwise the same
    for a task alone and among others.
    """
    if env is None:
        env = (env_factory or default_env_factory)([task_id])
    env_ids = list(getattr(env, "task_ids", None) or [])
    target_indices = [env_ids.index(task_id)] if task_id in env_ids else [0]
    result = evaluate_transfer(
        [Source(task_id, params)],
        [task_id],
        episodes,
        seed,
        chunk_size,
        None,
        env=env,
        policy=policy,
        write_outputs=False,
        target_indices=target_indices,
        **kwargs,
    )
    low, high = result.interval()
    return PairEvaluation(
        task_id=task_id,
        successes=int(result.success_sum[0, 0]),
        episodes=int(result.counts[0, 0]),
        rate=float(result.success[0, 0]),
        interval=(float(low[0, 0]), float(high[0, 0])),
        mean_return=float(result.mean_return[0, 0]),
        seed=int(seed),
    )
