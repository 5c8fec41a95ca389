"""Sets XLA flags that this project needs before jax initialises a backend.

XLA's CPU fusion emitters compile exponentially slowly in the depth of a kinematic tree: a 7-link
MJX chain takes ~20 s a call with them and ~2 ms without (DESIGN.md). The flag only touches the
CPU backend, so it is harmless on GPU machines, where the host CPU backend still exists.
"""

import os
import sys
import warnings

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters"


def ensure_cpu_flags() -> None:
    """Adds `--xla_cpu_use_fusion_emitters=false` to XLA_FLAGS unless the user set that flag."""
    flags = os.environ.get("XLA_FLAGS", "")
    if CPU_FUSION_FLAG in flags:
        return
    os.environ["XLA_FLAGS"] = (flags + f" {CPU_FUSION_FLAG}=false").strip()
    if "jax" in sys.modules and _backends_initialised():
        warnings.warn(
            "jax initialised a backend before srsa_jax was imported, so XLA_FLAGS "
            f"{CPU_FUSION_FLAG}=false may not apply; import srsa_jax first or export "
            f"XLA_FLAGS='{CPU_FUSION_FLAG}=false'",
            stacklevel=3,
        )


def _backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # private API moved: assume the worst only if we cannot tell
        return False
