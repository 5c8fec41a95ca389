"""Skills packed into one file that travels between machines, and unpacked into a library.

A pack is one compressed .npz: for each chosen entry its actor and critic parameters (float16
by default, half the size of the float32 checkpoint; int8 a quarter: each weight matrix as
int8 with one float32 scale per output column, biases float16), its observation normaliser
(float32: its counts outgrow float16) and its skill.json. Unpacking writes each skill back as a
float32 policy checkpoint and adds it to a library with the library's atomic add, so the network
fingerprint is the one every other entry has; the record keeps the packed entry's uid and the
pack's dtype.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from srsa_jax.agents import checkpoint
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_save_npz, load_npz
from srsa_jax.library import SkillLibrary

PACK_FORMAT = "srsa_jax.skill-pack/1"
DTYPES = ("int8", "float16", "float32")
_SEP = "/"
_SCALE = "#scale"  # suffix of an int8 matrix's per-column scales


def _packed(key: str, value: np.ndarray, dtype: str) -> dict[str, np.ndarray]:
    """One float parameter in the pack's dtype: int8 matrices carry their column scales."""
    if value.dtype.kind != "f":
        return {key: value}
    if dtype != "int8":
        return {key: value.astype(dtype)}
    if value.ndim < 2:
        return {key: value.astype(np.float16)}
    scale = np.abs(value).max(axis=tuple(range(value.ndim - 1))) / 127.0
    scale = np.where(scale == 0.0, 1.0, scale).astype(np.float32)
    return {key: np.round(value / scale).astype(np.int8), key + _SCALE: scale}


def _flatten(tree, prefix: str) -> dict[str, np.ndarray]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {prefix + jax.tree_util.keystr(path): np.asarray(leaf) for path, leaf in leaves}


def pack_skills(
    library: SkillLibrary, task_ids: Sequence[str], path: str | Path, dtype: str = "float16"
) -> dict:
    """Writes the entries `task_ids` of `library` to the pack `path` (atomically); returns
    {"skills", "bytes", "bytes_per_skill", "dtype"}."""
    if dtype not in DTYPES:
        raise SrsaError(f"pack dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    if not task_ids:
        raise SrsaError("no skill to pack: name at least one task of the library")
    arrays: dict[str, np.ndarray] = {}
    records, structure = [], None
    for number, task_id in enumerate(task_ids):
        entry = library.get(task_id)  # SrsaError naming a missing entry
        bundle = checkpoint.load_agent_bundle(entry.checkpoint_path)
        tree = {
            "actor": bundle.params.actor,
            "critic": bundle.params.critic,
            "normalizer": checkpoint.normalizer_to_dict(bundle.normalizer),
        }
        treedef = jax.tree_util.tree_structure(tree)
        structure = structure or treedef
        if treedef != structure:
            raise SrsaError(f"skill {task_id!r} has another network than the first packed skill")
        prefix = f"{number}{_SEP}"
        for key, value in _flatten(
            {"actor": tree["actor"], "critic": tree["critic"]}, prefix
        ).items():
            arrays.update(_packed(key, value, dtype))
        arrays.update(_flatten({"normalizer": tree["normalizer"]}, prefix))
        records.append({"task_id": task_id, "skill": entry.meta, "policy_meta": bundle.meta})
    header = {"format": PACK_FORMAT, "dtype": dtype, "skills": records}
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    path = Path(path)
    atomic_save_npz(path, compressed=True, **arrays)
    size = path.stat().st_size
    return {
        "skills": len(task_ids),
        "bytes": size,
        "bytes_per_skill": size // len(task_ids),
        "dtype": dtype,
    }


def unpack_skills(path: str | Path, library: SkillLibrary, overwrite: bool = False) -> list[str]:
    """Adds every skill of the pack `path` to `library` (each add atomic); returns the task ids.
    A task already in the library stops the unpack before anything is written, unless
    `overwrite`."""
    data = load_npz(path, "skill pack")
    if "header" not in data:
        raise SrsaError(
            f"{path} is not a skill pack (no header): write it with `srsa library pack`"
        )
    header = json.loads(bytes(data["header"]).decode())
    if header.get("format") != PACK_FORMAT:
        raise SrsaError(f"{path} is a pack of format {header.get('format')!r}, not {PACK_FORMAT}")
    present = set(library.task_ids()) if library.path.exists() else set()
    clashes = [r["task_id"] for r in header["skills"] if r["task_id"] in present]
    if clashes and not overwrite:
        raise SrsaError(
            f"{len(clashes)} packed skills are already in {library.path} ({clashes[0]}, ...): "
            "remove them or pass --force"
        )
    added = []
    with tempfile.TemporaryDirectory(
        dir=library.path.parent if library.path.exists() else None
    ) as t:
        for number, record in enumerate(header["skills"]):
            tree = _unflatten(data, f"{number}{_SEP}")
            folder = Path(t) / str(number)
            checkpoint.write_policy(folder, tree, record.get("policy_meta") or {})
            meta = dict(record["skill"])
            meta["packed"] = {"uid": meta.pop("uid", None), "dtype": header["dtype"]}
            for key in ("task_id", "network_fingerprint", "created", "format_version"):
                meta.pop(key, None)
            library.add(record["task_id"], folder, meta, overwrite=overwrite)
            added.append(record["task_id"])
    return added


def _unflatten(data, prefix: str) -> dict:
    """The {actor, critic, normalizer} tree of one packed skill, floats back to float32."""
    tree: dict = {}
    for key, value in data.items():
        if not key.startswith(prefix) or key.endswith(_SCALE):
            continue
        if key + _SCALE in data:
            value = value.astype(np.float32) * data[key + _SCALE]
        parts = [p.strip("[]'\"") for p in key[len(prefix) :].split("]") if p]
        node = tree
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value.astype(np.float32) if value.dtype.kind == "f" else value
    return tree
