"""Where a measurement came from: the card, the commit and the date, for results/ JSON files."""

import datetime
import os
import subprocess
from pathlib import Path


def commit() -> str:
    """$SRSA_COMMIT when set (a copy of the tree without .git), else git's HEAD, else 'unknown'."""
    if os.environ.get("SRSA_COMMIT"):
        return os.environ["SRSA_COMMIT"]
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            cwd=Path(__file__).resolve().parent,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def card() -> str:
    """$SRSA_CARD when set (a report written elsewhere from a GPU run's saved state), else the
    first JAX device's kind."""
    if os.environ.get("SRSA_CARD"):
        return os.environ["SRSA_CARD"]
    import jax

    device = jax.devices()[0]
    return getattr(device, "device_kind", str(device))


def today() -> str:
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d")


def stamp() -> dict:
    return {"card": card(), "commit": commit(), "date": today()}


def peak_memory_gb() -> float | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else round(peak / 2**30, 2)
