"""Wrappers for training: brax's wrappers work with InsertionEnv; ours resets with fresh randomness.

Which to use:
- `make_training_env(task_ids, num_envs, config)` (RandomizedAutoReset): the batch env for
  training. Episodes are fixed-length and synchronous, so when the whole batch is done it draws
  a fresh randomised reset (new socket poses, start heights, ...) for every env inside one
  `lax.cond`: the reset costs one reset per episode, not one per step, and every episode is new.
  The finished step keeps its reward, done = 1, truncation = 1 and metrics; its final observation
  is kept in info["final_obs"] so a learner can bootstrap the truncated return correctly.
- brax `VmapWrapper` + `EpisodeWrapper` + `AutoResetWrapper` also work (tests/test_env.py), but
  brax's auto-reset returns each env to the cached first state of its first episode, so every
  episode of an env starts alike; use it only where that is wanted (e.g. brax's own trainers).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import ml_collections
from brax.envs.base import State, Wrapper

from envs.insertion import InsertionEnv, make_env


class RandomizedAutoReset(Wrapper):
    """A batch of `num_envs` envs; tasks assigned round-robin (env i gets task i mod T)."""

    def __init__(self, env: InsertionEnv, num_envs: int):
        super().__init__(env)
        self.num_envs = int(num_envs)
        self.task_indices = jnp.arange(self.num_envs, dtype=jnp.int32) % env.num_tasks
        self._reset_batch = jax.vmap(env.reset_task)
        self._step_batch = jax.vmap(env.step)

    def reset(self, rng: jax.Array) -> State:
        """rng: one key -> a batch of fresh episodes."""
        keys = jax.random.split(rng, self.num_envs)
        curriculum = getattr(self.env, "curriculum", None)
        extra = ()
        if curriculum is not None:
            extra = (jnp.broadcast_to(jnp.asarray(curriculum.initial_band), (self.num_envs, 2)),)
        state = self._reset_batch(keys, self.task_indices, *extra)
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        """Batched step; when every env is done, a fresh randomised reset of the whole batch."""
        state = state.replace(info={k: v for k, v in state.info.items() if k != "final_obs"})
        stepped = self._step_batch(state, action)

        def fresh(stepped):
            keys = jax.vmap(lambda k: jax.random.split(k)[1])(stepped.info["rng"])
            # Each env keeps its curriculum band (set by the trainer between iterations).
            band = stepped.info.get("curriculum_band")
            extra = () if band is None else (band,)
            new = self._reset_batch(keys, stepped.info["task_index"], *extra)
            info = dict(new.info, truncation=stepped.info["truncation"], final_obs=stepped.obs)
            return stepped.replace(pipeline_state=new.pipeline_state, obs=new.obs, info=info)

        def keep(stepped):
            return stepped.replace(info=dict(stepped.info, final_obs=stepped.obs))

        return jax.lax.cond(jnp.all(stepped.done > 0), fresh, keep, stepped)


def make_training_env(
    task_ids: str | Sequence[str],
    num_envs: int,
    config: ml_collections.ConfigDict | None = None,
) -> RandomizedAutoReset:
    """The batched, randomly auto-resetting training env of `task_ids` (see module docstring)."""
    return RandomizedAutoReset(make_env(task_ids, config), num_envs)
