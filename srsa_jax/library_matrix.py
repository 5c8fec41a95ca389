"""The transfer matrix among a growing library's skills, measured incrementally: pieces
measured for earlier library sizes are read back, only the new pairs are run (continual
learning trains F on it at the start of every batch)."""

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError


def _measured(pieces: list[dict], ids: Sequence[str]):
    """(success_sum, counts) [len(ids)]^2 from transfer-result pieces (source, target keyed)."""
    index = {t: i for i, t in enumerate(ids)}
    success_sum = np.zeros((len(ids), len(ids)))
    counts = np.zeros((len(ids), len(ids)))
    for piece in pieces:
        for s, source in enumerate(piece["source_ids"]):
            for t, target in enumerate(piece["target_ids"]):
                if source in index and target in index:
                    success_sum[index[source], index[target]] = piece["success_sum"][s][t]
                    counts[index[source], index[target]] = piece["counts"][s][t]
    return success_sum, counts


def library_matrix(
    library,
    ids: Sequence[str],
    work: Path,
    config: ConfigDict,
    env_factory: Callable[[Sequence[str]], Any],
    print_fn=print,
):
    """The transfer matrix among the library skills `ids`, measuring only missing pairs.

    Pieces already measured (earlier batches) are read back from <work>/matrix; the new pairs
    (new sources on every task, old sources on the new tasks) are measured with
    srsa_jax.transfer (resumable per piece).
    """
    from srsa_jax import transfer
    from srsa_jax.features.data import TransferMatrix

    folder = work / "matrix"
    folder.mkdir(parents=True, exist_ok=True)
    pieces = []
    for path in sorted(folder.glob("*/" + transfer.MATRIX_FILE)):
        saved = transfer.load_partial(path)
        if saved is not None and bool(saved["complete"]):
            pieces.append(
                {
                    "source_ids": [str(s) for s in saved["source_ids"]],
                    "target_ids": [str(t) for t in saved["target_ids"]],
                    "success_sum": saved["success_sum"],
                    "counts": saved["counts"],
                }
            )
    _, counts = _measured(pieces, ids)
    known = [t for i, t in enumerate(ids) if counts[i, i] > 0]
    new = [t for t in ids if t not in known]
    runs = []
    if new:
        runs.append((f"n{len(ids):04d}-rows", new, list(ids)))
        if known:
            runs.append((f"n{len(ids):04d}-cols", known, new))
    tcfg = config.transfer
    for name, sources, targets in runs:
        print_fn(f"transfer matrix: {len(sources)} skills x {len(targets)} tasks ({name})")
        result = transfer.transfer_matrix(
            library,
            targets,
            int(tcfg.episodes),
            int(tcfg.seed),
            int(tcfg.chunk_size),
            folder / name,
            source_ids=sources,
            env_factory=env_factory,
        )
        if result.problems:
            raise SrsaError(f"library skills could not be evaluated: {result.problems[:3]}")
        pieces.append(
            {
                "source_ids": result.source_ids,
                "target_ids": result.target_ids,
                "success_sum": result.success_sum,
                "counts": result.counts,
            }
        )
    success_sum, counts = _measured(pieces, ids)
    with np.errstate(invalid="ignore", divide="ignore"):
        success = np.where(counts > 0, success_sum / np.maximum(counts, 1), 0.0)
    return TransferMatrix(
        success.astype(np.float32), counts.astype(np.float32), tuple(ids), tuple(ids)
    )
