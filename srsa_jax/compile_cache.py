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
    try:
        import filelock  # noqa: F401  (jax locks a size-bounded cache with it)

        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    except ImportError:
        pass
    return path
