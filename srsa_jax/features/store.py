"""On-disk formats of the features: trained encoders, the trained predictor, per-task feature cache.

    <features>/description.json       config, training losses, data description, encoders id
    <features>/encoders/              orbax: params of every network and the data normalisers
    <features>/features/<task_id>.npz per-task TaskFeatures from these encoders (the cache)
    <predictor>/description.json      config, losses, split, evaluation, predictor id, encoders id
    <predictor>/model/                orbax: F params and fine-tuned encoder params, every seed
    <predictor>/features/<task_id>.npz per-task srsa_samples under the fine-tuned encoders

A task feature file carries the id of the encoders (and predictor) that made it, so a stale cache
(or a skill library entry's features.npz from other encoders) is recognised and re-encoded.
"""

import datetime
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import jax
import numpy as np
from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError
from srsa_jax.features.data import Normalizer
from srsa_jax.features.pipeline import FeatureEncoders
from srsa_jax.features.record import TaskFeatures
from srsa_jax.io import (
    atomic_save_npz,
    atomic_write_json,
    json_default,
    load_npz,
    read_json,
    restore_tree_on_host,
)

DESCRIPTION_FILE = "description.json"
ENCODERS_DIR = "encoders"
MODEL_DIR = "model"
FEATURES_DIR = "features"
FORMAT_VERSION = 1


def _save_tree(path: Path, tree: Any) -> None:
    """orbax save into a fresh folder, swapped into place (a crash leaves the old or the new)."""
    import orbax.checkpoint as ocp

    path = path.absolute()
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.parent / f".{path.name}.{uuid.uuid4().hex}"
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(staging, jax.tree.map(np.asarray, tree))
    if hasattr(checkpointer, "wait_until_finished"):
        checkpointer.wait_until_finished()
    old = path.parent / f".{path.name}.old.{uuid.uuid4().hex}"
    if path.exists():
        os.rename(path, old)
    os.rename(staging, path)
    shutil.rmtree(old, ignore_errors=True)


def _load_tree(path: Path) -> Any:
    if not path.is_dir():
        raise SrsaError(f"no checkpoint at {path}")
    return restore_tree_on_host(path)


def _read_description(directory: Path, what: str, command: str) -> dict:
    path = Path(directory) / DESCRIPTION_FILE
    if not path.is_file():
        raise SrsaError(f"no {what} at {directory} (missing {DESCRIPTION_FILE}): run {command}")
    return read_json(path, f"{what} description", f"delete {directory} and run {command} again")


def _loss_summary(losses: dict[str, np.ndarray]) -> dict:
    return {
        name: {
            "first": float(np.asarray(v).reshape(len(v), -1)[0].mean()),
            "last": float(np.asarray(v).reshape(len(v), -1)[-1].mean()),
            "curve": np.asarray(v).tolist(),
        }
        for name, v in losses.items()
        if len(v)
    }


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- encoders


def save_encoders(
    directory: str | os.PathLike,
    encoders: FeatureEncoders,
    losses: dict[str, np.ndarray],
    data_description: dict,
) -> str:
    """Writes the encoders and their description; returns the new encoders id."""
    directory = Path(directory)
    encoders_id = uuid.uuid4().hex[:12]
    tree = {
        "geometry": encoders.geometry,
        "dynamics": encoders.dynamics,
        "action": encoders.action,
        "behavior": encoders.behavior,
        "state_norm": {"mean": encoders.state_norm.mean, "std": encoders.state_norm.std},
        "action_norm": {"mean": encoders.action_norm.mean, "std": encoders.action_norm.std},
    }
    _save_tree(directory / ENCODERS_DIR, tree)
    atomic_write_json(
        directory / DESCRIPTION_FILE,
        {
            "format_version": FORMAT_VERSION,
            "kind": "srsa_jax feature encoders",
            "encoders_id": encoders_id,
            "created": _now(),
            "config": encoders.config.to_dict(),
            "losses": _loss_summary(losses),
            "data": data_description,
        },
    )
    return encoders_id


def trained_with(description: dict, config) -> bool:
    """Whether encoders of this description were trained with `config` (compared as the JSON
    that save_encoders writes)."""

    def text(value):
        return json.dumps(value, sort_keys=True, default=json_default)

    return text(description.get("config")) == text(json.loads(text(config.to_dict())))


def load_encoders(directory: str | os.PathLike) -> tuple[FeatureEncoders, dict]:
    """(encoders, description) from a directory written by `save_encoders`."""
    directory = Path(directory)
    description = _read_description(directory, "trained feature encoders", "srsa features train")
    tree = _load_tree(directory / ENCODERS_DIR)
    encoders = FeatureEncoders(
        config=ConfigDict(description["config"]),
        geometry=tree["geometry"],
        dynamics=tree["dynamics"],
        action=tree["action"],
        behavior=tree["behavior"],
        state_norm=Normalizer(**tree["state_norm"]),
        action_norm=Normalizer(**tree["action_norm"]),
    )
    return encoders, description


# ----------------------------------------------------------------------------- predictor


def save_predictor(directory: str | os.PathLike, result, description: dict) -> str:
    """Writes F and the fine-tuned encoders of every seed; returns the new predictor id."""
    directory = Path(directory)
    predictor_id = uuid.uuid4().hex[:12]
    _save_tree(directory / MODEL_DIR, result.params)
    atomic_write_json(
        directory / DESCRIPTION_FILE,
        {
            "format_version": FORMAT_VERSION,
            "kind": "srsa_jax transfer predictor",
            "predictor_id": predictor_id,
            "created": _now(),
            "config": result.config.to_dict(),
            "losses": _loss_summary({"transfer_bce": result.losses}),
            **description,
        },
    )
    return predictor_id


def load_predictor(directory: str | os.PathLike, seed_index: int = 0):
    """(TrainedPredictor, fine-tuned encoder params, predictor config, description) of one seed."""
    from srsa_jax.features.predictor import TrainedPredictor, seed_params

    directory = Path(directory)
    description = _read_description(directory, "trained transfer predictor", "srsa predictor train")
    config = ConfigDict(description["config"])
    if not 0 <= seed_index < config.num_seeds:
        raise SrsaError(f"seed {seed_index} not in the predictor's {config.num_seeds} seeds")
    params = seed_params(_load_tree(directory / MODEL_DIR), seed_index)
    predictor = TrainedPredictor(params["predictor"], hidden=config.hidden)
    return predictor, params["encoders"], config, description


# ----------------------------------------------------------------------------- task features


def feature_cache_path(directory: str | os.PathLike, task_id: str) -> Path:
    return Path(directory) / FEATURES_DIR / f"{task_id}.npz"


def task_features_arrays(
    record: TaskFeatures, encoders_id: str, predictor_id: str | None = None
) -> dict[str, np.ndarray]:
    """The arrays of one feature file (what a skill library entry's features.npz holds too)."""
    arrays = {
        "format_version": np.asarray(FORMAT_VERSION),
        "task_id": np.asarray(record.task_id),
        "encoders_id": np.asarray(encoders_id),
        "geometry": record.geometry,
        "dynamics": record.dynamics,
        "action": record.action,
        "behavior": record.behavior,
        "signatures": record.signatures,
    }
    if record.srsa_samples is not None:
        arrays["srsa_samples"] = record.srsa_samples
        arrays["predictor_id"] = np.asarray(predictor_id or "")
    return arrays


def save_task_features(
    path: str | os.PathLike, record: TaskFeatures, encoders_id: str, predictor_id=None
) -> None:
    atomic_save_npz(path, **task_features_arrays(record, encoders_id, predictor_id))


def load_task_features(path: str | os.PathLike) -> tuple[TaskFeatures, dict]:
    """(record, {"encoders_id", "predictor_id"}) of a feature file."""
    required = ("task_id", "encoders_id", "geometry", "dynamics", "action", "behavior")
    required += ("signatures",)
    arrays = load_npz(path, "task features", required, fix="delete it and re-encode the task")
    record = TaskFeatures(
        task_id=str(arrays["task_id"]),
        geometry=arrays["geometry"].astype(np.float32),
        dynamics=arrays["dynamics"].astype(np.float32),
        action=arrays["action"].astype(np.float32),
        behavior=arrays["behavior"].astype(np.float32),
        signatures=arrays["signatures"].astype(np.float32),
        srsa_samples=arrays["srsa_samples"].astype(np.float32)
        if "srsa_samples" in arrays
        else None,
    )
    meta = {
        "encoders_id": str(arrays["encoders_id"]),
        "predictor_id": str(arrays["predictor_id"]) if "predictor_id" in arrays else None,
    }
    return record, meta


def write_feature_cache(
    directory: str | os.PathLike,
    records: list[TaskFeatures],
    encoders_id: str,
    predictor_id: str | None = None,
) -> None:
    for record in records:
        save_task_features(
            feature_cache_path(directory, record.task_id), record, encoders_id, predictor_id
        )


def read_feature_cache(
    directory: str | os.PathLike,
    task_ids: list[str],
    encoders_id: str,
    predictor_id: str | None = None,
) -> dict[str, TaskFeatures]:
    """The cached records of those tasks that were made by these encoders (and predictor);
    missing or stale ones are left out (encode them)."""
    found = {}
    for task_id in task_ids:
        path = feature_cache_path(directory, task_id)
        if not path.is_file():
            continue
        record, meta = load_task_features(path)
        if meta["encoders_id"] != encoders_id:
            continue
        if predictor_id is not None and meta["predictor_id"] != predictor_id:
            continue
        found[task_id] = record
    return found


def features_for_tasks(
    features_dir: str | os.PathLike,
    task_ids: list[str],
    *,
    dataset_dir=None,
    predictor_dir: str | os.PathLike | None = None,
    known: dict[str, TaskFeatures] | None = None,
    automate_dir=None,
) -> dict[str, TaskFeatures]:
    """Records of every task under the encoders in `features_dir` (and, with `predictor_dir`, with
    srsa_samples under its fine-tuned encoders): from `known` (e.g. a library entry's file, checked
    by the caller), else the caches, else encoded now from the task's meshes and its disassembly
    paths in `dataset_dir` (default: the one the encoders were trained on) and cached."""
    from srsa_jax.features.pipeline import encode_tasks, load_task_data, srsa_feature_samples

    encoders, description = load_encoders(features_dir)
    encoders_id = description["encoders_id"]
    records = dict(known or {})
    wanted = [t for t in task_ids if t not in records]
    records.update(read_feature_cache(features_dir, wanted, encoders_id))
    predictor = None
    if predictor_dir is not None:
        _, finetuned, predictor_config, predictor_description = load_predictor(predictor_dir)
        predictor = (finetuned, predictor_config, predictor_description["predictor_id"])
        cached = read_feature_cache(predictor_dir, task_ids, encoders_id, predictor[2])
        for task_id, record in cached.items():
            if task_id in records:
                records[task_id] = records[task_id].with_srsa_samples(record.srsa_samples)
    missing = [t for t in task_ids if t not in records]
    missing_srsa = [
        t
        for t in task_ids
        if predictor is not None and t in records and records[t].srsa_samples is None
    ]
    if missing or missing_srsa:
        dataset_dir = dataset_dir or description["data"].get("dataset_dir")
        if dataset_dir is None:
            raise SrsaError(
                f"tasks {(missing + missing_srsa)[:5]} are not encoded yet: pass --dataset DIR "
                "with their disassembly paths (<DIR>/<task_id>.npz)"
            )
        to_encode = missing + missing_srsa
        task_data, _, _ = load_task_data(
            to_encode,
            dataset_dir,
            encoders.config,
            encoders.state_norm,
            encoders.action_norm,
            automate_dir,
        )
        if missing:
            fresh = encode_tasks(encoders, task_data)
            fresh = [r for r in fresh if r.task_id in set(missing)]
            write_feature_cache(features_dir, fresh, encoders_id)
            records.update({r.task_id: r for r in fresh})
        if predictor is not None:
            samples = srsa_feature_samples(predictor[0], task_data, encoders.config, predictor[1])
            for k, task_id in enumerate(task_data.task_ids):
                record = records[task_id].with_srsa_samples(samples[k])
                records[task_id] = record
                save_task_features(
                    feature_cache_path(predictor_dir, task_id), record, encoders_id, predictor[2]
                )
    return records
