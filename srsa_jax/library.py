"""The skill library on disk: one directory entry per task, a specialist policy and its record.

Layout of a library directory:

    <lib>/library.json            the network fingerprint every entry must share
    <lib>/index.json              a summary rebuilt from the entries (never trusted over them)
    <lib>/<task_id>/checkpoint/   the policy checkpoint (orbax, a copy of the learner's)
    <lib>/<task_id>/skill.json    task id, task set, own-task success, training steps, config, ...
    <lib>/<task_id>/features.npz  cached task features (optional; written by srsa_jax.features)
    <lib>/.staging/<pid>-<uuid>/  an entry being assembled; renamed into place when complete
    <lib>/.trash/<uuid>/          an entry being replaced; restored if the replacement never landed
    <lib>/.work/<task_id>/        a specialist being trained (srsa_jax.library_build)

Every write is atomic: an entry is assembled under .staging and moved into place with one
os.rename, and JSON files go through srsa_jax.io. A crash mid-add leaves the library as it was; the
half-staged directory is ignored by readers and removed by the next writer. This module only
stores: building and training entries is srsa_jax.library_build.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
import uuid
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import srsa_jax
from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_json, corrupt_file_error, read_json
from srsa_jax.paths import REPO_ROOT

SKILL_FILE = "skill.json"
CHECKPOINT_DIR = "checkpoint"
FEATURES_FILE = "features.npz"
INDEX_FILE = "index.json"
LIBRARY_FILE = "library.json"
STAGING_DIR = ".staging"
TRASH_DIR = ".trash"
WORK_DIR = ".work"
FORMAT_VERSION = 1

_TASK_ID = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.+=-]*$")
# What to do about a corrupt library.json: without it the entries' most common network is the
# reference, and the library's next write records it again.
LIBRARY_FILE_FIX = "delete it (the library's next write records the network again from its entries)"


@dataclasses.dataclass(frozen=True)
class PolicyIO:
    """How the library reads checkpoints.

    load(path) -> policy parameters (a pytree); resolve(path) -> the folder to copy into an entry
    (e.g. the best step of a training run); top-level names in `exclude` are not copied (e.g. the
    full training state beside the policy).
    """

    load: Callable[[Path], Any]
    resolve: Callable[[Path], Path] = Path
    exclude: tuple[str, ...] = ()


def default_policy_io() -> PolicyIO:
    """The learner's orbax checkpoints (srsa_jax.agents.checkpoint): a run folder, a checkpoints
    folder or one step folder; only the step's policy/ and meta/ are copied."""

    def load(path: Path):
        from srsa_jax.agents.checkpoint import load_policy_params

        return load_policy_params(path)

    def resolve(path: Path) -> Path:
        from srsa_jax.agents.checkpoint import resolve_policy_dir

        return resolve_policy_dir(path)

    return PolicyIO(load=load, resolve=resolve, exclude=("state",))


@dataclasses.dataclass(frozen=True)
class Entry:
    """One skill: the specialist policy of `task_id` and its skill.json record."""

    task_id: str
    path: Path
    meta: Mapping[str, Any]

    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT_DIR

    @property
    def features_path(self) -> Path | None:
        path = self.path / FEATURES_FILE
        return path if path.exists() else None

    @property
    def uid(self) -> str:
        """Changes whenever the entry is replaced; the transfer matrix keys its resume on it."""
        return str(self.meta.get("uid", ""))

    @property
    def network_fingerprint(self) -> str:
        return str(self.meta.get("network_fingerprint", ""))

    @property
    def success(self) -> float | None:
        own = self.meta.get("success") or {}
        return own.get("rate")

    def summary(self) -> dict:
        own = self.meta.get("success") or {}
        return {
            "task_id": self.task_id,
            "task_set": self.meta.get("task_set"),
            "success": own.get("rate"),
            "success_interval": own.get("interval"),
            "episodes": own.get("episodes"),
            "training_steps": self.meta.get("training_steps"),
            "uid": self.uid,
            "network_fingerprint": self.network_fingerprint,
            "code_version": self.meta.get("code_version"),
            "created": self.meta.get("created"),
            "has_features": self.features_path is not None,
        }


@dataclasses.dataclass(frozen=True)
class Problem:
    """An entry that cannot be used, by task id, and why."""

    task_id: str
    reason: str


@dataclasses.dataclass(frozen=True)
class Listing:
    entries: list[Entry]
    problems: list[Problem]


def network_fingerprint(params: Any) -> str:
    """A short hash of a parameter pytree's structure, leaf shapes and dtypes.

    Policies can be stacked on a leading axis exactly when their fingerprints are equal.
    """
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    parts = [
        f"{jax.tree_util.keystr(path)}:{tuple(np.shape(leaf))}:{np.asarray(leaf).dtype}"
        for path, leaf in leaves
    ]
    return hashlib.sha1("\n".join(parts).encode()).hexdigest()[:16]


@functools.cache
def code_version() -> str:
    """srsa_jax.__version__, plus $SRSA_COMMIT when set (a copy of the tree whose .git, if any,
    is not its own, as on a copy on another machine), else `git describe` of a git checkout."""
    if os.environ.get("SRSA_COMMIT"):
        return f"{srsa_jax.__version__}+{os.environ['SRSA_COMMIT']}"
    try:
        described = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--tags"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return srsa_jax.__version__
    tag = described.stdout.strip()
    if described.returncode != 0 or not tag:
        return srsa_jax.__version__
    return f"{srsa_jax.__version__}+{tag}"


def check_task_id(task_id: str) -> str:
    if not isinstance(task_id, str) or not _TASK_ID.match(task_id):
        raise SrsaError(
            f"task id {task_id!r} cannot name a library entry: use letters, digits and ._+=- "
            "(not starting with a dot)"
        )
    return task_id


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class SkillLibrary:
    """A skill library directory. Readers never modify it; writers clean up after crashes first."""

    def __init__(self, path: str | os.PathLike, policy_io: PolicyIO | None = None):
        self.path = Path(path)
        self.policy_io = policy_io or default_policy_io()
        self.problems: list[Problem] = []
        self._active_staging: set[Path] = set()

    # Reading.

    def require_existing(self) -> SkillLibrary:
        """Self, or a one-line SrsaError when the path is missing or a folder that is no library
        (a typo or a run folder would otherwise list every subfolder as a bad entry)."""
        hint = "point --library at one (srsa library build --tasks SET --library DIR makes one)"
        if not self.path.exists():
            raise SrsaError(f"no skill library at {self.path}: {hint}")
        if not self.path.is_dir():
            raise SrsaError(f"the skill library {self.path} is a file, not a directory: {hint}")
        marks = (LIBRARY_FILE, INDEX_FILE, STAGING_DIR, TRASH_DIR, WORK_DIR)
        if any((self.path / name).exists() for name in marks):
            return self
        children = list(self.path.iterdir())
        if children and not any((child / SKILL_FILE).is_file() for child in children):
            raise SrsaError(
                f"{self.path} is not a skill library: it has no {INDEX_FILE} and none of its "
                f"{len(children)} entries holds a {SKILL_FILE}; {hint}"
            )
        return self

    def scan(self) -> Listing:
        """Every entry directory, checked without loading checkpoints; bad ones become problems."""
        entries: list[Entry] = []
        problems: list[Problem] = []
        if not self.path.is_dir():
            return Listing(entries, problems)
        reference = self.reference_fingerprint()
        for child in sorted(self.path.iterdir()):
            if not child.is_dir() or child.name.startswith("."):
                continue
            entry, reason = self._read_entry(child, reference)
            if entry is None:
                problems.append(Problem(child.name, reason))
            else:
                entries.append(entry)
        seen = {entry.task_id for entry in entries} | {problem.task_id for problem in problems}
        for task_id, old in self._trashed().items():
            if task_id not in seen:
                entry, _ = self._read_entry(old, reference, task_id)
                if entry is not None:
                    entries.append(entry)
        entries.sort(key=lambda entry: entry.task_id)
        return Listing(entries, problems)

    def _trashed(self) -> dict[str, Path]:
        """Entries a crashed replace left in .trash, by task id: still the library's until the
        next writer moves them back."""
        found: dict[str, Path] = {}
        trash = self.path / TRASH_DIR
        if trash.is_dir():
            for old in sorted(trash.iterdir()):
                try:
                    task_id = json.loads((old / SKILL_FILE).read_text())["task_id"]
                except (OSError, ValueError, KeyError, TypeError):
                    continue
                if isinstance(task_id, str) and _TASK_ID.match(task_id):
                    found.setdefault(task_id, old)
        return found

    def list(self) -> list[Entry]:
        """The good entries, sorted by task id; `self.problems` holds the bad ones by id."""
        listing = self.scan()
        self.problems = listing.problems
        return listing.entries

    def task_ids(self) -> list[str]:
        return [entry.task_id for entry in self.list()]

    def __contains__(self, task_id: str) -> bool:
        try:
            self.get(task_id)
        except SrsaError:
            return False
        return True

    def get(self, task_id: str) -> Entry:
        check_task_id(task_id)
        child = self.path / task_id
        if not child.is_dir():
            child = self._trashed().get(task_id)
        if child is None:
            raise SrsaError(
                f"task {task_id!r} is not in the skill library {self.path}: "
                "`srsa library list` shows what is"
            )
        entry, reason = self._read_entry(child, self.reference_fingerprint(), task_id, strict=True)
        if entry is None:
            raise SrsaError(f"library entry {task_id!r} in {self.path} is unusable: {reason}")
        return entry

    def load_policy_params(self, task_id: str, verify: bool = True):
        """The entry's policy parameters; with `verify`, checked against its network fingerprint."""
        entry = self.get(task_id)
        try:
            params = self.policy_io.load(entry.checkpoint_path)
        except Exception as err:  # noqa: BLE001 - any loader failure is this entry's problem
            raise SrsaError(
                f"library entry {task_id!r}: cannot load its checkpoint "
                f"{entry.checkpoint_path} ({type(err).__name__}: {err}); re-add it"
            ) from err
        if verify and entry.network_fingerprint:
            found = network_fingerprint(params)
            if found != entry.network_fingerprint:
                raise SrsaError(
                    f"library entry {task_id!r}: its checkpoint's network ({found}) differs from "
                    f"the one recorded in skill.json ({entry.network_fingerprint}); re-add it"
                )
        return params

    def reference_fingerprint(self) -> str | None:
        """The network every entry must have: library.json's, else the most common one. A corrupt
        library.json is a one-line SrsaError naming it (the entries are not guessed past it)."""
        recorded = self._recorded_fingerprint()
        if recorded:
            return recorded
        counts: dict[str, int] = {}
        if self.path.is_dir():
            for child in sorted(self.path.iterdir()):
                if child.name.startswith("."):
                    continue
                try:
                    found = json.loads((child / SKILL_FILE).read_text()).get("network_fingerprint")
                except (OSError, ValueError, AttributeError):
                    continue
                if found:
                    counts[found] = counts.get(found, 0) + 1
        return max(counts, key=lambda k: counts[k]) if counts else None

    def _read_entry(
        self, child: Path, reference: str | None, task_id: str | None = None, strict: bool = False
    ) -> tuple[Entry | None, str]:
        """The entry in `child`, or None and why not. A corrupt or truncated skill.json is the
        one-line corrupt-file error: raised when `strict` (one entry asked for), else the reason."""
        task_id = task_id or child.name
        skill = child / SKILL_FILE
        if not skill.is_file():
            return None, f"no {SKILL_FILE}"
        try:
            meta = read_json(skill, "library entry")
            if not isinstance(meta, dict):
                raise corrupt_file_error(skill, "library entry", "not a JSON object")
        except SrsaError as err:
            if strict:
                raise
            return None, str(err)
        if meta.get("task_id") != task_id:
            return None, f"{SKILL_FILE} names task {meta.get('task_id')!r}, not {task_id!r}"
        checkpoint = child / CHECKPOINT_DIR
        if not checkpoint.is_dir() or not any(checkpoint.iterdir()):
            return None, f"missing checkpoint ({checkpoint} is absent or empty)"
        fingerprint = meta.get("network_fingerprint")
        if reference and fingerprint != reference:
            return None, (
                f"mismatched network: fingerprint {fingerprint} differs from the library's "
                f"{reference}"
            )
        return Entry(task_id, child, meta), ""

    # Writing.

    def add(
        self,
        task_id: str,
        checkpoint_dir: str | os.PathLike,
        meta: Mapping[str, Any] | None = None,
        *,
        features_path: str | os.PathLike | None = None,
        overwrite: bool = False,
    ) -> Entry:
        """Copies a checkpoint into a new entry for `task_id` and returns the entry.

        `meta` goes into skill.json (expected keys: task_set, success {rate, episodes, interval},
        training_steps, config); the library adds task_id, uid, network_fingerprint (read from the
        checkpoint, which must load), code_version and created. Raises SrsaError when the task is
        already present (unless `overwrite`) or the network differs from the library's.
        """
        check_task_id(task_id)
        checkpoint_dir = Path(checkpoint_dir)
        if not checkpoint_dir.is_dir():
            raise SrsaError(
                f"checkpoint {checkpoint_dir} is not a directory: pass the folder the "
                "learner wrote (its run folder or a checkpoint step folder)"
            )
        checkpoint_dir = Path(self.policy_io.resolve(checkpoint_dir))
        self._recorded_fingerprint()  # a corrupt library.json stops here, before any write
        self.path.mkdir(parents=True, exist_ok=True)
        self.cleanup()
        destination = self.path / task_id
        if destination.exists() and not overwrite:
            raise SrsaError(
                f"task {task_id!r} is already in the library {self.path}: remove it first or pass "
                "overwrite (--force)"
            )
        staging = self.path / STAGING_DIR / f"{os.getpid()}-{uuid.uuid4().hex}"
        staging.parent.mkdir(parents=True, exist_ok=True)
        self._active_staging.add(staging)
        trashed: Path | None = None
        try:
            excluded = set(self.policy_io.exclude)
            shutil.copytree(
                checkpoint_dir,
                staging / CHECKPOINT_DIR,
                symlinks=False,
                ignore=lambda folder, names: [
                    n for n in names if Path(folder) == checkpoint_dir and n in excluded
                ],
            )
            try:
                params = self.policy_io.load(staging / CHECKPOINT_DIR)
            except Exception as err:  # noqa: BLE001
                raise SrsaError(
                    f"checkpoint {checkpoint_dir} does not load as a policy "
                    f"({type(err).__name__}: {err}): pass the learner's checkpoint folder"
                ) from err
            fingerprint = network_fingerprint(params)
            reference = self.reference_fingerprint()
            others = [e for e in self.scan().entries if e.task_id != task_id]
            if reference and others and fingerprint != reference:
                raise SrsaError(
                    f"checkpoint {checkpoint_dir} has network {fingerprint}, the library "
                    f"{self.path} holds networks {reference}: every skill must share one network"
                )
            if features_path is not None:
                shutil.copyfile(features_path, staging / FEATURES_FILE)
            record = dict(meta or {})
            record.update(
                task_id=task_id,
                uid=uuid.uuid4().hex,
                network_fingerprint=fingerprint,
                code_version=record.get("code_version") or code_version(),
                created=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
                format_version=FORMAT_VERSION,
            )
            atomic_write_json(staging / SKILL_FILE, record)
            _fsync_dir(staging)
            if destination.exists():
                trashed = self.path / TRASH_DIR / uuid.uuid4().hex
                trashed.parent.mkdir(parents=True, exist_ok=True)
                os.rename(destination, trashed)
            os.rename(staging, destination)
            _fsync_dir(self.path)
        except BaseException:
            if trashed is not None and not destination.exists() and trashed.exists():
                os.rename(trashed, destination)
            shutil.rmtree(staging, ignore_errors=True)
            raise
        finally:
            self._active_staging.discard(staging)
        if trashed is not None:
            shutil.rmtree(trashed, ignore_errors=True)
        if not others or not self._recorded_fingerprint():
            atomic_write_json(
                self.path / LIBRARY_FILE,
                {"format_version": FORMAT_VERSION, "network_fingerprint": fingerprint},
            )
        self.rebuild_index()
        return self.get(task_id)

    def write_features(self, task_id: str, **arrays) -> Path:
        """Stores cached task features in the entry (atomically) and returns the file's path."""
        from srsa_jax.io import atomic_save_npz

        entry = self.get(task_id)
        path = entry.path / FEATURES_FILE
        atomic_save_npz(path, **arrays)
        return path

    def remove(self, task_id: str) -> None:
        """Deletes an entry (good or bad): it leaves the library in one rename, then is deleted."""
        check_task_id(task_id)
        child = self.path / task_id
        if not child.is_dir():
            raise SrsaError(f"task {task_id!r} is not in the skill library {self.path}")
        self._recorded_fingerprint()  # a corrupt library.json stops here, before any write
        self.cleanup()
        doomed = self.path / STAGING_DIR / f"{os.getpid()}-{uuid.uuid4().hex}-removed"
        doomed.parent.mkdir(parents=True, exist_ok=True)
        os.rename(child, doomed)
        shutil.rmtree(doomed, ignore_errors=True)
        if not self.scan().entries:
            (self.path / LIBRARY_FILE).unlink(missing_ok=True)
        self.rebuild_index()

    def rebuild_index(self) -> dict:
        """Rewrites index.json from the entries on disk and returns what it wrote."""
        listing = self.scan()
        self.problems = listing.problems
        index = {
            "format_version": FORMAT_VERSION,
            "network_fingerprint": self.reference_fingerprint(),
            "entries": [entry.summary() for entry in listing.entries],
            "problems": [dataclasses.asdict(problem) for problem in listing.problems],
        }
        if self.path.is_dir():
            atomic_write_json(self.path / INDEX_FILE, index)
        return index

    def cleanup(self) -> None:
        """Undoes what crashed writers left: restores trashed entries, drops dead staging dirs."""
        trash = self.path / TRASH_DIR
        if trash.is_dir():
            keep = self._trashed()
            for task_id, old in keep.items():
                if not (self.path / task_id).exists():
                    os.rename(old, self.path / task_id)
            for old in sorted(trash.iterdir()):
                shutil.rmtree(old, ignore_errors=True)
        staging = self.path / STAGING_DIR
        if staging.is_dir():
            for partial in sorted(staging.iterdir()):
                if partial in self._active_staging:
                    continue
                pid_text = partial.name.split("-", 1)[0]
                pid = int(pid_text) if pid_text.isdigit() else -1
                if pid == os.getpid() or not _pid_alive(pid):
                    shutil.rmtree(partial, ignore_errors=True)

    def _recorded_fingerprint(self) -> str | None:
        """library.json's network; None when there is none; SrsaError when it is corrupt."""
        path = self.path / LIBRARY_FILE
        if not path.is_file():
            return None
        recorded = read_json(path, "library index", LIBRARY_FILE_FIX)
        if not isinstance(recorded, dict):
            raise corrupt_file_error(path, "library index", "not a JSON object", LIBRARY_FILE_FIX)
        return recorded.get("network_fingerprint")

    def work_dir(self, task_id: str) -> Path:
        """Where `srsa library build` trains the specialist of `task_id` before adding it."""
        return self.path / WORK_DIR / check_task_id(task_id)
