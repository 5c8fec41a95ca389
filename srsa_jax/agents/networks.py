"""Actor and critic networks, observation normalisation and the deployable policy step.

Actor (seed Table 1): LSTM(lstm_size) -> MLP hidden_sizes with ELU -> Gaussian mean, plus a
state-independent log-std (initialised to 0). Critic: MLP hidden_sizes with ELU on the privileged
observation (asymmetric actor-critic). Both inputs are normalised by brax running statistics.

Precision: the modules take a compute dtype (`network.compute_dtype` of the learner config,
`compute_dtype_of`). "bfloat16" runs the matmuls and activations in bf16 (XLA accumulates the
matmuls in f32) while the parameters, the LSTM carry, the Gaussian mean, the value and every loss
stay f32; the parameter tree, so checkpoints and the library's fingerprint, does not change.

The deployable policy is the pair `PolicyParams` (actor normaliser + actor parameters) and the pure
function `policy_step`, which rebuilds the network from the parameter shapes, so parameters of
several policies stacked on a leading axis can be vmapped over without any other metadata.
"""

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics
from flax import struct

from srsa_jax.errors import SrsaError

ACTOR_OBS_KEY = "state"
CRITIC_OBS_KEY = "privileged_state"
# rl_games clips normalised inputs to +-5; it keeps rare outliers from saturating the LSTM gates.
NORMALISED_OBS_CLIP = 5.0
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

Params = Any
# network.compute_dtype names -> the dtype the matmuls and activations run in
COMPUTE_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def compute_dtype_of(name: str):
    """The jnp dtype of a `network.compute_dtype` name; a one-line SrsaError for another name."""
    if name not in COMPUTE_DTYPES:
        raise SrsaError(
            f"network.compute_dtype={name!r} is not one of: {', '.join(COMPUTE_DTYPES)}"
        )
    return COMPUTE_DTYPES[name]


@struct.dataclass
class LSTMCarry:
    """The actor's recurrent state; both fields [..., lstm_size]."""

    cell: jax.Array
    hidden: jax.Array


@struct.dataclass
class AgentParams:
    actor: Params
    critic: Params


@struct.dataclass
class PolicyParams:
    """What a deployed policy needs: the actor-input normaliser and the actor parameters."""

    normalizer: running_statistics.NestedMeanStd  # mean/std of obs["state"], each [obs_size]
    actor: Params


def init_policy_carry(batch_size: int, lstm_size: int = 256) -> LSTMCarry:
    zeros = jnp.zeros((batch_size, lstm_size), jnp.float32)
    return LSTMCarry(cell=zeros, hidden=zeros)


def reset_carry(carry: LSTMCarry, episode_start: jax.Array) -> LSTMCarry:
    """Zeroes the carry of envs whose episode starts now. carry [B, H], episode_start [B]."""
    keep = 1.0 - episode_start.astype(carry.cell.dtype)[..., None]
    return LSTMCarry(cell=carry.cell * keep, hidden=carry.hidden * keep)


class ActorNetwork(nn.Module):
    """One recurrent step: (carry [B, H], obs [B, D]) -> (carry, mean [B, A], log_std [A]).

    The LSTM's four gates are one matmul over the input and one over the hidden state
    (flax's OptimizedLSTMCell concatenates the per-gate kernels); carry and mean come out f32.
    `recur` and `head` are the two halves, so an unroll runs only the LSTM step by step and the
    MLP head once over all steps (`unroll_actor_sequence`).
    """

    action_size: int
    lstm_size: int = 256
    hidden_sizes: Sequence[int] = (256, 128, 64)
    dtype: Any = jnp.float32  # compute dtype of the matmuls and activations

    def setup(self):
        self.lstm = nn.OptimizedLSTMCell(self.lstm_size, dtype=self.dtype)
        self.hidden = [nn.Dense(size, dtype=self.dtype) for size in self.hidden_sizes]
        self.mean = nn.Dense(
            self.action_size,
            dtype=self.dtype,
            kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "uniform"),
        )
        self.log_std = self.param("log_std", nn.initializers.zeros, (self.action_size,))

    def recur(self, carry: LSTMCarry, obs: jax.Array) -> LSTMCarry:
        """The LSTM step alone: (carry [B, H], obs [B, D]) -> carry (f32)."""
        (cell, hidden), _ = self.lstm((carry.cell, carry.hidden), obs)
        return LSTMCarry(cell=cell.astype(jnp.float32), hidden=hidden.astype(jnp.float32))

    def head(self, hidden: jax.Array) -> tuple[jax.Array, jax.Array]:
        """LSTM output [..., H] -> (mean [..., A] f32, log_std [A])."""
        features = hidden
        for layer in self.hidden:
            features = nn.elu(layer(features))
        return self.mean(features).astype(jnp.float32), self.log_std

    def __call__(self, carry: LSTMCarry, obs: jax.Array):
        new_carry = self.recur(carry, obs)
        mean, log_std = self.head(new_carry.hidden)
        return new_carry, mean, log_std


class CriticNetwork(nn.Module):
    """privileged obs [B, D] -> value [B] (f32 whatever the compute dtype)."""

    hidden_sizes: Sequence[int] = (256, 128, 64)
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        features = obs
        for i, size in enumerate(self.hidden_sizes):
            features = nn.elu(nn.Dense(size, dtype=self.dtype, name=f"hidden_{i}")(features))
        value = nn.Dense(1, dtype=self.dtype, name="value")(features)[..., 0]
        return value.astype(jnp.float32)


def _hidden_sizes_of(params: Params) -> tuple[int, ...]:
    sizes, i = [], 0
    while f"hidden_{i}" in params:
        sizes.append(int(params[f"hidden_{i}"]["kernel"].shape[-1]))
        i += 1
    return tuple(sizes)


def actor_from_params(actor_params: Params, dtype=jnp.float32) -> ActorNetwork:
    """Rebuilds the actor module from its parameter shapes (no config needed)."""
    p = actor_params["params"]
    return ActorNetwork(
        action_size=int(p["mean"]["kernel"].shape[-1]),
        lstm_size=int(p["lstm"]["hi"]["kernel"].shape[-1]),
        hidden_sizes=_hidden_sizes_of(p),
        dtype=dtype,
    )


def critic_from_params(critic_params: Params, dtype=jnp.float32) -> CriticNetwork:
    return CriticNetwork(hidden_sizes=_hidden_sizes_of(critic_params["params"]), dtype=dtype)


def lstm_size_of(actor_params: Params) -> int:
    return int(actor_params["params"]["lstm"]["hi"]["kernel"].shape[-1])


def init_agent_params(
    key: jax.Array,
    actor_obs_size: int,
    critic_obs_size: int,
    action_size: int,
    lstm_size: int = 256,
    actor_hidden_sizes: Sequence[int] = (256, 128, 64),
    critic_hidden_sizes: Sequence[int] = (256, 128, 64),
) -> AgentParams:
    key_actor, key_critic = jax.random.split(key)
    actor = ActorNetwork(action_size, lstm_size, tuple(actor_hidden_sizes))
    critic = CriticNetwork(tuple(critic_hidden_sizes))
    actor_params = actor.init(
        key_actor, init_policy_carry(1, lstm_size), jnp.zeros((1, actor_obs_size))
    )
    critic_params = critic.init(key_critic, jnp.zeros((1, critic_obs_size)))
    return AgentParams(actor=actor_params, critic=critic_params)


def init_normalizer(actor_obs_size: int, critic_obs_size: int):
    """Running statistics over the dict {"state": [Da], "privileged_state": [Dc]}."""
    example = {
        ACTOR_OBS_KEY: jnp.zeros((actor_obs_size,), jnp.float32),
        CRITIC_OBS_KEY: jnp.zeros((critic_obs_size,), jnp.float32),
    }
    # std_eps as a float32 array, not a Python float: a weakly typed leaf would make a restored
    # checkpoint (strongly typed) miss the compiled iteration's cache.
    return running_statistics.init_state(example).replace(std_eps=jnp.float32(0.0))


def normalize(x: jax.Array, mean_std: running_statistics.NestedMeanStd) -> jax.Array:
    return running_statistics.normalize(x, mean_std, max_abs_value=NORMALISED_OBS_CLIP)


def sub_normalizer(normalizer, key: str) -> running_statistics.NestedMeanStd:
    """The mean/std of one observation entry of a dict normaliser."""
    return running_statistics.NestedMeanStd(mean=normalizer.mean[key], std=normalizer.std[key])


def actor_step(
    actor_params: Params,
    normalizer: running_statistics.NestedMeanStd,
    carry: LSTMCarry,
    obs_state: jax.Array,
    episode_start: jax.Array,
    dtype=jnp.float32,
):
    """One actor step from raw obs. obs_state [B, Da], episode_start [B] -> (carry, mean, log_std).

    The carry is zeroed where an episode starts before it enters the LSTM; `dtype` is the
    compute dtype (normalisation stays f32).
    """
    carry = reset_carry(carry, episode_start)
    net = actor_from_params(actor_params, dtype)
    new_carry, mean, log_std = net.apply(actor_params, carry, normalize(obs_state, normalizer))
    return new_carry, mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def unroll_actor_sequence(
    actor_params: Params,
    normalizer: running_statistics.NestedMeanStd,
    initial_carry: LSTMCarry,
    obs_state: jax.Array,
    episode_start: jax.Array,
    dtype=jnp.float32,
    unroll: int = 1,
) -> tuple[jax.Array, jax.Array]:
    """actor_step over a sequence: obs_state [T, b, Da], episode_start [T, b] -> (mean
    [T, b, A], log_std [A]); only the LSTM runs step by step (`unroll` steps a loop trip),
    the head once over [T, b]."""
    net = actor_from_params(actor_params, dtype)
    normalised = normalize(obs_state, normalizer)

    def step(carry, inputs):
        obs, start = inputs
        carry = net.apply(actor_params, reset_carry(carry, start), obs, method=net.recur)
        return carry, carry.hidden

    _, hiddens = jax.lax.scan(
        step, initial_carry, (normalised, episode_start), unroll=max(1, int(unroll))
    )
    mean, log_std = net.apply(actor_params, hiddens, method=net.head)
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def critic_value(
    critic_params: Params, normalizer, obs_priv: jax.Array, dtype=jnp.float32
) -> jax.Array:
    """Value of raw privileged obs [B, Dc] -> [B] (f32), computed in `dtype`."""
    net = critic_from_params(critic_params, dtype)
    return net.apply(critic_params, normalize(obs_priv, normalizer))


def policy_step(
    policy_params: PolicyParams, carry: LSTMCarry, obs_state: jax.Array, done_mask: jax.Array
) -> tuple[LSTMCarry, jax.Array]:
    """Deterministic deployment step: (carry [B, H], obs [B, Da], episode_start [B]) -> action.

    The action is the Gaussian mean clipped to [-1, 1]. Works under vmap over a leading policy
    axis of stacked `PolicyParams` (and carries/obs with that axis).
    """
    carry, mean, _ = actor_step(
        policy_params.actor, policy_params.normalizer, carry, obs_state, done_mask
    )
    return carry, jnp.clip(mean, -1.0, 1.0)


def policy_params_from(agent_params: AgentParams, normalizer) -> PolicyParams:
    return PolicyParams(
        normalizer=sub_normalizer(normalizer, ACTOR_OBS_KEY), actor=agent_params.actor
    )
