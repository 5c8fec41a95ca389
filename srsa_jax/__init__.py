"""srsa_jax: skill retrieval and skill adaptation for robotic assembly on MuJoCo MJX."""

from srsa_jax import _quiet_mjx
from srsa_jax._xla_flags import ensure_cpu_flags

ensure_cpu_flags()  # before anything imports jax
_quiet_mjx.install()  # mujoco.mjx's notice that warp is absent goes nowhere, not to stdout

__version__ = "0.1.0"
