"""srsa_jax: skill retrieval and skill adaptation for robotic assembly on MuJoCo MJX."""

from srsa_jax._xla_flags import ensure_cpu_flags

ensure_cpu_flags()

__version__ = "0.1.0"
