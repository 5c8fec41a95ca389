"""Prioritised FIFO replay on device for self-imitation learning (C = capacity).

Items are `SILSample`s. Insertion is first-in first-out over a ring of fixed capacity; sampling is
proportional to a priority vector computed by the caller (SIL uses (R - V)+ ^ alpha with the
current critic, recomputed every iteration, so no per-item priority bookkeeping is needed).
"""

import jax
import jax.numpy as jnp
from flax import struct

from srsa_jax.agents.networks import LSTMCarry


@struct.dataclass
class SILSample:
    """What the SIL loss needs per transition (leading batch axis N)."""

    obs_state: jax.Array  # [N, Da] raw actor obs
    carry: LSTMCarry  # [N, H] actor carry entering the step (already reset at episode start)
    obs_priv: jax.Array  # [N, Dc] raw critic obs
    action: jax.Array  # [N, A] sampled (unclipped) action
    ret: jax.Array  # [N] discounted Monte Carlo return from this step to the episode end


@struct.dataclass
class ReplayBuffer:
    data: SILSample  # every field with leading axis C
    valid: jax.Array  # [C] bool, slot holds an item
    write_index: jax.Array  # int32 scalar, next slot to write


def replay_init(capacity: int, example: SILSample) -> ReplayBuffer:
    """Empty buffer shaped after one example item (fields without the batch axis)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), example)
    return ReplayBuffer(
        data=data,
        valid=jnp.zeros((capacity,), bool),
        write_index=jnp.zeros((), jnp.int32),
    )


def capacity_of(buffer: ReplayBuffer) -> int:
    return buffer.valid.shape[0]


def replay_add(
    buffer: ReplayBuffer, items: SILSample, mask: jax.Array, key: jax.Array | None = None
) -> ReplayBuffer:
    """Appends the items [N, ...] where mask [N] is true; the oldest slots are overwritten.

    Without a key the items go in their order and, if more than C are masked in, the last C are
    kept. With a key they go in a random order, so an overflow keeps a uniform random subset (what
    SIL wants when thousands of envs end their episodes at once). No two writes share a slot.
    """
    capacity = capacity_of(buffer)
    mask = mask.astype(bool)
    if key is None:
        rank = jnp.cumsum(mask.astype(jnp.int32)) - 1  # order among the masked-in items
    else:
        perm = jax.random.permutation(key, mask.shape[0])
        rank_in_perm = jnp.cumsum(mask[perm].astype(jnp.int32)) - 1
        rank = jnp.zeros_like(rank_in_perm).at[perm].set(rank_in_perm)
    count = jnp.sum(mask.astype(jnp.int32))
    keep = mask & (rank >= count - capacity)
    slots = jnp.where(keep, (buffer.write_index + rank) % capacity, capacity)  # capacity = drop

    def write(old, new):
        return old.at[slots].set(new, mode="drop")

    data = jax.tree.map(write, buffer.data, items)
    valid = buffer.valid.at[slots].set(True, mode="drop")
    write_index = (buffer.write_index + count) % capacity
    return ReplayBuffer(data=data, valid=valid, write_index=write_index.astype(jnp.int32))


def sil_priorities(
    returns: jax.Array, values: jax.Array, valid: jax.Array, alpha: float
) -> jax.Array:
    """(R - V)+ ^ alpha where valid, else 0. All [C] -> [C]."""
    positive = jnp.maximum(returns - values, 0.0)
    return jnp.where(valid & (positive > 0), positive**alpha, 0.0)


def sample_proportional(
    key: jax.Array, priorities: jax.Array, batch_size: int
) -> tuple[jax.Array, jax.Array]:
    """Indices [batch_size] drawn with probability p_i / sum p (with replacement).

    Inverse-CDF sampling (cumulative sum + searchsorted): O(C + batch log C), unlike a
    categorical draw that needs C Gumbel samples per index. Returns (indices, any_positive):
    when every priority is 0 the indices are meaningless and any_positive is False.
    """
    cdf = jnp.cumsum(priorities)
    total = cdf[-1]
    u = jax.random.uniform(key, (batch_size,)) * total
    indices = jnp.searchsorted(cdf, u, side="right")
    return jnp.clip(indices, 0, priorities.shape[0] - 1), total > 0


def gather(buffer: ReplayBuffer, indices: jax.Array) -> SILSample:
    return jax.tree.map(lambda x: x[indices], buffer.data)
