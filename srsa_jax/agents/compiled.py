"""The compiled programs of a population, kept for the rest of the process.

The continual and adaptation stages train population after population on one env: batches of
the same size and settings run the same programs, so they take the Trainer (its pmapped
iteration) and the evaluator of the batch before instead of tracing and compiling them again.
"""

import json
from collections import OrderedDict

import jax
from ml_collections import ConfigDict

from srsa_jax.agents.trainer import Trainer

KEEP = 2  # programs kept a kind: each holds its executables (and their constants) on the device

_TRAINERS: OrderedDict = OrderedDict()
_EVALUATORS: OrderedDict = OrderedDict()


def _settings(config: ConfigDict) -> str:
    return json.dumps(config.to_dict(), sort_keys=True, default=str)


def _kept(cache: OrderedDict, key, make):
    if key in cache:
        cache.move_to_end(key)
        return cache[key][1]
    value = make()
    cache[key] = value
    while len(cache) > KEEP:
        cache.popitem(last=False)
    return value[1]


def trainer_for(env, config: ConfigDict, members: int) -> Trainer:
    """Trainer(env, config, members=members), the same object for the same env (identity),
    settings, member count and devices within this process."""
    key = (id(env), _settings(config), int(members), jax.local_device_count())
    # the env is kept beside its trainer, so its id is not reused while the entry lives
    return _kept(_TRAINERS, key, lambda: (env, Trainer(env, config, members=members)))


def evaluator_for(make, env, episodes: int, episode_length: int, success_key: str):
    """make(env, episodes, episode_length, success_key), kept for the same arguments."""
    key = (id(env), int(episodes), int(episode_length), str(success_key))
    return _kept(_EVALUATORS, key, lambda: (env, make(env, episodes, episode_length, success_key)))


def clear() -> None:
    _TRAINERS.clear()
    _EVALUATORS.clear()
