"""Transfer-matrix results: the result type, the resumable matrix file, its CSV and heatmap.

A run's state is `counts[s, t]` (episodes 0..counts-1 of the pair are done) and
`success_sum[s, t]`, saved atomically after every chunk with the run's identity (sources,
targets, seed, env), so a rerun of the same run resumes from there with any chunk size.
"""

import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from srsa_jax.io import atomic_save_npz, atomic_write_text, corrupt_file_error, load_npz
from srsa_jax.plots import heatmap
from srsa_jax.progress import format_duration
from srsa_jax.transfer.plan import ChunkLayout

MATRIX_FILE = "transfer_matrix.npz"
CSV_FILE = "transfer_matrix.csv"
HEATMAP_FILE = "transfer_matrix.png"
# The arrays `load_partial` needs of a matrix file (save_partial writes them all).
MATRIX_ARRAYS = (
    "identity",
    "success_sum",
    "counts",
    "return_sum",
    "source_ids",
    "target_ids",
    "episodes",
    "complete",
)
MATRIX_FIX = "delete it (or pass --fresh) and rerun the transfer matrix"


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

    def line(self) -> str:
        """The progress as one line: pairs, episodes, rate, elapsed and left."""
        return (
            f"pairs {self.pairs_done}/{self.pairs_total}  episodes {self.episodes_done:,}/"
            f"{self.episodes_total:,}  {self.episodes_per_s:,.0f} episodes/s  "
            f"elapsed {format_duration(self.elapsed_s)}  left {format_duration(self.eta_s)}"
        )


def run_identity(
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


def env_config_of(env) -> Any:
    config = getattr(env, "config", None) or getattr(env, "_config", None)
    if config is None:
        return None
    to_dict = getattr(config, "to_dict", None)
    config = to_dict() if to_dict is not None else config
    return json.loads(json.dumps(config, sort_keys=True, default=str))


def load_partial(path: str | os.PathLike) -> dict | None:
    """A saved (maybe partial) matrix file: a dict of arrays plus `identity`; None if absent; a
    one-line SrsaError naming the file when it is truncated, corrupt or lacks an array."""
    path = Path(path)
    if not path.exists():
        return None
    arrays = load_npz(path, "transfer matrix", required=MATRIX_ARRAYS, fix=MATRIX_FIX)
    try:
        identity = json.loads(str(arrays["identity"]))
    except json.JSONDecodeError as err:
        raise corrupt_file_error(path, "transfer matrix", f"identity: {err}", MATRIX_FIX) from None
    if not isinstance(identity, dict):
        raise corrupt_file_error(path, "transfer matrix", "identity is not an object", MATRIX_FIX)
    arrays["identity"] = identity
    return arrays


def save_partial(
    path: Path, identity: dict, episodes: int, success_sum, counts, return_sum, layout: ChunkLayout
) -> None:
    """Writes the (maybe partial) matrix file atomically, in the format `load_partial` reads."""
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
