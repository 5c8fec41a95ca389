"""Self-imitation learning (Oh et al., 2018; seed Algorithm 1): episode buffers and the SIL loss.

Episode buffers: instead of a variable-length list per env, every env keeps the last L steps in a
ring `EpisodeRing` of shape [L, B] that all envs write at the same slot each step (envs step in
lockstep). L = episode_length + horizon, so any episode that ends inside the newest rollout is
still wholly in the ring. After each rollout, discounted Monte Carlo returns
R_t = sum_k gamma^(k-t) r_k are computed backward over the ring (cut at every episode end), and
exactly the steps whose episode ended during that rollout go into the prioritised replay, so each
transition enters once, when its episode is complete (also when several episodes of one env end in
one rollout). At a time-limit truncation the return simply stops, as in Algorithm 1.
"""

import jax
import jax.numpy as jnp
from flax import struct

from srsa_jax.agents import losses, networks, replay
from srsa_jax.agents.networks import AgentParams
from srsa_jax.agents.replay import ReplayBuffer, SILSample


@struct.dataclass
class EpisodeRing:
    """The last L steps of every env: fields [L, B, ...]."""

    steps: SILSample  # ret holds the reward r_t until the returns are computed
    done: jax.Array  # [L, B] episode ended at this step
    valid: jax.Array  # [L, B] slot written
    cursor: jax.Array  # int32 scalar, next slot to write (same for all envs)


def ring_init(length: int, example: SILSample) -> EpisodeRing:
    """example: one step for all envs (fields [B, ...])."""
    steps = jax.tree.map(lambda x: jnp.zeros((length, *x.shape), x.dtype), example)
    batch = example.ret.shape[0]
    return EpisodeRing(
        steps=steps,
        done=jnp.zeros((length, batch), bool),
        valid=jnp.zeros((length, batch), bool),
        cursor=jnp.zeros((), jnp.int32),
    )


def ring_write(ring: EpisodeRing, steps: SILSample, done: jax.Array) -> EpisodeRing:
    """Appends T steps (fields [T, B, ...], rewards in `ret`; done [T, B]); T <= L."""
    length = ring.done.shape[0]
    horizon = done.shape[0]
    slots = (ring.cursor + jnp.arange(horizon)) % length
    new_steps = jax.tree.map(lambda old, new: old.at[slots].set(new), ring.steps, steps)
    return EpisodeRing(
        steps=new_steps,
        done=ring.done.at[slots].set(done.astype(bool)),
        valid=ring.valid.at[slots].set(True),
        cursor=((ring.cursor + horizon) % length).astype(jnp.int32),
    )


def completed_returns(
    rewards: jax.Array, done: jax.Array, valid: jax.Array, gamma: float, newest: int
) -> tuple[jax.Array, jax.Array]:
    """Monte Carlo returns over a chronological window (oldest first).

    Args:
      rewards, done, valid: [L, B], chronological.
      newest: how many of the last steps are new (the rollout just written).
    Returns:
      returns [L, B] (exact for steps of completed episodes) and ready [L, B]: the step's episode
      ended inside the newest `newest` steps, so the step goes into the replay now.
    """
    length = rewards.shape[0]
    is_new = jnp.arange(length) >= length - newest

    def backward(carry, step):
        next_return, next_end_is_new = carry
        reward, ended, new = step
        ret = reward + gamma * jnp.where(ended, 0.0, next_return)
        end_is_new = jnp.where(ended, new, next_end_is_new)
        return (ret, end_is_new), (ret, end_is_new)

    init = (jnp.zeros_like(rewards[0]), jnp.zeros_like(done[0], dtype=bool))
    _, (returns, end_is_new) = jax.lax.scan(
        backward,
        init,
        (rewards, done.astype(bool), jnp.broadcast_to(is_new[:, None], done.shape)),
        reverse=True,
    )
    return returns, end_is_new & valid.astype(bool)


def flush_completed(
    ring: EpisodeRing, buffer: ReplayBuffer, gamma: float, newest: int, key: jax.Array
) -> tuple[ReplayBuffer, jax.Array]:
    """Moves every step whose episode ended in the newest `newest` ring steps into the replay
    (in random order, see replay_add). Returns the replay and the number of transitions added.

    Only the [L, B] reward/done arrays are put in chronological order; the big per-step fields
    stay in ring order (the replay does not care about order).
    """
    length = ring.done.shape[0]
    order = (ring.cursor + jnp.arange(length)) % length  # chronological index -> ring slot
    returns_chrono, ready_chrono = completed_returns(
        ring.steps.ret[order], ring.done[order], ring.valid[order], gamma, newest
    )
    returns = jnp.zeros_like(returns_chrono).at[order].set(returns_chrono)
    ready = jnp.zeros_like(ready_chrono).at[order].set(ready_chrono)
    steps = ring.steps.replace(ret=returns)
    flat = jax.tree.map(lambda x: x.reshape((-1, *x.shape[2:])), steps)
    buffer = replay.replay_add(buffer, flat, ready.reshape(-1), key=key)
    return buffer, jnp.sum(ready.astype(jnp.int32))


def sil_objective(
    log_probs: jax.Array,
    values: jax.Array,
    returns: jax.Array,
    weights: jax.Array,
    *,
    value_coef: float,
) -> tuple[jax.Array, dict]:
    """L_sil = E_w[-log pi(a|s) * (R - V)+ + value_coef / 2 * ((R - V)+)^2].

    All inputs [N]; weights are 1 for a real sample and 0 to ignore one (normalised by their
    sum). The policy term treats (R - V)+ as a constant; the value term pulls V up toward R where
    R > V. Returns (scalar loss, metrics).
    """
    clipped_adv = jnp.maximum(returns - values, 0.0)
    weight_sum = jnp.maximum(jnp.sum(weights), 1.0)
    policy_term = jnp.sum(weights * -log_probs * jax.lax.stop_gradient(clipped_adv)) / weight_sum
    value_term = jnp.sum(weights * 0.5 * clipped_adv**2) / weight_sum
    metrics = {
        "sil_policy_loss": policy_term,
        "sil_value_loss": value_term,
        "sil_positive_fraction": jnp.sum(weights * (clipped_adv > 0)) / weight_sum,
    }
    return policy_term + value_coef * value_term, metrics


def sil_loss(
    params: AgentParams,
    normalizer,
    batch: SILSample,
    weights: jax.Array,
    *,
    value_coef: float,
    compute_dtype=jnp.float32,
) -> tuple[jax.Array, dict]:
    """sil_objective on a replay batch (fields [N, ...]) through the actor (one LSTM step from
    the stored carry) and the critic, both in `compute_dtype`; `normalizer` is the dict
    running-statistics state."""
    actor_norm = networks.sub_normalizer(normalizer, networks.ACTOR_OBS_KEY)
    critic_norm = networks.sub_normalizer(normalizer, networks.CRITIC_OBS_KEY)
    no_reset = jnp.zeros(batch.ret.shape, bool)
    _, mean, log_std = networks.actor_step(
        params.actor, actor_norm, batch.carry, batch.obs_state, no_reset, compute_dtype
    )
    log_probs = losses.gaussian_log_prob(batch.action, mean, log_std)
    values = networks.critic_value(params.critic, critic_norm, batch.obs_priv, compute_dtype)
    return sil_objective(log_probs, values, batch.ret, weights, value_coef=value_coef)
