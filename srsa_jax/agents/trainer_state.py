"""The state and layout of a population's training: what each member carries between
iterations (`TrainingState`, leaves [D, P, ...]), what it is started from (`MemberInit`), the
per-member settings held as data, and how envs, horizon and minibatches divide (`Layout`).
"""

import dataclasses
from typing import Any

import jax
from brax.envs.base import Env, State
from brax.training.acme import running_statistics
from flax import struct
from ml_collections import ConfigDict

from srsa_jax.agents.networks import ACTOR_OBS_KEY, CRITIC_OBS_KEY, AgentParams, LSTMCarry
from srsa_jax.agents.replay import ReplayBuffer
from srsa_jax.agents.sil import EpisodeRing
from srsa_jax.errors import SrsaError


@struct.dataclass
class MemberSettings:
    """Per-member switches, data of the compiled program (changing them does not recompile)."""

    task_index: jax.Array  # int32: the env task this member's envs run (env.reset_task)
    sparse_reward: jax.Array  # bool: reward 1 at the step success latches, else the env's reward
    sil: jax.Array  # bool: apply the SIL update


@struct.dataclass
class TrainingState:
    """Everything one iteration reads and writes; leaves [D, P, ...]."""

    params: AgentParams
    ppo_opt_state: Any
    sil_opt_state: Any  # None when SIL is off in the config
    normalizer: running_statistics.RunningStatisticsState
    env_state: State  # [E] envs of this device and member
    carry: LSTMCarry  # [E, H] actor carry entering the next step (reset not yet applied)
    episode_start: jax.Array  # [E] the next step starts an episode
    ring: EpisodeRing | None
    replay: ReplayBuffer | None
    rng: jax.Array  # [2]
    iteration: jax.Array  # int32, iterations done
    settings: MemberSettings


@struct.dataclass
class Rollout:
    """One horizon of one member's experience, time-major [T, E, ...]."""

    obs_state: jax.Array
    obs_priv: jax.Array
    episode_start: jax.Array
    carry: LSTMCarry  # carry entering each step, after the episode-start reset
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    next_values: jax.Array  # V(obs reached by the step, before auto-reset)
    rewards: jax.Array
    terminations: jax.Array
    dones: jax.Array
    success: jax.Array
    episode_return: jax.Array


@struct.dataclass
class _RolloutCarry:
    env_state: State  # [P, E]
    carry: LSTMCarry  # [P, E, H]
    episode_start: jax.Array  # [P, E]
    key: jax.Array  # [P, 2]


@dataclasses.dataclass(frozen=True)
class MemberInit:
    """How one member starts: seed, task, optional initial policy, reward mode, SIL."""

    seed: int = 0
    task_index: int = 0
    params: AgentParams | None = None
    normalizer: Any = None
    sparse_reward: bool = False
    sil: bool = True


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    actor_obs_size: int
    critic_obs_size: int
    action_size: int


@dataclasses.dataclass(frozen=True)
class Layout:
    """Per-device, per-member sizes derived from the config and the device count."""

    num_devices: int
    envs_per_device: int
    horizon: int
    sequence_length: int
    sequences_per_minibatch: int
    num_minibatches: int
    ring_length: int
    replay_capacity: int
    sil_batch: int
    sil_slices: int  # equal slices of one SIL update's batch, their gradients averaged

    @property
    def env_steps_per_iteration(self) -> int:
        """Samples one member collects in an iteration (over all devices)."""
        return self.num_devices * self.envs_per_device * self.horizon


def env_spec_of(env: Env) -> EnvSpec:
    shapes = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    obs = shapes.obs
    if not isinstance(obs, dict) or ACTOR_OBS_KEY not in obs or CRITIC_OBS_KEY not in obs:
        raise SrsaError(
            f"env observations must be a dict with {ACTOR_OBS_KEY!r} and {CRITIC_OBS_KEY!r}; "
            f"got {jax.tree.map(lambda x: x.shape, obs)}"
        )
    return EnvSpec(
        actor_obs_size=int(obs[ACTOR_OBS_KEY].shape[-1]),
        critic_obs_size=int(obs[CRITIC_OBS_KEY].shape[-1]),
        action_size=int(env.action_size),
    )


def make_layout(config: ConfigDict, episode_length: int, num_devices: int) -> Layout:
    if config.num_envs % num_devices:
        raise SrsaError(
            f"num_envs={config.num_envs} is not divisible by the {num_devices} local devices; "
            "pick a multiple"
        )
    envs = config.num_envs // num_devices
    horizon = int(config.ppo.horizon)
    length = int(config.ppo.sequence_length or horizon)
    if horizon % length:
        raise SrsaError(
            f"ppo.sequence_length={length} does not divide ppo.horizon={horizon}; pick a divisor"
        )
    chunks = envs * (horizon // length)  # LSTM sequences per device and iteration
    transitions = max(1, config.ppo.minibatch_size // num_devices)
    sequences = max(1, min(chunks, transitions // length))
    if chunks % sequences:
        raise SrsaError(
            f"ppo.minibatch_size={config.ppo.minibatch_size} gives {sequences} sequences of "
            f"{length} steps per device, which does not divide the {chunks} sequences of a "
            "rollout; use a minibatch of (a divisor of num_envs x horizon / sequence_length) "
            "x sequence_length transitions"
        )
    sil_batch = max(1, config.sil.batch_size // num_devices)
    slices = int(config.sil.get("microbatches", 1))
    if slices < 1 or sil_batch % slices:
        raise SrsaError(
            f"sil.microbatches={slices} does not divide the SIL batch of {sil_batch} per device "
            "(sil.batch_size / devices); pick a divisor"
        )
    return Layout(
        num_devices=num_devices,
        envs_per_device=envs,
        horizon=horizon,
        sequence_length=length,
        sequences_per_minibatch=sequences,
        num_minibatches=chunks // sequences,
        ring_length=episode_length + horizon,
        replay_capacity=max(1, config.sil.capacity // num_devices),
        sil_batch=sil_batch,
        sil_slices=slices,
    )
