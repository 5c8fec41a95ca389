"""Batch zero-shot transfer: every source policy on every target task, resumable.

`evaluate_transfer` runs a TransferConfig's episodes of every (source, target) pair in chunks
(srsa_jax.transfer.plan) of the jitted rollout (srsa_jax.transfer.rollout), accumulating and
saving the counts after every chunk (srsa_jax.transfer.results); `transfer_matrix` does so for
the skills of a library, `evaluate_single` for one policy on one task.
"""

import contextlib
import dataclasses
import itertools
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from envs import make_env
from srsa_jax.errors import SrsaError
from srsa_jax.library import Problem, network_fingerprint
from srsa_jax.plots import order_by_reference
from srsa_jax.progress import Heartbeat
from srsa_jax.transfer.plan import QUEUE_PER_SLOT, ChunkLayout, ChunkPlan, plan_chunks, plan_layout
from srsa_jax.transfer.results import (
    CSV_FILE,
    HEATMAP_FILE,
    MATRIX_FILE,
    ProgressInfo,
    Source,
    TransferResult,
    env_config_of,
    load_partial,
    run_identity,
    save_partial,
    write_csv,
    write_heatmap,
)
from srsa_jax.transfer.rollout import (
    SLOT_AXIS,
    PolicyFns,
    default_policy_fns,
    episode_length_of,
    local_mesh,
    make_chunk_rollout,
)


@dataclasses.dataclass(frozen=True)
class TransferConfig:
    """What a transfer run measures and where it keeps it.

    episodes: episodes of every (source, target) pair; seed: their seeding (episode e of every
    pair starts from the same state). chunk_size: env slots of one jitted chunk. out_dir: where
    the matrix file (rewritten after every chunk, resumed by a rerun), its CSV and heatmap go;
    None keeps the run in memory. fresh: ignore a saved run in out_dir. write_outputs: the CSV
    and heatmap at the end. episode_length: None takes the env's. target_indices: the env task
    index of every target (None: target t is task t). stop_at_success: an episode ends when it
    succeeds (success latches, so the counts equal full-length episodes'; returns are up to
    success) and its slot starts the next one; off, every episode runs its full length.
    """

    episodes: int
    seed: int = 0
    chunk_size: int = 4096
    out_dir: str | os.PathLike | None = None
    fresh: bool = False
    write_outputs: bool = True
    episode_length: int | None = None
    target_indices: Sequence[int] | None = None
    stop_at_success: bool = True


class _Tally:
    """The run's per-pair sums, resumed from a saved matrix file and added to chunk by chunk."""

    def __init__(self, num_sources: int, num_targets: int):
        self.success_sum = np.zeros((num_sources, num_targets), np.int64)
        self.counts = np.zeros((num_sources, num_targets), np.int64)
        self.return_sum = np.zeros((num_sources, num_targets), np.float64)

    def resume(self, matrix_path: Path, identity: dict, episodes: int) -> None:
        saved = load_partial(matrix_path)
        if saved is None:
            return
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
        self.success_sum = saved["success_sum"].copy()
        self.counts = saved["counts"].copy()
        self.return_sum = saved["return_sum"].copy()

    def add(self, plan: ChunkPlan, outcome) -> int:
        """Adds a finished chunk's episodes; returns how many it ran."""
        success = np.asarray(outcome.success)
        rewards = np.asarray(outcome.reward_sum, dtype=np.float64)
        rows, cols = np.nonzero(plan.valid)
        pairs = (plan.source_rows[rows], plan.target_index[rows, cols])
        np.add.at(self.success_sum, pairs, (success[rows, cols] > 0.5).astype(np.int64))
        np.add.at(self.counts, pairs, 1)
        np.add.at(self.return_sum, pairs, rewards[rows, cols])
        return len(rows)

    def save(self, path: Path, identity: dict, episodes: int, layout: ChunkLayout) -> None:
        save_partial(
            path, identity, episodes, self.success_sum, self.counts, self.return_sum, layout
        )


def evaluate_transfer(
    sources: Sequence[Source],
    target_ids: Sequence[str],
    env,
    config: TransferConfig,
    *,
    policy: PolicyFns | None = None,
    devices: Sequence | None = None,
    on_chunk: Callable[[int, TransferResult], None] | None = None,
    progress: Callable[[ProgressInfo], None] | None = None,
) -> TransferResult:
    """Runs every source on every target for `config.episodes` episodes (resuming its out_dir).

    `env` is a multi-task env whose task `config.target_indices[t]` (default t) is target t:
    `reset_task(key, index)`. With an out_dir, the matrix file is rewritten atomically after
    every chunk, then `on_chunk(chunk_number, partial_result)` is called (a test hook; raising
    there interrupts the run, which the next call resumes). `progress` gets a ProgressInfo after
    every chunk; `devices` (default the local ones) share every chunk's slots.
    """
    if not sources:
        raise SrsaError("no source policies to evaluate: the library has no usable entries")
    if not target_ids:
        raise SrsaError("no target tasks given: pass a task set or ids with --targets")
    episodes, seed = int(config.episodes), int(config.seed)
    if episodes < 1:
        raise SrsaError(f"episodes {episodes} must be at least 1")
    policy = policy or default_policy_fns()
    env_task_index = np.arange(len(target_ids), dtype=np.int32)
    if config.target_indices is not None:
        env_task_index = np.asarray(config.target_indices, dtype=np.int32)
        if env_task_index.shape != (len(target_ids),):
            raise SrsaError(
                f"{len(config.target_indices)} target indices for {len(target_ids)} targets"
            )
    episode_length = int(config.episode_length or episode_length_of(env))
    mesh = local_mesh(devices)
    num_sources, num_targets = len(sources), len(target_ids)
    identity = run_identity(sources, target_ids, seed, episode_length, env_config_of(env))
    if env_task_index.tolist() != list(range(len(target_ids))):
        identity["target_indices"] = env_task_index.tolist()
    if config.stop_at_success:  # returns end at success: not to be mixed with full-length ones
        identity["stop_at_success"] = True
    out_dir = Path(config.out_dir) if config.out_dir is not None else None
    matrix_path = out_dir / MATRIX_FILE if out_dir is not None else None

    tally = _Tally(num_sources, num_targets)
    if matrix_path is not None and not config.fresh:
        tally.resume(matrix_path, identity, episodes)

    layout = plan_layout(
        num_sources,
        num_targets,
        episodes,
        config.chunk_size,
        mesh.size,
        QUEUE_PER_SLOT if config.stop_at_success else 1,
    )
    rollout = make_chunk_rollout(
        env, policy, episode_length, mesh, layout.slots_per_source, config.stop_at_success
    )
    replicated = NamedSharding(mesh, P())
    slot_sharding = NamedSharding(mesh, P(None, SLOT_AXIS))
    stacked_all = jax.tree.map(lambda *leaves: np.stack(leaves), *[s.params for s in sources])
    seed_array = jnp.uint32(seed)

    def result(wall_s: float, episodes_run: int, paths=None) -> TransferResult:
        return TransferResult(
            source_ids=identity["source_ids"],
            target_ids=list(target_ids),
            success_sum=tally.success_sum.copy(),
            counts=tally.counts.copy(),
            return_sum=tally.return_sum.copy(),
            seed=seed,
            episodes=episodes,
            paths=dict(paths or {}),
            wall_s=wall_s,
            episodes_run=episodes_run,
            layout=layout,
        )

    params_cache: dict = {}

    def dispatch(plan: ChunkPlan):
        """Starts a chunk on the devices (asynchronously); the rows' stacked parameters are
        reused while consecutive chunks run the same sources."""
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
    in_flight = None
    chunk_number = 0
    # One chunk runs on the devices while the previous one's outcome is tallied.
    for plan in itertools.chain(plan_chunks(tally.counts.copy(), episodes, layout), [None]):
        upcoming = dispatch(plan) if plan is not None else None
        try:
            if in_flight is not None:
                ran = tally.add(*in_flight)
                episodes_run += ran
                chunk_number += 1
                now = time.perf_counter()
                if steady_start is None:
                    steady_start = now
                else:
                    steady_episodes += ran
                if matrix_path is not None:
                    tally.save(matrix_path, identity, episodes, layout)
                if progress is not None:
                    steady_rate = steady_episodes / max(now - steady_start, 1e-9)
                    rate = steady_rate if steady_episodes else episodes_run / max(now - start, 1e-9)
                    done = int(tally.counts.sum())
                    progress(
                        ProgressInfo(
                            pairs_done=int(np.sum(tally.counts >= episodes)),
                            pairs_total=num_sources * num_targets,
                            episodes_done=done,
                            episodes_total=total_episodes,
                            episodes_per_s=rate,
                            eta_s=(total_episodes - done) / rate if rate > 0 else math.inf,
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
        tally.save(matrix_path, identity, episodes, layout)
        paths["npz"] = matrix_path
    final = result(wall_s, episodes_run, paths)
    if config.write_outputs and out_dir is not None:
        paths["csv"] = write_csv(final, out_dir / CSV_FILE)
        paths["png"] = write_heatmap(final, out_dir / HEATMAP_FILE)
        final = dataclasses.replace(final, paths=paths)
    return final


def order_sources(
    source_ids: Sequence[str], target_ids: Sequence[str], reference: Sequence[str] | None = None
) -> list[str]:
    """Sources in task-set order: by position among the targets (or `reference`), then by id."""
    reference = list(reference) if reference is not None else list(target_ids)
    return [source_ids[i] for i in order_by_reference(list(source_ids), reference)]


def load_sources(library, source_ids: Sequence[str] | None = None, target_ids=()):
    """(sources in task-set order, problems): entries that fail to load or whose network differs
    from the majority are skipped and reported by id."""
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
    devices: Sequence | None = None,
    on_chunk: Callable[[int, TransferResult], None] | None = None,
    progress: Callable[[ProgressInfo], None] | None = None,
    announce: str | None = None,
    **config_fields,
) -> TransferResult:
    """Every usable library skill (or `source_ids`) zero-shot on every target task.

    `out_path` is the output directory (transfer_matrix.npz, .csv, .png); None keeps it in
    memory. Bad library entries are reported in `result.problems` and skipped. `announce`
    names the run on stdout: what builds and compiles first, a heartbeat, and (when `progress`
    is None) a progress line a chunk. Other keyword arguments are TransferConfig fields
    (fresh, episode_length, stop_at_success). `env_factory(target_ids)` may return an env over
    more tasks (its `task_ids`): each target is then played as its task there.
    """
    with Heartbeat(announce) if announce is not None else contextlib.nullcontext() as beat:
        if beat is not None:
            beat.say(
                f"{announce}: building the env, then the first chunk compiles (1-2 min on a GPU)"
            )
            progress = progress or (lambda info: beat.say(info.line()))
        sources, problems = load_sources(library, source_ids, target_ids)
        env = (env_factory or default_env_factory)(list(target_ids))
        env_ids = list(getattr(env, "task_ids", None) or [])
        if "target_indices" not in config_fields and env_ids and env_ids != list(target_ids):
            # an env over more tasks than the targets (one env, one compile, for every call)
            missing = [t for t in target_ids if t not in env_ids]
            if missing:
                raise SrsaError(f"the env of the transfer matrix lacks the targets {missing[:3]}")
            config_fields["target_indices"] = [env_ids.index(t) for t in target_ids]
        config = TransferConfig(episodes, seed, chunk_size, out_path, **config_fields)
        result = evaluate_transfer(
            sources,
            target_ids,
            env,
            config,
            policy=policy,
            devices=devices,
            on_chunk=on_chunk,
            progress=progress,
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
    devices: Sequence | None = None,
    **config_fields,
) -> PairEvaluation:
    """One policy on one task, with the seeding of the transfer matrix (its diagonal entry).

    `env` may be a multi-task env holding `task_id` (in its `task_ids`); else it is taken to be a
    single-task env of `task_id`. On the matrix's own env the result equals its diagonal entry
    exactly; on a single-task env it can differ where the env's physics is not bitwise the same
    for a task alone and among others. Other keyword arguments are TransferConfig fields.
    """
    if env is None:
        env = (env_factory or default_env_factory)([task_id])
    env_ids = list(getattr(env, "task_ids", None) or [])
    target_indices = [env_ids.index(task_id)] if task_id in env_ids else [0]
    config = TransferConfig(
        episodes,
        seed,
        chunk_size,
        write_outputs=False,
        target_indices=target_indices,
        **config_fields,
    )
    result = evaluate_transfer(
        [Source(task_id, params)], [task_id], env, config, policy=policy, devices=devices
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
