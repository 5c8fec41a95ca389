"""The task registry: every task id of the procedural and AutoMate families, and named task sets.

The AutoMate family is read from a user-given directory; its importer lives in
`srsa_jax.tasks.automate` and is imported lazily, so the procedural family works without it.
"""

import difflib
import functools
import importlib
import os
from pathlib import Path

from srsa_jax import paths
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import procedural
from srsa_jax.tasks.base import Task

SOURCES = ("procedural", "automate")
TASK_SET_NAMES = ("procedural", "procedural-easy", "smoke", "automate")
EASY_MIN_CLEARANCE = 0.5e-3  # m


def _automate_module():
    """srsa_jax.tasks.automate, or None while it does not exist."""
    try:
        automate = importlib.import_module("srsa_jax.tasks.automate")
    except ModuleNotFoundError as err:
        if err.name == "srsa_jax.tasks.automate":
            return None
        raise
    if not hasattr(automate, "list_automate_ids") or not hasattr(automate, "load_automate_task"):
        return None
    return automate


def _resolve_automate_dir(automate_dir, required: bool) -> Path | None:
    """The AutoMate directory, or None when none is configured and it is not required.

    A directory the caller names explicitly must be valid; the default one may be missing.
    """
    required = required or automate_dir is not None
    if automate_dir is None and not required and paths.default_automate_dir() is None:
        return None
    try:
        return paths.automate_dir(automate_dir)
    except SrsaError:
        if required:
            raise
        return None


@functools.lru_cache(maxsize=8)
def _automate_ids(root: Path) -> tuple[str, ...]:
    module = _automate_module()
    if module is None:
        return ()
    return tuple(module.list_automate_ids(root))


def list_task_ids(source: str | None = None, automate_dir=None) -> list[str]:
    """Task ids of one source, or of both (AutoMate only when its directory exists)."""
    if source is not None and source not in SOURCES:
        raise SrsaError(f"unknown task source {source!r}: choose one of {', '.join(SOURCES)}")
    ids: list[str] = []
    if source in (None, "procedural"):
        ids += list(procedural.catalogue())
    if source in (None, "automate"):
        root = _resolve_automate_dir(automate_dir, required=source == "automate")
        if root is not None:
            if source == "automate" and _automate_module() is None:
                raise SrsaError(
                    "the AutoMate importer (srsa_jax.tasks.automate) is not available in this "
                    "installation: use --source procedural"
                )
            ids += list(_automate_ids(root))
    return ids


def _unknown_task(task_id: str, automate_dir) -> SrsaError:
    known = list_task_ids(automate_dir=automate_dir)
    close = difflib.get_close_matches(task_id, known, n=5, cutoff=0.5)
    hint = f"closest: {', '.join(close)}" if close else "see `srsa tasks list`"
    return SrsaError(f"unknown task id {task_id!r}; {hint}")


def _key(automate_dir) -> str | None:
    return None if automate_dir is None else os.fspath(automate_dir)


def get_task(task_id: str, automate_dir=None) -> Task:
    """The task with this id (built once per process); unknown ids name the closest ones."""
    return _get_task(task_id, _key(automate_dir))


@functools.lru_cache(maxsize=512)
def _get_task(task_id: str, automate_dir: str | None) -> Task:
    specs = procedural.catalogue()
    if task_id in specs:
        return procedural.build_task(specs[task_id])
    root = _resolve_automate_dir(automate_dir, required=False)
    # A folder left out of the listing (a mesh missing) still gets the error naming the file.
    if root is not None and (task_id in _automate_ids(root) or (root / "mesh" / task_id).is_dir()):
        return _automate_module().load_automate_task(task_id, root)
    raise _unknown_task(task_id, automate_dir)


def task_set(name: str, automate_dir=None) -> list[str]:
    """Ids of a named set, or of a comma-separated list of ids (each checked to exist)."""
    if name == "procedural":
        return list_task_ids("procedural")
    if name == "procedural-easy":
        return [
            s.task_id
            for s in procedural.catalogue().values()
            if s.clearance >= EASY_MIN_CLEARANCE - 1e-12
        ]
    if name == "smoke":
        return list(procedural.SMOKE_TASK_IDS)
    if name == "automate":
        return list_task_ids("automate", automate_dir)
    if "," in name or name in procedural.catalogue():
        ids = [part.strip() for part in name.split(",") if part.strip()]
        known = set(list_task_ids(automate_dir=automate_dir))
        for task_id in ids:
            if task_id not in known:
                raise _unknown_task(task_id, automate_dir)
        return ids
    known = set(list_task_ids(automate_dir=automate_dir))
    if name in known:
        return [name]
    raise SrsaError(
        f"unknown task set {name!r}: use one of {', '.join(TASK_SET_NAMES)}, a task id, "
        "or a comma-separated list of task ids"
    )
