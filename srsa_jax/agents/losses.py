"""PPO losses and GAE as pure functions (shapes in docstrings; T = time, B = batch, A = actions).

Termination vs truncation (brax convention): `done` marks the last step of an episode, and
`info["truncation"]` marks a done caused by the time limit. The training wrapper keeps the
observation reached *before* auto-reset in `info["final_obs"]` (see wrappers.py), and the rollout
evaluates the critic on it for every step: `next_values[t] = V(final_obs[t + 1])`. That is the
bootstrap target at a time-limit truncation and equals V(obs[t + 1]) on every other step, so GAE
needs no special case: it bootstraps unless the step terminated, and it never carries advantage
across an episode boundary.
"""

import jax
import jax.numpy as jnp
from flax import struct

from srsa_jax.agents import networks
from srsa_jax.agents.networks import AgentParams, LSTMCarry

# rl_games' soft bound for the bounds loss on the Gaussian mean.
MEAN_SOFT_BOUND = 1.1


def compute_gae(
    rewards: jax.Array,
    values: jax.Array,
    next_values: jax.Array,
    terminations: jax.Array,
    dones: jax.Array,
    gamma: float,
    gae_lambda: float,
) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation.

    Args (all [T, B], time-major):
      rewards: r_t.
      values: V(s_t).
      next_values: V of the observation reached by step t before any auto-reset.
      terminations: 1 where the episode ended by a terminal state (no bootstrap).
      dones: 1 where the episode ended at t for any reason (termination or truncation).
    Returns:
      advantages [T, B], returns (advantages + values) [T, B].
    """
    not_terminal = 1.0 - terminations
    deltas = rewards + gamma * not_terminal * next_values - values
    continues = gamma * gae_lambda * (1.0 - dones)

    def backward(next_advantage, step):
        delta, cont = step
        advantage = delta + cont * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(
        backward, jnp.zeros_like(rewards[0]), (deltas, continues), reverse=True
    )
    return advantages, advantages + values


def gaussian_log_prob(actions: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Diagonal Gaussian log-density. actions, mean [..., A]; log_std [A] -> [...]."""
    z = (actions - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of a diagonal Gaussian with log-std [A] -> scalar."""
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e))


def normalize_advantages(advantages: jax.Array, axis_name: str | None = None) -> jax.Array:
    """(A - mean) / (std + 1e-8) over all elements (and over devices when axis_name is given)."""
    mean = jnp.mean(advantages)
    mean_sq = jnp.mean(advantages**2)
    if axis_name is not None:
        mean = jax.lax.pmean(mean, axis_name)
        mean_sq = jax.lax.pmean(mean_sq, axis_name)
    std = jnp.sqrt(jnp.maximum(mean_sq - mean**2, 0.0))
    return (advantages - mean) / (std + 1e-8)


def clipped_surrogate_loss(
    log_probs: jax.Array, old_log_probs: jax.Array, advantages: jax.Array, clip_eps: float
) -> jax.Array:
    """PPO policy loss -E[min(rho A, clip(rho, 1-eps, 1+eps) A)]; inputs same shape -> scalar."""
    ratio = jnp.exp(log_probs - old_log_probs)
    unclipped = ratio * advantages
    clipped = jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    return -jnp.mean(jnp.minimum(unclipped, clipped))


def value_loss(
    values: jax.Array,
    old_values: jax.Array,
    returns: jax.Array,
    clip_eps: float,
    clip_value: bool,
) -> jax.Array:
    """0.5 E[(V - R)^2], or with rl_games value clipping 0.5 E[max((V - R)^2, (V_c - R)^2)]
    where V_c = V_old + clip(V - V_old, -eps, eps). Inputs same shape -> scalar."""
    loss = (values - returns) ** 2
    if clip_value:
        clipped = old_values + jnp.clip(values - old_values, -clip_eps, clip_eps)
        loss = jnp.maximum(loss, (clipped - returns) ** 2)
    return 0.5 * jnp.mean(loss)


def bounds_loss(mean: jax.Array) -> jax.Array:
    """rl_games bound on the Gaussian mean [..., A]: E[sum_a relu(|mu_a| - 1.1)^2] -> scalar."""
    excess = jnp.maximum(jnp.abs(mean) - MEAN_SOFT_BOUND, 0.0)
    return jnp.mean(jnp.sum(excess**2, axis=-1))


@struct.dataclass
class SequenceBatch:
    """PPO minibatch of whole env sequences (time-major): b sequences of length T."""

    obs_state: jax.Array  # [T, b, Da] raw actor obs
    obs_priv: jax.Array  # [T, b, Dc] raw critic obs
    episode_start: jax.Array  # [T, b] 1 where the carry is reset before the step
    initial_carry: LSTMCarry  # [b, H] carry entering step 0
    actions: jax.Array  # [T, b, A] sampled (unclipped) actions
    old_log_probs: jax.Array  # [T, b]
    old_values: jax.Array  # [T, b]
    advantages: jax.Array  # [T, b]
    returns: jax.Array  # [T, b]


def ppo_loss(
    params: AgentParams,
    normalizer,
    batch: SequenceBatch,
    *,
    clip_eps: float,
    critic_coef: float,
    entropy_coef: float,
    bounds_loss_coef: float,
    clip_value: bool,
    normalize_advantage: bool,
    axis_name: str | None = None,
    compute_dtype=jnp.float32,
    lstm_unroll: int = 1,
) -> tuple[jax.Array, dict]:
    """Total PPO loss = policy + critic_coef * value - entropy_coef * entropy + bounds term.

    `normalizer` is the dict running-statistics state over "state" / "privileged_state";
    the networks run in `compute_dtype`, the loss terms in f32.
    Returns (scalar loss, metrics dict of scalars).
    """
    actor_norm = networks.sub_normalizer(normalizer, networks.ACTOR_OBS_KEY)
    critic_norm = networks.sub_normalizer(normalizer, networks.CRITIC_OBS_KEY)
    means, log_std = networks.unroll_actor_sequence(
        params.actor,
        actor_norm,
        batch.initial_carry,
        batch.obs_state,
        batch.episode_start,
        compute_dtype,
        lstm_unroll,
    )
    log_probs = gaussian_log_prob(batch.actions, means, log_std)
    values = networks.critic_value(params.critic, critic_norm, batch.obs_priv, compute_dtype)
    advantages = batch.advantages
    if normalize_advantage:
        advantages = normalize_advantages(advantages, axis_name)
    policy_loss = clipped_surrogate_loss(log_probs, batch.old_log_probs, advantages, clip_eps)
    v_loss = value_loss(values, batch.old_values, batch.returns, clip_eps, clip_value)
    entropy = gaussian_entropy(log_std)
    b_loss = bounds_loss(means)
    total = policy_loss + critic_coef * v_loss - entropy_coef * entropy + bounds_loss_coef * b_loss
    approx_kl = jnp.mean(batch.old_log_probs - log_probs)
    clip_fraction = jnp.mean(jnp.abs(jnp.exp(log_probs - batch.old_log_probs) - 1.0) > clip_eps)
    metrics = {
        "policy_loss": policy_loss,
        "value_loss": v_loss,
        "entropy": entropy,
        "bounds_loss": b_loss,
        "approx_kl": approx_kl,
        "clip_fraction": clip_fraction,
    }
    return total, metrics
