"""RandomizedAutoReset and the training env: fresh episodes after every auto-reset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import wrappers
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS


class _CounterEnv(Env):
    """A tiny brax Env (no physics) to test RandomizedAutoReset's logic exactly."""

    episode_length = 3
    num_tasks = 2

    def reset_task(self, rng, task_index):
        rng, draw = jax.random.split(rng)
        obs = jax.random.uniform(draw, (2,))
        info = {"task_index": task_index, "step": jnp.int32(0), "rng": rng, "truncation": 0.0}
        return State(None, obs, jnp.float32(0), jnp.float32(0), {"m": jnp.float32(0)}, info)

    def reset(self, rng):
        return self.reset_task(rng, 0)

    def step(self, state, action):
        step = state.info["step"] + 1
        done = (step >= self.episode_length).astype(jnp.float32)
        info = dict(state.info, step=step, truncation=done)
        obs = state.obs + action
        return state.replace(
            obs=obs,
            reward=jnp.float32(1),
            done=done,
            info=info,
            metrics={"m": step.astype(jnp.float32)},
        )

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 2

    @property
    def backend(self):
        return "none"


def test_randomized_auto_reset_draws_fresh_episodes():
    env = wrappers.RandomizedAutoReset(_CounterEnv(), num_envs=4)
    np.testing.assert_array_equal(np.asarray(env.task_indices), [0, 1, 0, 1])
    step = jax.jit(env.step)
    s0 = env.reset(jax.random.PRNGKey(0))
    s = s0
    for _ in range(2):
        s = step(s, jnp.ones((4, 2)))
        assert not np.asarray(s.done).any()
    s = step(s, jnp.ones((4, 2)))
    assert np.asarray(s.done).all() and np.asarray(s.info["truncation"]).all()
    np.testing.assert_allclose(np.asarray(s.info["final_obs"]), np.asarray(s0.obs) + 3.0)
    assert np.all(np.asarray(s.metrics["m"]) == 3)  # the finished episode's metrics stay
    assert np.all(np.asarray(s.info["step"]) == 0)  # a new episode started
    assert not np.allclose(np.asarray(s.obs), np.asarray(s0.obs))  # with fresh randomness
    np.testing.assert_array_equal(np.asarray(s.info["task_index"]), [0, 1, 0, 1])
    s = step(s, jnp.zeros((4, 2)))
    assert not np.asarray(s.done).any()


@pytest.mark.slow
def test_training_env_on_the_real_env():
    train = wrappers.make_training_env([EASY_TASK_ID, SMOKE_TASK_IDS[0]], num_envs=4)
    step = jax.jit(train.step)
    s0 = train.reset(jax.random.PRNGKey(0))
    s = s0
    for _ in range(train.env.config.episode_length):
        s = step(s, jnp.zeros((4, 6)))
    assert np.asarray(s.done).all()
    assert np.all(np.asarray(s.info["step"]) == 0)
    assert not np.allclose(np.asarray(s.info["socket_pos"]), np.asarray(s0.info["socket_pos"]))
    assert np.isfinite(np.asarray(s.obs["state"])).all()
