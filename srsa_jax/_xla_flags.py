"""Sets XLA flags that this project needs before jax initialises a backend.

XLA's CPU fusion emitters of jaxlib 0.10 compile exponentially slowly in the depth of a kinematic
tree: a 7-link MJX chain takes ~20 s a call with them and ~2 ms without (DESIGN.md). jaxlib 0.11
removed the flag, and XLA aborts the process on a flag it does not know ("Unknown flag in
XLA_FLAGS"); there the problem is gone (measured on jaxlib 0.11.2, CPU backend: the same chain
compiles in 2.7 s and runs in 45 ms at batch 256). So the flag is added only for jaxlib < 0.11.
It only touches the CPU backend, so it is harmless on GPU machines with jaxlib 0.10.

The same jaxlib's CPU YNNPACK fusions miscompile the vmapped separating-axis test of
envs.collision at a batch of 16 or more: pairs that overlap by millimetres come back as separate
(the plug passes through the socket wall on CPU; tests/test_collision.py has the case), so
`--xla_cpu_experimental_ynn_fusion_type=` (no YNNPACK fusions) is added beside it, by the same
version rule.
"""

import os
import sys
import warnings
from importlib import metadata

CPU_FUSION_FLAG = "--xla_cpu_use_fusion_emitters"
YNN_FUSION_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def jaxlib_needs_fusion_flag() -> bool:
    """Whether the installed jaxlib still has the fusion-emitter flag (versions before 0.11)."""
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return False
    major, minor = (
        int("".join(c for c in part if c.isdigit()) or 0) for part in version.split(".")[:2]
    )
    return (major, minor) < (0, 11)


def ensure_cpu_flags() -> None:
    """Adds `--xla_cpu_use_fusion_emitters=false` and `--xla_cpu_experimental_ynn_fusion_type=`
    to XLA_FLAGS (jaxlib < 0.11), each unless the user set that flag."""
    flags = os.environ.get("XLA_FLAGS", "")
    if not jaxlib_needs_fusion_flag():
        return
    wanted = ((CPU_FUSION_FLAG, "false"), (YNN_FUSION_FLAG, ""))
    added = [f"{flag}={value}" for flag, value in wanted if flag not in flags]
    if not added:
        return
    os.environ["XLA_FLAGS"] = " ".join([flags, *added]).strip()
    if "jax" in sys.modules and _backends_initialised():
        warnings.warn(
            "jax initialised a backend before srsa_jax was imported, so XLA_FLAGS "
            f"{' '.join(added)} may not apply; import srsa_jax first or export "
            f"XLA_FLAGS='{' '.join(added)}'",
            stacklevel=3,
        )


def _backends_initialised() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # private API moved: cannot tell, so do not warn
        return False
