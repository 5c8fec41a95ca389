"""Artefacts the experiments keep on disk between processes and machines: task feature records,
trained predictors F (with the feature samples they read) and the transfer matrix. Each is a
small npz: a record a few KB, an F with its samples under a megabyte for 117 tasks."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from srsa_jax import adapt as adaptation
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_save_npz, load_npz, read_json

RECORDS_ID = "experiments"


def own_success(matrix) -> dict[str, float]:
    """Each task's specialist on its own task: the transfer matrix diagonal."""
    return {t: matrix.entry(t, t) for t in matrix.source_ids if t in matrix.target_ids}


def load_matrix(cache: Path):
    from srsa_jax import transfer
    from srsa_jax.features.data import load_transfer_matrix

    path = Path(cache) / "transfer" / transfer.MATRIX_FILE
    if not path.is_file():
        raise SrsaError(
            f"no transfer matrix at {path}: run `python -m experiments.study --stage matrix` "
            "on the machine holding the library, or copy its transfer/ folder here"
        )
    saved = transfer.load_partial(path)
    if saved is None or not bool(saved["complete"]):
        raise SrsaError(f"the transfer matrix at {path} is unfinished: rerun --stage matrix")
    return load_transfer_matrix(path)


def config_id(*configs) -> str:
    """A short digest of configs (ConfigDicts or plain values): what names the artefacts
    they make, so a changed config does not pick up artefacts of the old one."""
    plain = [c.to_dict() if hasattr(c, "to_dict") else c for c in configs]
    text = json.dumps(plain, sort_keys=True, default=str)
    return hashlib.sha1(text.encode()).hexdigest()[:12]


class RecordCache:
    """A FeatureSpace whose records are kept as npz files under `folder` (so retrieval runs
    where the disassembly paths are not); F is trained by the space behind it. With
    `encoders_dir`, records count only when they were made by the encoders saved there and
    those were trained with `features_config` (else they are encoded again)."""

    def __init__(
        self,
        factory: Callable[[], adaptation.FeatureSpace],
        folder: Path,
        encoders_dir: Path | None = None,
        features_config=None,
    ):
        self._factory = factory
        self._space = None
        self.folder = Path(folder)
        self.encoders_dir = None if encoders_dir is None else Path(encoders_dir)
        self.features_config = features_config

    def encoders_id(self) -> str:
        """The id of the current encoders ("" when none are saved for this config)."""
        from srsa_jax.features import store

        if self.encoders_dir is None:
            return RECORDS_ID
        path = self.encoders_dir / store.DESCRIPTION_FILE
        if not path.is_file():
            return ""
        description = read_json(
            path, "feature encoders description", f"delete {self.encoders_dir} to train them again"
        )
        if not store.trained_with(description, self.features_config):
            return ""
        return str(description["encoders_id"])

    def space(self) -> adaptation.FeatureSpace:
        if self._space is None:
            self._space = self._factory()
        return self._space

    def records(self, task_ids: Sequence[str]) -> dict:
        from srsa_jax.features import store

        current = self.encoders_id()
        found = store.read_feature_cache(self.folder, list(task_ids), current) if current else {}
        missing = [t for t in task_ids if t not in found]
        if missing:
            new = self.space().records(missing)
            store.write_feature_cache(self.folder, list(new.values()), self.encoders_id())
            found.update(new)
        return {t: found[t] for t in task_ids}

    def fit_predictor(self, matrix, train_ids, seed, source_success=None):
        return self.space().fit_predictor(matrix, train_ids, seed, source_success)

    def fit_predictors(self, matrix, train_sets, seeds, source_success=None):
        """The space's Fs side by side where it trains them so, else one after another."""
        space = self.space()
        if hasattr(space, "fit_predictors"):
            return space.fit_predictors(matrix, train_sets, seeds, source_success)
        return [
            space.fit_predictor(matrix, ids, seed, source_success)
            for ids, seed in zip(train_sets, seeds, strict=True)
        ]


def fit_path(
    cache: Path, matrix, train_ids, seed: int, source_success: bool, features_id: str = ""
) -> Path:
    """Where F of this matrix, training tasks, seed and features (`features_id`: the
    encoders' and the predictor config's ids) is kept."""
    digest = hashlib.sha1(features_id.encode())
    digest.update(np.ascontiguousarray(matrix.success, np.float32).tobytes())
    digest.update(np.ascontiguousarray(matrix.counts, np.float32).tobytes())
    digest.update(",".join([*matrix.source_ids, "|", *matrix.target_ids]).encode())
    digest.update(",".join(sorted(train_ids)).encode())
    kind = "-success" if source_success else ""
    return Path(cache) / "fits" / f"f-s{int(seed)}{kind}-{digest.hexdigest()[:16]}.npz"


def save_fit(path: Path, fit: adaptation.PredictorFit, task_ids: Sequence[str]) -> None:
    import jax
    from flax import serialization

    records = fit.with_samples(list(task_ids))
    samples = np.stack([np.asarray(records[t].srsa_samples, np.float32) for t in task_ids])
    params = serialization.msgpack_serialize(
        serialization.to_state_dict(jax.device_get(fit.predictor.params))
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_npz(
        path,
        task_ids=np.asarray(list(task_ids)),
        samples=samples,
        params=np.frombuffer(params, np.uint8),
        hidden=np.asarray(int(fit.predictor.hidden)),
        source_success=np.asarray(bool(fit.predictor.source_success)),
    )


def load_fit(path: Path, space: adaptation.FeatureSpace) -> adaptation.PredictorFit | None:
    """The F saved at `path` (None if there is none); records come from `space`."""
    from flax import serialization

    from srsa_jax.retrieval import TrainedPredictor

    if not Path(path).is_file():
        return None
    arrays = load_npz(
        path,
        "trained predictor F",
        ("task_ids", "samples", "params", "hidden", "source_success"),
        fix="delete it; the next run trains F again",
    )
    params = serialization.msgpack_restore(arrays["params"].tobytes())
    predictor = TrainedPredictor(params, int(arrays["hidden"]), bool(arrays["source_success"]))
    index = {str(t): k for k, t in enumerate(arrays["task_ids"])}
    samples = arrays["samples"]

    def with_samples(task_ids):
        table = space.records(list(task_ids))
        return {t: r.with_srsa_samples(samples[index[t]]) for t, r in table.items()}

    return adaptation.PredictorFit(predictor, with_samples)
