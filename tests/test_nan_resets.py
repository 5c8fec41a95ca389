"""An env whose state goes non-finite is reset by the training wrapper and counted; nothing
non-finite reaches the learner, and the training log reports the count."""

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import point_mass, train, wrappers
from srsa_jax.agents.config import default_config
from srsa_jax.config import apply_overrides


class BlowsUp(point_mass.PointMass):
    """The point mass, except that an action with x above 0.99 makes its position NaN."""

    def step(self, state, action):
        state = super().step(state, action)
        sim = state.pipeline_state
        blown = action[0] > 0.99
        sim = sim.replace(position=jnp.where(blown, jnp.nan, sim.position))
        return state.replace(pipeline_state=sim, obs=self._obs(sim))


def test_a_nan_env_is_reset_counted_and_hidden_from_the_learner():
    env = wrappers.wrap_for_training(BlowsUp(), 32, "cached")
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 4))
    step = jax.jit(env.step)
    action = jnp.zeros((4, 2)).at[1, 0].set(1.0)
    nxt = step(state, action)
    assert np.asarray(nxt.info["nan_resets"]).tolist() == [0, 1, 0, 0]
    assert np.asarray(nxt.done).tolist() == [0, 1, 0, 0]
    assert float(nxt.info["truncation"][1]) == 0.0  # a termination: no bootstrap from it
    assert float(nxt.reward[1]) == 0.0 and float(nxt.metrics["success"][1]) == 0.0
    for tree in (nxt.obs, nxt.info["final_obs"], nxt.reward, nxt.info["episode_return"]):
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(tree))
    np.testing.assert_array_equal(nxt.obs["state"][1], state.obs["state"][1])  # reset state
    again = step(nxt, jnp.zeros((4, 2)))
    assert np.asarray(again.info["nan_resets"]).tolist() == [0, 1, 0, 0]
    assert np.isfinite(np.asarray(again.obs["state"])).all()


class BlowsUpSometimes(point_mass.PointMass):
    """NaN whenever the policy's x action saturates: now and then under a random policy."""

    def step(self, state, action):
        state = super().step(state, action)
        sim = state.pipeline_state
        sim = sim.replace(position=jnp.where(action[0] > 0.98, jnp.nan, sim.position))
        return state.replace(pipeline_state=sim, obs=self._obs(sim))


def test_training_through_nans_reports_the_resets(tmp_path):
    config = apply_overrides(
        default_config(),
        [
            "num_envs=16",
            "ppo.horizon=16",
            "ppo.minibatch_size=128",
            "ppo.num_epochs=1",
            "sil.enabled=False",
            "network.lstm_size=8",
            "network.actor_hidden_sizes=(16,)",
            "network.critic_hidden_sizes=(16,)",
            "eval.episodes=0",
            "log_interval=1",
            "total_env_steps=512",
        ],
    )
    lines = []
    summary = train.train(BlowsUpSometimes(), config, tmp_path, print_fn=lines.append)
    last = summary.history[-1]
    assert last["nan_resets"] > 0
    assert any("NaN resets" in line for line in lines)
    finite = [v for r in summary.history for v in r.values() if isinstance(v, float)]
    assert np.isfinite(finite).all()
