"""Skill retrieval: rank the library's source tasks for a target task.

One interface, `retrieve(method, sources, target, ...)`, for SRSA and every baseline (seed A.4.3,
A.10). Scores are "higher is better": predicted success for srsa, minus the distance for the
nearest-feature methods, cosine similarity for cosine, and the fraction of votes for the voting
methods (ties broken by the mean distance of the votes a source won, smaller first).
"""

import dataclasses
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from srsa_jax.errors import SrsaError
from srsa_jax.features.data import TaskSplit, TransferMatrix
from srsa_jax.features.predictor import TrainedPredictor, predict_success
from srsa_jax.features.record import TaskFeatures

METHODS = ("srsa", "geometry", "forward", "behavior", "signature", "l1", "l2", "cosine")
RANDOM = "random"  # evaluate_retrieval only: the expected success of a random library skill


def _check(method: str, sources: Sequence[TaskFeatures], library: str | None) -> None:
    if method not in METHODS:
        raise SrsaError(f"unknown retrieval method {method!r}; choose one of {', '.join(METHODS)}")
    if not sources:
        where = library if library is not None else "(given)"
        raise SrsaError(
            f"the skill library at {where} is empty: add skills with srsa library add/build"
        )


def _rank(ids: Sequence[str], scores: np.ndarray, tiebreak: np.ndarray | None = None):
    tiebreak = np.zeros(len(ids)) if tiebreak is None else tiebreak
    order = sorted(range(len(ids)), key=lambda i: (-scores[i], tiebreak[i], ids[i]))
    return [(ids[i], float(scores[i])) for i in order]


@jax.jit
def _nearest_in_chunk(queries: jax.Array, keys: jax.Array, keys_sq: jax.Array):
    """queries (Q, D), keys (K, D), keys_sq (K,) -> nearest key index (Q,), L2 distance (Q,)."""
    d2 = jnp.sum(queries**2, -1)[:, None] + keys_sq[None] - 2.0 * queries @ keys.T
    return jnp.argmin(d2, axis=-1), jnp.sqrt(jnp.maximum(jnp.min(d2, axis=-1), 0.0))


def _nearest_source(queries: np.ndarray, keys: np.ndarray, chunk: int = 1024):
    """For each query (Q, D): index of and L2 distance to the nearest key (K, D)."""
    keys_j = jnp.asarray(keys, jnp.float32)
    keys_sq = jnp.sum(keys_j**2, axis=-1)
    indices, distances = [], []
    for begin in range(0, len(queries), chunk):
        block = np.asarray(queries[begin : begin + chunk], np.float32)
        padded = np.zeros((chunk, block.shape[1]), np.float32)  # one compiled shape per library
        padded[: len(block)] = block
        i, d = _nearest_in_chunk(jnp.asarray(padded), keys_j, keys_sq)
        indices.append(np.asarray(i)[: len(block)])
        distances.append(np.asarray(d)[: len(block)])
    return np.concatenate(indices), np.concatenate(distances)


def _vote(sources: Sequence[TaskFeatures], target_items: np.ndarray, field: str):
    """Matches every target item to the nearest item of any source; scores = vote fractions."""
    source_items = [getattr(s, field) for s in sources]
    owner = np.concatenate([np.full(len(x), i) for i, x in enumerate(source_items)])
    nearest, distance = _nearest_source(target_items, np.concatenate(source_items))
    winners = owner[nearest]
    votes = np.bincount(winners, minlength=len(sources)).astype(np.float64)
    mean_distance = np.full(len(sources), np.inf)
    for i in np.unique(winners):
        mean_distance[i] = distance[winners == i].mean()
    return votes / max(len(target_items), 1), mean_distance


def retrieve(
    method: str,
    sources: Sequence[TaskFeatures],
    target: TaskFeatures,
    *,
    predictor: TrainedPredictor | None = None,
    library: str | None = None,
    source_success: Mapping[str, float] | None = None,
) -> list[tuple[str, float]]:
    """Ranks every source task for `target`, best first, as (source id, score).

    Args:
      method: one of METHODS.
      sources: the library's per-source feature records.
      target: the target task's record.
      predictor: F, needed by "srsa" (with `srsa_samples` on every record).
      library: the library's location, only for error messages.
      source_success: {source id: own-task success}, read by an F trained with it (seed A.7).
    """
    _check(method, sources, library)
    ids = [s.task_id for s in sources]
    if method == "srsa":
        if predictor is None:
            raise SrsaError("method srsa needs a trained predictor: run srsa predictor train")
        missing = [s.task_id for s in (*sources, target) if s.srsa_samples is None]
        if missing:
            raise SrsaError(
                f"tasks {missing[:5]} have no features from the predictor's fine-tuned encoders: "
                "re-encode them with the predictor (srsa retrieve --predictor DIR)"
            )
        source_samples = np.stack([s.srsa_samples for s in sources], axis=1)  # (M, S, D)
        target_samples = target.srsa_samples[:, None]  # (M, 1, D)
        rates = None
        if predictor.source_success:
            unknown = [i for i in ids if source_success is None or i not in source_success]
            if unknown:
                raise SrsaError(
                    f"this F reads each source's own-task success; none given for {unknown[:5]}: "
                    "pass source_success (e.g. the transfer matrix diagonal)"
                )
            rates = jnp.asarray([source_success[i] for i in ids], jnp.float32)
        scores = predict_success(
            predictor.params,
            jnp.asarray(source_samples),
            jnp.asarray(target_samples),
            predictor.hidden,
            rates,
        )
        return _rank(ids, np.asarray(scores)[:, 0])
    if method in ("behavior", "signature"):
        field = "behavior" if method == "behavior" else "signatures"
        scores, mean_distance = _vote(sources, getattr(target, field), field)
        return _rank(ids, scores, mean_distance)
    if method == "geometry":
        vectors, query = np.stack([s.geometry for s in sources]), target.geometry
    elif method == "forward":
        vectors, query = np.stack([s.dynamics for s in sources]), target.dynamics
    else:
        vectors, query = np.stack([s.concatenated for s in sources]), target.concatenated
    vectors, query = vectors.astype(np.float64), query.astype(np.float64)
    if method == "cosine":
        norms = np.linalg.norm(vectors, axis=1) * np.linalg.norm(query)
        scores = vectors @ query / np.maximum(norms, 1e-12)
    elif method == "l1":
        scores = -np.abs(vectors - query).sum(axis=1)
    else:
        scores = -np.linalg.norm(vectors - query, axis=1)
    return _rank(ids, scores)


# ----------------------------------------------------------------------------- evaluation


def oracle_choice(
    matrix: TransferMatrix, target: str, sources: Sequence[str] | None = None
) -> tuple[str, float]:
    """The source (among `sources`, default all) with the highest measured success on target."""
    if target not in matrix.target_ids:
        raise SrsaError(f"task {target} is not a target of the transfer matrix")
    candidates = [
        s for s in (matrix.source_ids if sources is None else sources) if s in matrix.source_ids
    ]
    if not candidates:
        raise SrsaError(f"no candidate sources for {target} in the transfer matrix")
    col = matrix.target_ids.index(target)
    values = [matrix.success[matrix.source_ids.index(s), col] for s in candidates]
    best = int(np.argmax(values))
    return candidates[best], float(values[best])


@dataclasses.dataclass(frozen=True)
class RetrievalEvaluation:
    method: str
    per_target: dict  # target -> {"retrieved", "success", "oracle", "oracle_success"}
    mean_success: float  # mean measured success of the retrieved skills over test targets
    mean_oracle: float  # same for the best possible choice


def evaluate_retrieval(
    method: str,
    matrix: TransferMatrix,
    split: TaskSplit,
    features: dict[str, TaskFeatures],
    *,
    predictor: TrainedPredictor | None = None,
    source_success: Mapping[str, float] | None = None,
) -> RetrievalEvaluation:
    """Retrieves a skill for every test target from the prior (train) tasks' sources and scores
    it by the measured zero-shot success; test tasks are never candidate sources. Method
    "random" scores the expected success of a uniformly random source (the column mean)."""
    test = set(split.test)
    candidates = [s for s in matrix.source_ids if s not in test and s in features]
    sources = [features[s] for s in candidates]
    per_target = {}
    for target in split.test:
        if target not in features:
            raise SrsaError(f"no features for test task {target}: encode it first")
        oracle, oracle_success = oracle_choice(matrix, target, candidates)
        if method == RANDOM:
            chosen = None
            success = float(np.mean([matrix.entry(s, target) for s in candidates]))
        else:
            ranking = retrieve(
                method,
                sources,
                features[target],
                predictor=predictor,
                source_success=source_success,
            )
            chosen = ranking[0][0]
            success = matrix.entry(chosen, target)
        per_target[target] = {
            "retrieved": chosen,
            "success": success,
            "oracle": oracle,
            "oracle_success": oracle_success,
        }
    return RetrievalEvaluation(
        method=method,
        per_target=per_target,
        mean_success=float(np.mean([v["success"] for v in per_target.values()])),
        mean_oracle=float(np.mean([v["oracle_success"] for v in per_target.values()])),
    )
