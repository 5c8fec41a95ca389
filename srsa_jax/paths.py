"""Where the project reads and writes files: assets, the cache, the AutoMate directory."""

import os
from pathlib import Path

from srsa_jax.errors import SrsaError

REPO_ROOT = Path(__file__).resolve().parent.parent
ASSETS_DIR = REPO_ROOT / "assets"

CACHE_ENV = "SRSA_CACHE"
AUTOMATE_ENV = "SRSA_AUTOMATE_DIR"


def cache_dir() -> Path:
    """Derived data (convex pieces, point clouds, depths): $SRSA_CACHE or ~/.cache/srsa_jax."""
    path = Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "srsa_jax")
    path.mkdir(parents=True, exist_ok=True)
    return path


def default_automate_dir() -> Path | None:
    """$SRSA_AUTOMATE_DIR, else ../shared/automate beside the repository when it exists."""
    env = os.environ.get(AUTOMATE_ENV)
    if env:
        return Path(env)
    for candidate in (
        REPO_ROOT.parent / "shared" / "automate",
        Path.cwd().parent / "shared" / "automate",
    ):
        if (candidate / "mesh").is_dir():
            return candidate
    return None


def automate_dir(path: str | os.PathLike | None = None) -> Path:
    """The AutoMate directory to read, checked to have the expected layout."""
    chosen = Path(path) if path is not None else default_automate_dir()
    if chosen is None:
        raise SrsaError(
            f"no AutoMate directory found: set {AUTOMATE_ENV}=/path/to/automate or pass "
            "--automate-dir (it must contain mesh/<id>/asset_plug.obj and plug_grasps.json)"
        )
    if not (chosen / "mesh").is_dir():
        raise SrsaError(
            f"AutoMate directory {chosen} has no mesh/ folder: point {AUTOMATE_ENV} or "
            "--automate-dir at the folder that holds mesh/ and plug_grasps.json"
        )
    return chosen


def writable_dir(path: Path, flag: str) -> Path:
    """Creates `path` (a directory) now, so that a bad `--out` fails before hours of work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise SrsaError(f"{flag} {path} is a file: give a directory (it is created if missing)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise SrsaError(
            f"{flag} {path} cannot be created ({err.strerror}): give another directory"
        ) from None
    if not os.access(path, os.W_OK):
        raise SrsaError(f"{flag} {path} is not writable: give another directory")
    return path
