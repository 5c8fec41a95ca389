"""The persistent XLA compilation cache that commands use, so a program compiles once per machine.

A command's second run on the same machine (same program, same shapes, same jax) reads its
compiled programs back instead of compiling them again. The cache lives at $SRSA_XLA_CACHE or
<cache dir>/xla; SRSA_XLA_CACHE=off turns it off, and a JAX_COMPILATION_CACHE_DIR the user set
wins. With a size bound jax guards the cache with a file lock, so concurrent runs may share it.
"""

import os
from pathlib import Path

from srsa_jax.paths import cache_dir

ENV = "SRSA_XLA_CACHE"
MAX_BYTES = 8 * 2**30

_EVENTS = {
    "/jax/compilation_cache/cache_hits": "hits",
    "/jax/compilation_cache/cache_misses": "misses",
    "/jax/compilation_cache/task_disabled_cache": "disabled",
}
_COUNTS = dict.fromkeys(_EVENTS.values(), 0)
_LISTENING = [False]


def _count(event: str, **_) -> None:
    if event in _EVENTS:
        _COUNTS[_EVENTS[event]] += 1


def listen() -> None:
    """Counts this process's persistent-cache hits and misses from here on (jax.monitoring)."""
    if not _LISTENING[0]:
        import jax

        jax.monitoring.register_event_listener(_count)
        _LISTENING[0] = True


def counts() -> dict:
    """{"hits", "misses", "disabled"}: persistent-cache events of this process since listen()."""
    return dict(_COUNTS)


def describe(since: dict) -> str:
    """What the persistent cache did since `since` (a counts()): "persistent cache 2 hits,
    1 miss", "persistent cache off", or "" when nothing listens."""
    if not _LISTENING[0]:
        return ""
    now = counts()
    if now["disabled"]:
        return "persistent cache off"
    hits, misses = now["hits"] - since["hits"], now["misses"] - since["misses"]
    return f"persistent cache {hits} hit{'s' * (hits != 1)}, {misses} miss{'es' * (misses != 1)}"


def enable() -> Path | None:
    """Points jax at the project's compilation cache (no backend is started); returns the folder,
    or None when turned off or the user chose another one."""
    choice = os.environ.get(ENV, "")
    if choice.lower() in ("off", "0", "none") or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None
    import jax

    path = Path(choice) if choice else cache_dir() / "xla"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    listen()
    try:
        import filelock  # noqa: F401  (jax locks a size-bounded cache with it)

        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except ImportError:
        pass
    return path
