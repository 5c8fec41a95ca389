"""GAE, PPO and SIL losses against values worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.agents import losses, networks, sil

GAMMA, LAM = 0.5, 0.5  # gamma * lambda = 0.25 keeps the hand arithmetic exact


def test_gae_continuing_terminated_and_truncated_by_hand():
    # Three envs (columns), T = 3. Env 0 runs on; env 1 terminates at t=1; env 2 is truncated at
    # t=1 by the time limit, where next_values[1] = V(final obs) = 4 must be bootstrapped.
    rewards = jnp.array([[1.0, 1.0, 1.0], [2.0, 1.0, 1.0], [3.0, 1.0, 1.0]])
    values = jnp.array([[0.5, 1.0, 1.0], [1.0, 1.0, 1.0], [1.5, 1.0, 1.0]])
    next_values = jnp.array([[1.0, 2.0, 2.0], [1.5, 4.0, 4.0], [2.0, 2.0, 2.0]])
    terminations = jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    dones = jnp.array([[0.0, 0.0, 0.0], [0.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    adv, ret = losses.compute_gae(rewards, values, next_values, terminations, dones, GAMMA, LAM)
    # env 0: deltas 1 + .5 - .5 = 1, 2 + .75 - 1 = 1.75, 3 + 1 - 1.5 = 2.5;
    #        A2 = 2.5, A1 = 1.75 + .25 * 2.5 = 2.375, A0 = 1 + .25 * 2.375 = 1.59375
    # env 1: deltas 1, 1 + 0 - 1 = 0 (terminal: no bootstrap), 1; no carry across t=1
    # env 2: deltas 1, 1 + .5 * 4 - 1 = 2 (bootstrap from the final obs), 1; A0 = 1 + .25 * 2
    expected = np.array([[1.59375, 1.0, 1.5], [2.375, 0.0, 2.0], [2.5, 1.0, 1.0]])
    np.testing.assert_allclose(adv, expected, rtol=1e-6)
    np.testing.assert_allclose(ret, expected + np.asarray(values), rtol=1e-6)


def test_clipped_surrogate_by_hand():
    ratios = jnp.array([1.5, 0.5, 1.1, 0.5])
    adv = jnp.array([1.0, 1.0, -1.0, -1.0])
    loss = losses.clipped_surrogate_loss(jnp.log(ratios), jnp.zeros(4), adv, 0.2)
    # min(rA, clip(r)A): 1.2, 0.5, -1.1, -0.8 -> mean -0.05 -> loss 0.05
    np.testing.assert_allclose(loss, 0.05, rtol=1e-5)


def test_value_loss_with_and_without_clipping_by_hand():
    values, old, returns = jnp.array([1.0, 2.0]), jnp.array([0.5, 2.0]), jnp.array([2.0, 1.0])
    # unclipped: 0.5 * mean(1, 1) = 0.5; clipped V_c = (0.7, 2.0): max(1, 1.69), max(1, 1)
    np.testing.assert_allclose(losses.value_loss(values, old, returns, 0.2, False), 0.5)
    np.testing.assert_allclose(
        losses.value_loss(values, old, returns, 0.2, True), 0.6725, rtol=1e-6
    )


def test_gaussian_log_prob_entropy_bounds_and_normalisation_by_hand():
    lp = losses.gaussian_log_prob(jnp.array([[1.0, 0.0]]), jnp.zeros((1, 2)), jnp.array([0.0, 1.0]))
    # dim 0: -0.5 - 0.5 log 2pi; dim 1: 0 - 1 - 0.5 log 2pi
    np.testing.assert_allclose(lp, [-1.5 - np.log(2 * np.pi)], rtol=1e-6)
    np.testing.assert_allclose(
        losses.gaussian_entropy(jnp.zeros(3)), 3 * 0.5 * np.log(2 * np.pi * np.e), rtol=1e-6
    )
    # excess over 1.1: 0.2, 0, 0.4 -> 0.04 + 0.16
    np.testing.assert_allclose(losses.bounds_loss(jnp.array([[1.3, -1.0, -1.5]])), 0.2, rtol=1e-5)
    norm = losses.normalize_advantages(jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(norm, [-1.2247449, 0.0, 1.2247449], rtol=1e-5)


def test_sil_objective_by_hand_and_its_gradients():
    log_probs, values = jnp.array([-1.0, -2.0]), jnp.array([1.0, 3.0])
    returns, weights = jnp.array([2.0, 2.0]), jnp.ones(2)
    total, _ = sil.sil_objective(log_probs, values, returns, weights, value_coef=0.01)
    # (R - V)+ = (1, 0): policy 0.5 * (1 * 1 + 2 * 0) = 0.5; value 0.5 * 0.5 * (1 + 0) = 0.25
    np.testing.assert_allclose(total, 0.5 + 0.01 * 0.25, rtol=1e-6)
    d_logp, d_v = jax.grad(
        lambda lp, v: sil.sil_objective(lp, v, returns, weights, value_coef=0.01)[0], (0, 1)
    )(log_probs, values)
    # d/dlogp = -(R - V)+ / N; the policy term does not push V (stop-gradient):
    # d/dV = beta * 0.5 * 2 * (R - V)+ * (-1) / N
    np.testing.assert_allclose(d_logp, [-0.5, 0.0], rtol=1e-6)
    np.testing.assert_allclose(d_v, [-0.005, 0.0], rtol=1e-6)
    zero, _ = sil.sil_objective(log_probs, values, returns, jnp.zeros(2), value_coef=0.01)
    assert float(zero) == 0.0


def _tiny_agent(key):
    return networks.init_agent_params(
        key, 3, 4, 2, lstm_size=8, actor_hidden_sizes=(8,), critic_hidden_sizes=(8,)
    )


def test_lstm_unroll_resets_carry_at_episode_start():
    params = _tiny_agent(jax.random.PRNGKey(0))
    norm = networks.sub_normalizer(networks.init_normalizer(3, 4), networks.ACTOR_OBS_KEY)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 2, 3))
    start = jnp.zeros((5, 2)).at[3].set(1.0)
    carry = networks.init_policy_carry(2, 8)
    carry = networks.LSTMCarry(cell=carry.cell + 0.3, hidden=carry.hidden - 0.2)
    means, _ = networks.unroll_actor_sequence(params.actor, norm, carry, obs, start)
    fresh, _ = networks.unroll_actor_sequence(
        params.actor, norm, networks.init_policy_carry(2, 8), obs[3:], jnp.zeros((2, 2))
    )
    np.testing.assert_allclose(means[3:], fresh, atol=1e-6)
    uncut, _ = networks.unroll_actor_sequence(params.actor, norm, carry, obs, jnp.zeros((5, 2)))
    assert not np.allclose(uncut[3:], fresh, atol=1e-4)  # the reset mattered


def test_ppo_loss_composes_its_terms():
    params = _tiny_agent(jax.random.PRNGKey(2))
    normalizer = networks.init_normalizer(3, 4)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(3), 3)
    T, b = 4, 3
    obs_state = jax.random.normal(k1, (T, b, 3))
    obs_priv = jax.random.normal(k2, (T, b, 4))
    actions = jax.random.normal(k3, (T, b, 2))
    start = jnp.zeros((T, b)).at[0].set(1.0)
    carry0 = networks.init_policy_carry(b, 8)
    actor_norm = networks.sub_normalizer(normalizer, networks.ACTOR_OBS_KEY)
    means, log_std = networks.unroll_actor_sequence(
        params.actor, actor_norm, carry0, obs_state, start
    )
    log_probs = losses.gaussian_log_prob(actions, means, log_std)
    critic_norm = networks.sub_normalizer(normalizer, networks.CRITIC_OBS_KEY)
    values = networks.critic_value(params.critic, critic_norm, obs_priv)
    advantages = jnp.arange(T * b, dtype=jnp.float32).reshape(T, b)
    returns = values + 1.0
    batch = losses.SequenceBatch(
        obs_state, obs_priv, start, carry0, actions, log_probs, values, advantages, returns
    )
    total, metrics = losses.ppo_loss(
        params,
        normalizer,
        batch,
        clip_eps=0.2,
        critic_coef=2.0,
        entropy_coef=0.0,
        bounds_loss_coef=0.0,
        clip_value=True,
        normalize_advantage=True,
    )
    # same policy as the behaviour one: ratio 1, so the policy loss is -mean(normalised A) = 0;
    # the value moves by 0 < eps, so the clipped loss is 0.5 * (V - R)^2 = 0.5; times coef 2.
    np.testing.assert_allclose(metrics["policy_loss"], 0.0, atol=1e-6)
    np.testing.assert_allclose(metrics["value_loss"], 0.5, rtol=1e-6)
    np.testing.assert_allclose(metrics["approx_kl"], 0.0, atol=1e-6)
    np.testing.assert_allclose(total, 1.0, rtol=1e-5)
