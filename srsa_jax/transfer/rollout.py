"""The transfer matrix's jitted chunk rollout: source policies on a grid of env slots.

A chunk is a grid of env slots [sources, slots per source]: row r runs source policy r
(parameters stacked on a leading axis, vmapped) on a queue of episodes (target task index, episode
index). A slot runs one episode at a time and takes the row's next one when it ends. The slot
and queue axes are sharded over the local devices.

Seeding: episode e of every (source, target) pair starts from `fold_in(PRNGKey(seed), e)`, split
once more as `InsertionEnv.reset` does before `reset_task`. That is what
`srsa_jax.agents.evaluate.evaluate_policy` feeds a single-task env, so the matrix's diagonal
equals each policy's own evaluation, every source meets the same initial states, and a resumed
run computes every episode as an uninterrupted one.
"""

import dataclasses
import functools
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh
from jax.sharding import PartitionSpec as P

from srsa_jax.agents import networks
from srsa_jax.agents.wrappers import select
from srsa_jax.errors import SrsaError

SLOT_AXIS = "slots"


@dataclasses.dataclass(frozen=True)
class PolicyFns:
    """A deterministic recurrent policy, batched over a leading env axis.

    step(params, carry, obs [B, D], episode_start [B]) -> (carry, action [B, A])
    init_carry(params, batch_size) -> carry
    """

    step: Callable
    init_carry: Callable
    obs_key: str = "state"


@functools.cache
def default_policy_fns() -> PolicyFns:
    """The learner's LSTM actor (srsa_jax.agents.networks), deterministic actions."""

    def init_carry(params, batch_size):
        return networks.init_policy_carry(batch_size, networks.lstm_size_of(params.actor))

    return PolicyFns(
        step=networks.policy_step, init_carry=init_carry, obs_key=networks.ACTOR_OBS_KEY
    )


def _episode_key(seed, episode) -> jax.Array:
    return jax.random.fold_in(jax.random.PRNGKey(seed), episode)


def _task_reset_key(episode_key: jax.Array) -> jax.Array:
    # InsertionEnv.reset(key) splits off a task-choice key, then calls reset_task(first half).
    return jax.random.split(episode_key)[0]


def episode_reset_key(seed: int, episode: int) -> jax.Array:
    """The key given to `env.reset_task` for episode `episode` under `seed` (any source, target)."""
    return _task_reset_key(_episode_key(jnp.uint32(seed), jnp.uint32(episode)))


# Policy steps between refills of the slots whose episode ended (an episode that succeeds waits
# for the next refill; a refill resets every slot's env once and keeps the reset where needed).
REFILL_EVERY = 8


@struct.dataclass
class SlotCarry:
    """The chunk's state between policy steps; slots [R, M] (env state flat, R * M), queue
    [R, Q]."""

    env_state: Any
    policy_carry: Any
    item: jax.Array  # [R, M] queue index of the slot's episode (Q: none left, idle)
    steps: jax.Array  # [R, M] policy steps into that episode
    running: jax.Array  # [R, M] its outcome is not known yet
    episode_start: jax.Array  # [R, M] the next policy step is the episode's first
    reward_sum: jax.Array  # [R, M]
    handed_out: jax.Array  # [R] queue items given to slots so far
    success: jax.Array  # [R, Q] outcome of every queue item
    returns: jax.Array  # [R, Q]


@struct.dataclass
class EpisodeOutcome:
    success: jax.Array  # [..., Q] latched success at the episode's end, 0 or 1
    reward_sum: jax.Array  # [..., Q] undiscounted return up to the episode's end


def episode_length_of(env) -> int:
    """The env's fixed episode length: its `episode_length` attribute or config entry."""
    for holder in (env, getattr(env, "config", None), getattr(env, "_config", None)):
        value = getattr(holder, "episode_length", None) if holder is not None else None
        if value is not None:
            return int(value)
    raise SrsaError(
        f"{type(env).__name__} has no episode_length (attribute or config): pass episode_length"
    )


def _observation(obs, key: str):
    return obs[key] if isinstance(obs, dict) else obs


# Cached so that repeated runs on one env object (resume, extension, tests) compile once.
@functools.lru_cache(maxsize=4)
def make_chunk_rollout(
    env,
    policy: PolicyFns,
    episode_length: int,
    mesh: Mesh,
    slots_per_source: int,
    stop_at_success: bool = False,
) -> Callable:
    """A jitted fn(stacked_params, target_index [R, Q], episode_index [R, Q], valid [R, Q], seed)
    -> EpisodeOutcome [R, Q]: every valid queue item (a prefix of each row) is one deterministic
    episode of at most `episode_length` steps.

    Row r uses source r of `stacked_params` (leading axis R) on `slots_per_source` (M) env
    slots; a slot whose episode ended takes the row's next queue item at the next refill.
    An episode ends at its time limit or, with `stop_at_success`, at success: success latches,
    so its outcome is that of the full-length episode, and its return is the return up to then.
    The slot and queue axes are split over the devices of `mesh` (M and Q multiples of their
    number), each device running its own part of the queue; parameters are replicated.
    """
    # The env runs on one flat batch of R * M slots (as in training); only the policy sees the
    # [R, M] grid, vmapped over its source axis R.
    reset = jax.vmap(env.reset_task)
    step = jax.vmap(env.step)
    act = jax.vmap(policy.step)
    refill_every = min(REFILL_EVERY, episode_length) if stop_at_success else episode_length
    slots = slots_per_source // mesh.size

    def reset_key(seed, episode):
        return _task_reset_key(_episode_key(seed, episode))

    def chunk(stacked_params, target_index, episode_index, valid, seed):
        rows, queue = target_index.shape
        row = jnp.arange(rows)[:, None]
        queue_length = valid.sum(axis=1).astype(jnp.int32)

        def started(item, take, env_state):
            """Env states of the slots in `take` reset to their queue `item`, others kept."""
            at = jnp.minimum(item, queue - 1)
            episodes = episode_index[row, at].reshape(-1).astype(jnp.uint32)
            keys = jax.vmap(reset_key, in_axes=(None, 0))(seed, episodes)
            fresh = reset(keys, target_index[row, at].reshape(-1))
            return fresh if env_state is None else select(take.reshape(-1), fresh, env_state)

        def policy_step(carry: SlotCarry, _):
            obs = _observation(carry.env_state.obs, policy.obs_key)
            obs = obs.reshape(rows, slots, *obs.shape[1:])
            policy_carry, action = act(stacked_params, carry.policy_carry, obs, carry.episode_start)
            env_state = step(carry.env_state, action.reshape(rows * slots, *action.shape[2:]))
            reward = env_state.reward.reshape(rows, slots)
            success = env_state.metrics["success"].reshape(rows, slots).astype(jnp.float32)
            steps = carry.steps + 1
            reward_sum = carry.reward_sum + jnp.where(carry.running, reward, 0.0)
            ends = steps >= episode_length
            if stop_at_success:
                ends = ends | (success > 0.5)
            ends = carry.running & ends
            written = jnp.where(ends, carry.item, queue)  # out of range: dropped
            return carry.replace(
                env_state=env_state,
                policy_carry=policy_carry,
                steps=steps,
                running=carry.running & ~ends,
                episode_start=jnp.zeros_like(carry.episode_start),
                reward_sum=reward_sum,
                success=carry.success.at[row, written].set(success, mode="drop"),
                returns=carry.returns.at[row, written].set(reward_sum, mode="drop"),
            ), None

        def refill(carry: SlotCarry) -> SlotCarry:
            free = ~carry.running
            item = carry.handed_out[:, None] + jnp.cumsum(free, axis=1) - 1
            take = free & (item < queue_length[:, None])
            env_state = jax.lax.cond(
                take.any(),
                lambda: started(item, take, carry.env_state),
                lambda: carry.env_state,
            )
            return carry.replace(
                env_state=env_state,
                item=jnp.where(take, item, jnp.where(free, queue, carry.item)),
                steps=jnp.where(take, 0, carry.steps),
                running=carry.running | take,
                episode_start=take,
                reward_sum=jnp.where(take, 0.0, carry.reward_sum),
                handed_out=carry.handed_out + take.sum(axis=1),
            )

        def wave(carry: SlotCarry) -> SlotCarry:
            carry, _ = jax.lax.scan(policy_step, carry, None, length=refill_every)
            return refill(carry)

        item = jnp.broadcast_to(jnp.arange(slots), (rows, slots))
        take = item < queue_length[:, None]
        first = SlotCarry(
            env_state=started(item, take, None),
            policy_carry=jax.vmap(lambda params: policy.init_carry(params, slots))(stacked_params),
            item=jnp.where(take, item, queue),
            steps=jnp.zeros((rows, slots), jnp.int32),
            running=take,
            episode_start=jnp.zeros((rows, slots), bool),
            reward_sum=jnp.zeros((rows, slots), jnp.float32),
            handed_out=take.sum(axis=1),
            success=jnp.zeros((rows, queue), jnp.float32),
            returns=jnp.zeros((rows, queue), jnp.float32),
        )
        last = jax.lax.while_loop(lambda c: c.running.any(), wave, first)
        return EpisodeOutcome(success=last.success, reward_sum=last.returns)

    slot_spec = P(None, SLOT_AXIS)
    sharded = jax.shard_map(
        chunk,
        mesh=mesh,
        in_specs=(P(), slot_spec, slot_spec, slot_spec, P()),
        out_specs=slot_spec,
        # Env code builds constants (zeros, counters) that are not marked as varying over the
        # slot axis; every slot is independent, so the replication check has nothing to prove.
        check_vma=False,
    )
    return jax.jit(sharded)


def local_mesh(devices: Sequence | None = None) -> Mesh:
    devices = list(devices) if devices is not None else jax.local_devices()
    return Mesh(np.array(devices), (SLOT_AXIS,))
