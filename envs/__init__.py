import srsa_jax  # noqa: F401  (sets the XLA CPU flag before jax starts)
from envs.insertion import InsertionEnv, default_config, make_env

__all__ = ["InsertionEnv", "default_config", "make_env"]
