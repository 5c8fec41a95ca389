import srsa_jax  # noqa: F401, I001  (sets the XLA CPU flag before jax starts)

from envs.insertion import InsertionEnv, default_config, make_env
from envs.wrappers import RandomizedAutoReset, make_training_env

__all__ = ["InsertionEnv", "RandomizedAutoReset", "default_config", "make_env", "make_training_env"]
