"""Chunk planning for the transfer matrix: which episodes each chunk of the rollout runs."""

import dataclasses

import numpy as np

from srsa_jax.errors import SrsaError

# A chunk's queue, in episodes per slot, when episodes end at success: longer queues leave a
# smaller share of the chunk to its tail, where slots whose queue is empty wait for the last
# episodes.
QUEUE_PER_SLOT = 8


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
