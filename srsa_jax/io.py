"""Atomic file writes (a crash mid-write leaves the old file or the new one, never half of one) and
checked reads: a truncated or corrupt file is one SrsaError naming it, not a decoder traceback."""

import json
import os
import tempfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

from srsa_jax.errors import SrsaError

# What reading a truncated or corrupt .npz (or JSON) file can raise; np.load is lazy, so indexing
# an array can raise them too.
READ_ERRORS = (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile, zlib.error)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the file normal permissions
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")


def atomic_save_npz(path: str | os.PathLike, compressed: bool = False, **arrays: Any) -> None:
    import io

    import numpy as np

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def corrupt_file_error(path: str | os.PathLike, what: str, detail: str, fix: str = "") -> SrsaError:
    """The one-line error for a file that exists but cannot be read back whole."""
    detail = " ".join(str(detail).split())
    if len(detail) > 160:
        detail = detail[:157] + "..."
    fix = fix or "delete it and write it again (rebuild, retrain or rerun what made it)"
    return SrsaError(f"{what} {path} is corrupt or incomplete ({detail}); {fix}")


def read_json(path: str | os.PathLike, what: str = "JSON file", fix: str = "") -> Any:
    """The parsed JSON of `path`; SrsaError naming the file if it is missing, unreadable or not
    whole JSON (e.g. truncated by a full disk or a copy cut short)."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise SrsaError(f"{what} {path} is missing") from None
    except (OSError, UnicodeDecodeError) as err:
        raise corrupt_file_error(path, what, err, fix) from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as err:
        raise corrupt_file_error(path, what, f"not valid JSON: {err}", fix) from None


def load_npz(
    path: str | os.PathLike,
    what: str = "array file",
    required: tuple[str, ...] = (),
    fix: str = "",
) -> dict:
    """Every array of the .npz at `path`, read now (np.load is lazy: a truncated member would
    otherwise fail later, far from here); SrsaError naming the file if it is missing, corrupt,
    or lacks one of the `required` arrays."""
    import numpy as np

    path = Path(path)
    if not path.exists():
        raise SrsaError(f"{what} {path} is missing")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except READ_ERRORS as err:
        raise corrupt_file_error(path, what, f"{type(err).__name__}: {err}", fix) from None
    missing = [name for name in required if name not in arrays]
    if missing:
        raise corrupt_file_error(path, what, f"no {', '.join(missing)} array", fix)
    return arrays


def restore_tree_on_host(path: str | os.PathLike) -> Any:
    """An orbax StandardCheckpointer tree as numpy arrays, whatever devices it was saved from
    (a jax.Array's saved sharding names devices this process may not have: a GPU's checkpoint
    read on a CPU)."""
    import jax
    import numpy as np
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    checkpointer = ocp.StandardCheckpointer()
    metadata = checkpointer.metadata(path)
    tree = getattr(metadata, "item_metadata", metadata)
    tree = getattr(tree, "tree", tree)
    target = jax.tree.map(lambda leaf: np.zeros(leaf.shape, leaf.dtype), tree)
    return checkpointer.restore(path, target)
