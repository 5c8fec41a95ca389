"""Loading triangle meshes from user files, with one-line errors that name the file."""

import hashlib
import io
import os
from pathlib import Path

import numpy as np
import trimesh

from srsa_jax.errors import SrsaError


def read_mesh_bytes(path: str | os.PathLike) -> bytes:
    """The raw bytes of a mesh file; SrsaError naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.exists():
        raise SrsaError(f"mesh file {path} does not exist")
    if not path.is_file():
        raise SrsaError(f"mesh file {path} is not a regular file")
    try:
        return path.read_bytes()
    except OSError as err:
        raise SrsaError(f"cannot read mesh file {path}: {err.strerror or err}") from err


def mesh_from_obj_bytes(data: bytes, name: str | os.PathLike) -> trimesh.Trimesh:
    """Parse OBJ bytes into one triangle mesh; `name` is the file the errors mention."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise SrsaError(f"cannot read {name} as an OBJ mesh: not text ({err.reason})") from err
    try:
        loaded = trimesh.load(io.StringIO(text), file_type="obj", force="mesh", process=True)
    except Exception as err:  # trimesh raises many types on malformed input
        reason = str(err).splitlines()[0] if str(err) else type(err).__name__
        raise SrsaError(f"cannot read {name} as an OBJ mesh: {reason}") from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise SrsaError(f"mesh file {name} is empty: it has no triangles")
    if not np.all(np.isfinite(loaded.vertices)):
        raise SrsaError(f"mesh file {name} has non-finite vertex coordinates")
    if loaded.area <= 0.0:
        raise SrsaError(f"mesh file {name} is empty: its triangles have zero area")
    return loaded


def load_obj(path: str | os.PathLike) -> trimesh.Trimesh:
    """A triangle mesh from an OBJ file, with SrsaError for missing, unreadable or empty files."""
    return mesh_from_obj_bytes(read_mesh_bytes(path), path)


def content_hash(*parts: bytes | str) -> str:
    """A short, stable hash of byte strings and texts (lengths included, so no ambiguity)."""
    digest = hashlib.sha256()
    for part in parts:
        blob = part.encode() if isinstance(part, str) else part
        digest.update(len(blob).to_bytes(8, "little"))
        digest.update(blob)
    return digest.hexdigest()[:20]
