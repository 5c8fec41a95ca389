"""Recurrent PPO + self-imitation learning on any brax Env with dict obs (seed Algorithm 1).

One training iteration is one jitted (pmapped) function: rollout (lax.scan over the horizon), GAE,
PPO epochs over minibatches of whole env sequences (lax.scan), then the SIL update. It runs
data-parallel over all local devices: envs, LSTM carries, episode rings and replays are split over
the device axis `DEVICE_AXIS`; parameters and optimiser states are replicated and kept identical
by averaging gradients (and normaliser statistics) over that axis. The host loop (`train`) does
evaluation, logging and checkpoints.

The env is unbatched; the learner wraps it (wrappers.wrap_for_training). Env observations are a
dict with "state" (actor) and "privileged_state" (critic); `metrics[config.success_key]` is the
(latched) success flag.
"""

import dataclasses
import functools
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from brax.training.acme import running_statistics
from flax import struct
from ml_collections import ConfigDict

from srsa_jax.agents import losses, networks, replay, sil, wrappers
from srsa_jax.agents.config import default_config
from srsa_jax.agents.networks import ACTOR_OBS_KEY, CRITIC_OBS_KEY, AgentParams, LSTMCarry
from srsa_jax.agents.replay import ReplayBuffer, SILSample
from srsa_jax.agents.sil import EpisodeRing
from srsa_jax.errors import SrsaError
from srsa_jax.progress import format_duration

DEVICE_AXIS = "devices"

__all__ = ["default_config", "TrainingState", "Trainer", "TrainSummary", "make_trainer", "train"]


@struct.dataclass
class TrainingState:
    """Everything one iteration reads and writes. Every leaf has a leading device axis."""

    params: AgentParams
    ppo_opt_state: Any
    sil_opt_state: Any  # None when SIL is off
    normalizer: running_statistics.RunningStatisticsState
    env_state: State  # [E] envs of this device
    carry: LSTMCarry  # [E, H] actor carry entering the next step (reset not yet applied)
    episode_start: jax.Array  # [E] the next step starts an episode
    ring: EpisodeRing | None
    replay: ReplayBuffer | None
    rng: jax.Array  # [2] this device's key
    iteration: jax.Array  # int32, iterations done


@struct.dataclass
class Rollout:
    """One horizon of experience, time-major [T, E, ...]."""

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
    env_state: State
    carry: LSTMCarry
    episode_start: jax.Array
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    actor_obs_size: int
    critic_obs_size: int
    action_size: int


@dataclasses.dataclass(frozen=True)
class Layout:
    """Per-device sizes derived from the config and the device count."""

    num_devices: int
    envs_per_device: int
    horizon: int
    sequences_per_minibatch: int
    num_minibatches: int
    ring_length: int
    replay_capacity: int
    sil_batch: int

    @property
    def env_steps_per_iteration(self) -> int:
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
    transitions = max(1, config.ppo.minibatch_size // num_devices)
    sequences = max(1, min(envs, transitions // horizon))
    if envs % sequences:
        raise SrsaError(
            f"ppo.minibatch_size={config.ppo.minibatch_size} gives {sequences} sequences of "
            f"horizon {horizon} per device, which does not divide the {envs} envs per device; "
            "use a minibatch size of (a divisor of the env count) x horizon"
        )
    return Layout(
        num_devices=num_devices,
        envs_per_device=envs,
        horizon=horizon,
        sequences_per_minibatch=sequences,
        num_minibatches=envs // sequences,
        ring_length=episode_length + horizon,
        replay_capacity=max(1, config.sil.capacity // num_devices),
        sil_batch=max(1, config.sil.batch_size // num_devices),
    )


def _optimizer(learning_rate: float, max_grad_norm: float) -> optax.GradientTransformation:
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(learning_rate))


def _tree_where(flag, new, old):
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, old)


class Trainer:
    """The compiled pieces of one training run: init and the pmapped iteration."""

    def __init__(self, env: Env, config: ConfigDict, num_devices: int | None = None):
        self.config = config
        self.raw_env = env
        self.spec = env_spec_of(env)
        self.episode_length = int(
            config.episode_length or wrappers.episode_length_of(env, default=None)
        )
        self.num_devices = num_devices or jax.local_device_count()
        self.layout = make_layout(config, self.episode_length, self.num_devices)
        self.env = wrappers.wrap_for_training(env, self.episode_length, config.reset_mode)
        self.sil_enabled = bool(config.sil.enabled)
        ppo = config.ppo
        self.ppo_optimizer = _optimizer(ppo.learning_rate, ppo.max_grad_norm)
        self.sil_optimizer = _optimizer(config.sil.learning_rate, ppo.max_grad_norm)
        self.iteration = jax.pmap(self._iteration, axis_name=DEVICE_AXIS)
        self._reset_envs = jax.pmap(self._device_env_reset, axis_name=DEVICE_AXIS)
        self._init_device = jax.pmap(
            self._device_init, axis_name=DEVICE_AXIS, in_axes=(None, None, 0, 0)
        )

    # ----- initialisation -----

    def init_params(self, key: jax.Array) -> AgentParams:
        net = self.config.network
        return networks.init_agent_params(
            key,
            self.spec.actor_obs_size,
            self.spec.critic_obs_size,
            self.spec.action_size,
            lstm_size=net.lstm_size,
            actor_hidden_sizes=tuple(net.actor_hidden_sizes),
            critic_hidden_sizes=tuple(net.critic_hidden_sizes),
        )

    def init_normalizer(self):
        return networks.init_normalizer(self.spec.actor_obs_size, self.spec.critic_obs_size)

    def _device_env_reset(self, env_keys):
        env_state = self.env.reset(env_keys)
        carry = networks.init_policy_carry(
            self.layout.envs_per_device, self.config.network.lstm_size
        )
        return env_state, carry, jnp.ones((self.layout.envs_per_device,), bool)

    def _device_init(self, params, normalizer, env_keys, rng):
        env_state, carry, episode_start = self._device_env_reset(env_keys)
        ring, buffer, sil_opt = None, None, None
        if self.sil_enabled:
            example = self._sil_example()
            ring = sil.ring_init(self.layout.ring_length, example)
            one = jax.tree.map(lambda x: x[0], example)
            buffer = replay.replay_init(self.layout.replay_capacity, one)
            sil_opt = self.sil_optimizer.init(params)
        return TrainingState(
            params=params,
            ppo_opt_state=self.ppo_optimizer.init(params),
            sil_opt_state=sil_opt,
            normalizer=normalizer,
            env_state=env_state,
            carry=carry,
            episode_start=episode_start,
            ring=ring,
            replay=buffer,
            rng=rng,
            iteration=jnp.zeros((), jnp.int32),
        )

    def _sil_example(self) -> SILSample:
        e, s = self.layout.envs_per_device, self.spec
        h = self.config.network.lstm_size
        return SILSample(
            obs_state=jnp.zeros((e, s.actor_obs_size)),
            carry=networks.init_policy_carry(e, h),
            obs_priv=jnp.zeros((e, s.critic_obs_size)),
            action=jnp.zeros((e, s.action_size)),
            ret=jnp.zeros((e,)),
        )

    def device_keys(self, key: jax.Array) -> jax.Array:
        """[num_devices, 2]: the same loop key on every device. Randomness that must differ per
        env is drawn per global env slot, so the result does not depend on the device count."""
        return jnp.broadcast_to(key, (self.num_devices, *key.shape))

    def env_keys(self, key: jax.Array) -> jax.Array:
        """[num_devices, envs_per_device, 2]: env slot i of this process gets split(key, N)[i]
        of all N envs over every process (one process: N = num_envs)."""
        per_process = self.num_devices * self.layout.envs_per_device
        keys = jax.random.split(key, jax.process_count() * per_process)
        mine = keys.reshape(jax.process_count(), per_process, -1)[jax.process_index()]
        return mine.reshape(self.num_devices, self.layout.envs_per_device, -1)

    def _slot_normal(self, key: jax.Array, shape) -> jax.Array:
        """normal(shape) with row i drawn from fold_in(key, global env slot of row i)."""
        local = shape[0]
        # under a multi-process pmap axis_index already counts the devices of every process
        slots = jax.lax.axis_index(DEVICE_AXIS) * local + jnp.arange(local)
        return jax.vmap(lambda s: jax.random.normal(jax.random.fold_in(key, s), shape[1:]))(slots)

    def init_state(
        self, seed: int, params: AgentParams | None = None, normalizer=None
    ) -> TrainingState:
        """A fresh state from one seed (named splits); params/normalizer override the init
        (fine-tuning from a checkpoint)."""
        root = jax.random.PRNGKey(seed)
        key_params, key_envs, key_loop = jax.random.split(root, 3)
        params = params if params is not None else self.init_params(key_params)
        normalizer = normalizer if normalizer is not None else self.init_normalizer()
        return self._init_device(
            params, normalizer, self.env_keys(key_envs), self.device_keys(key_loop)
        )

    def reseed_envs(self, state: TrainingState, seed: int, iteration: int) -> TrainingState:
        """Fresh env reset and LSTM carries (resume without a saved env state); the episode ring
        is emptied because its unfinished episodes can no longer end."""
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 1_000_003 + iteration)
        env_state, carry, episode_start = self._reset_envs(self.env_keys(key))
        ring = state.ring
        if ring is not None:
            ring = ring.replace(valid=jnp.zeros_like(ring.valid))
        return state.replace(
            env_state=env_state, carry=carry, episode_start=episode_start, ring=ring
        )

    # ----- one iteration (per device, inside pmap) -----

    def _rollout(self, state: TrainingState, key: jax.Array):
        actor_norm = networks.sub_normalizer(state.normalizer, ACTOR_OBS_KEY)
        critic_norm = networks.sub_normalizer(state.normalizer, CRITIC_OBS_KEY)
        params = state.params
        success_key = self.config.success_key

        def step(c: _RolloutCarry, _):
            key, key_noise = jax.random.split(c.key)
            obs = c.env_state.obs
            carry_in = networks.reset_carry(c.carry, c.episode_start)
            no_reset = jnp.zeros_like(c.episode_start)
            next_carry, mean, log_std = networks.actor_step(
                params.actor, actor_norm, carry_in, obs[ACTOR_OBS_KEY], no_reset
            )
            action = mean + jnp.exp(log_std) * self._slot_normal(key_noise, mean.shape)
            log_prob = losses.gaussian_log_prob(action, mean, log_std)
            value = networks.critic_value(params.critic, critic_norm, obs[CRITIC_OBS_KEY])
            next_env = self.env.step(c.env_state, jnp.clip(action, -1.0, 1.0))
            final_obs = next_env.info["final_obs"]
            next_value = networks.critic_value(
                params.critic, critic_norm, final_obs[CRITIC_OBS_KEY]
            )
            done = next_env.done.astype(jnp.float32)
            truncation = next_env.info["truncation"].astype(jnp.float32)
            record = Rollout(
                obs_state=obs[ACTOR_OBS_KEY],
                obs_priv=obs[CRITIC_OBS_KEY],
                episode_start=c.episode_start,
                carry=carry_in,
                actions=action,
                log_probs=log_prob,
                values=value,
                next_values=next_value,
                rewards=next_env.reward.astype(jnp.float32),
                terminations=done * (1.0 - truncation),
                dones=done,
                success=next_env.metrics[success_key].astype(jnp.float32),
                episode_return=next_env.info["episode_return"],
            )
            return _RolloutCarry(next_env, next_carry, done.astype(bool), key), record

        init = _RolloutCarry(state.env_state, state.carry, state.episode_start, key)
        final, rollout = jax.lax.scan(step, init, None, length=self.layout.horizon)
        return final, rollout

    def _ppo_update(self, params, opt_state, normalizer, data: losses.SequenceBatch, key):
        ppo = self.config.ppo
        layout = self.layout
        loss_fn = functools.partial(
            losses.ppo_loss,
            clip_eps=ppo.clip_eps,
            critic_coef=ppo.critic_coef,
            entropy_coef=ppo.entropy_coef,
            bounds_loss_coef=ppo.bounds_loss_coef,
            clip_value=bool(ppo.clip_value),
            normalize_advantage=bool(ppo.normalize_advantages),
            axis_name=DEVICE_AXIS,
        )
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

        def take(indices):
            return losses.SequenceBatch(
                obs_state=data.obs_state[:, indices],
                obs_priv=data.obs_priv[:, indices],
                episode_start=data.episode_start[:, indices],
                initial_carry=jax.tree.map(lambda x: x[indices], data.initial_carry),
                actions=data.actions[:, indices],
                old_log_probs=data.old_log_probs[:, indices],
                old_values=data.old_values[:, indices],
                advantages=data.advantages[:, indices],
                returns=data.returns[:, indices],
            )

        def minibatch(carry, indices):
            params, opt_state = carry
            (_, metrics), grads = grad_fn(params, normalizer, take(indices))
            grads = jax.lax.pmean(grads, DEVICE_AXIS)
            updates, opt_state = self.ppo_optimizer.update(grads, opt_state, params)
            metrics["grad_norm"] = optax.tree.norm(grads)
            return (optax.apply_updates(params, updates), opt_state), metrics

        def epoch(carry, key_epoch):
            perm = jax.random.permutation(key_epoch, layout.envs_per_device)
            perm = perm.reshape(layout.num_minibatches, layout.sequences_per_minibatch)
            return jax.lax.scan(minibatch, carry, perm)

        keys = jax.random.split(key, ppo.num_epochs)
        (params, opt_state), metrics = jax.lax.scan(epoch, (params, opt_state), keys)
        return params, opt_state, jax.tree.map(jnp.mean, metrics)

    def _sil_update(self, state: TrainingState, params, rollout: Rollout, key):
        cfg = self.config.sil
        key_flush, key_updates = jax.random.split(key)
        steps = SILSample(
            obs_state=rollout.obs_state,
            carry=rollout.carry,
            obs_priv=rollout.obs_priv,
            action=rollout.actions,
            ret=rollout.rewards,
        )
        ring = sil.ring_write(state.ring, steps, rollout.dones)
        buffer, added = sil.flush_completed(
            ring, state.replay, self.config.ppo.gamma, self.layout.horizon, key_flush
        )
        loss_fn = functools.partial(sil.sil_loss, value_coef=cfg.value_coef)
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        critic_norm = networks.sub_normalizer(state.normalizer, CRITIC_OBS_KEY)

        def update(carry, key_sample):
            params, opt_state = carry
            values = networks.critic_value(params.critic, critic_norm, buffer.data.obs_priv)
            priorities = replay.sil_priorities(buffer.data.ret, values, buffer.valid, cfg.alpha)
            indices, any_positive = replay.sample_proportional(
                key_sample, priorities, self.layout.sil_batch
            )
            any_positive = jax.lax.pmin(any_positive.astype(jnp.int32), DEVICE_AXIS) > 0
            batch = replay.gather(buffer, indices)
            weights = jnp.ones_like(batch.ret)
            (_, metrics), grads = grad_fn(params, state.normalizer, batch, weights)
            grads = jax.tree.map(lambda g: g * cfg.loss_weight, grads)
            grads = jax.lax.pmean(grads, DEVICE_AXIS)
            updates, new_opt = self.sil_optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            params = _tree_where(any_positive, new_params, params)
            opt_state = _tree_where(any_positive, new_opt, opt_state)
            metrics["sil_active"] = any_positive.astype(jnp.float32)
            return (params, opt_state), metrics

        keys = jax.random.split(key_updates, cfg.num_updates)
        (params, opt_state), metrics = jax.lax.scan(update, (params, state.sil_opt_state), keys)
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics["sil_added"] = jax.lax.psum(added, DEVICE_AXIS).astype(jnp.float32)
        metrics["sil_replay_size"] = jax.lax.psum(jnp.sum(buffer.valid), DEVICE_AXIS).astype(
            jnp.float32
        )
        return ring, buffer, params, opt_state, metrics

    def _iteration(self, state: TrainingState) -> tuple[TrainingState, dict]:
        ppo = self.config.ppo
        key_rollout, key_ppo, key_sil, key_next = jax.random.split(state.rng, 4)
        # minibatch shuffles and SIL samples are per device shard: distinct keys per device
        device = jax.lax.axis_index(DEVICE_AXIS)
        key_ppo, key_sil = jax.random.fold_in(key_ppo, device), jax.random.fold_in(key_sil, device)
        final, rollout = self._rollout(state, key_rollout)
        normalizer = running_statistics.update(
            state.normalizer,
            {ACTOR_OBS_KEY: rollout.obs_state, CRITIC_OBS_KEY: rollout.obs_priv},
            pmap_axis_name=DEVICE_AXIS,
        )
        advantages, returns = losses.compute_gae(
            rollout.rewards,
            rollout.values,
            rollout.next_values,
            rollout.terminations,
            rollout.dones,
            ppo.gamma,
            ppo.gae_lambda,
        )
        data = losses.SequenceBatch(
            obs_state=rollout.obs_state,
            obs_priv=rollout.obs_priv,
            episode_start=rollout.episode_start.astype(jnp.float32),
            initial_carry=jax.tree.map(lambda x: x[0], rollout.carry),
            actions=rollout.actions,
            old_log_probs=rollout.log_probs,
            old_values=rollout.values,
            advantages=advantages,
            returns=returns,
        )
        params, ppo_opt, metrics = self._ppo_update(
            state.params, state.ppo_opt_state, normalizer, data, key_ppo
        )
        ring, buffer, sil_opt = state.ring, state.replay, state.sil_opt_state
        if self.sil_enabled:
            ring, buffer, params, sil_opt, sil_metrics = self._sil_update(
                state.replace(normalizer=normalizer), params, rollout, key_sil
            )
            metrics.update(sil_metrics)
        metrics = jax.tree.map(lambda x: jax.lax.pmean(x, DEVICE_AXIS), metrics)

        def total(x):
            return jax.lax.psum(jnp.sum(x), DEVICE_AXIS)

        metrics["episodes"] = total(rollout.dones)
        metrics["successes"] = total(rollout.dones * rollout.success)
        metrics["return_sum"] = total(rollout.dones * rollout.episode_return)
        metrics["reward_mean"] = jax.lax.pmean(jnp.mean(rollout.rewards), DEVICE_AXIS)
        metrics["value_mean"] = jax.lax.pmean(jnp.mean(rollout.values), DEVICE_AXIS)
        new_state = TrainingState(
            params=params,
            ppo_opt_state=ppo_opt,
            sil_opt_state=sil_opt,
            normalizer=normalizer,
            env_state=final.env_state,
            carry=final.carry,
            episode_start=final.episode_start,
            ring=ring,
            replay=buffer,
            rng=key_next,
            iteration=state.iteration + 1,
        )
        return new_state, metrics

    # ----- host-side helpers -----

    def evaluator(self, episodes: int):
        """A compiled deterministic evaluator on the raw env (cached per episode count)."""
        from srsa_jax.agents import evaluate as evaluation

        cache = self.__dict__.setdefault("_evaluators", {})
        if episodes not in cache:
            cache[episodes] = evaluation.make_evaluator(
                self.raw_env, episodes, self.episode_length, self.config.success_key
            )
        return cache[episodes]


def make_trainer(env: Env, config: ConfigDict | None = None, num_devices: int | None = None):
    return Trainer(env, config or default_config(), num_devices)


def unreplicate(tree):
    """Device 0's copy of replicated leaves (host numpy)."""
    return jax.tree.map(lambda x: np.asarray(x[0]), tree)


# ----- the host loop -----


@dataclasses.dataclass
class TrainSummary:
    out_dir: str
    iterations: int
    env_steps: int
    wall_time_s: float
    env_steps_per_s: float  # over the whole wall time: compile, evaluations and saves included
    # over the log windows after the first (its compile excluded), their evaluations and saves
    # excluded as in the rates the log lines print; None when there was only one window
    steady_env_steps_per_s: float | None
    train_success_rate: float  # stochastic policy, episodes ended in the last iteration(s)
    eval_success_rate: float | None  # deterministic, last evaluation
    best_success_rate: float | None
    best_checkpoint: str | None
    latest_checkpoint: str | None
    history: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def train(
    env: Env,
    config: ConfigDict | None = None,
    out_dir: str | Path = "runs/train",
    init_path: str | Path | None = None,
    resume: bool = False,
    extra_meta: dict | None = None,
    print_fn=print,
    trainer: Trainer | None = None,
) -> TrainSummary:
    """Trains on `env` (unbatched brax Env) and writes checkpoints, logs and a summary to out_dir.

    init_path: start from a saved policy's actor, critic and normaliser (fine-tuning).
    resume: continue the run in out_dir from its latest checkpoint.
    extra_meta: JSON-able facts stored beside each checkpoint (e.g. task id, env config).
    trainer: a Trainer built for the same env and config, to reuse its compiled iteration.
    """
    from srsa_jax.agents import checkpoint as ckpt

    config = config or default_config()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trainer = trainer or Trainer(env, config)
    layout = trainer.layout
    meta_base = {
        "actor_obs_size": trainer.spec.actor_obs_size,
        "critic_obs_size": trainer.spec.critic_obs_size,
        "action_size": trainer.spec.action_size,
        "episode_length": trainer.episode_length,
        "config": config.to_dict(),
        **(extra_meta or {}),
    }
    store = ckpt.CheckpointStore(
        out,
        keep=config.checkpoint.keep,
        save_env_state=bool(config.checkpoint.save_env_state),
        save_replay=bool(config.checkpoint.save_replay),
    )
    history: list[dict] = []
    if resume and store.latest_step() is not None:
        state, history, _ = store.restore_training(trainer, config.seed)
        print_fn(f"resumed from iteration {int(state.iteration[0])} in {store.directory}")
    else:
        if resume:
            print_fn(f"nothing to resume in {out}; starting fresh")
        params = normalizer = None
        if init_path is not None:
            bundle = ckpt.load_agent_bundle(init_path)
            fresh = trainer.init_params(jax.random.PRNGKey(0))
            ckpt.check_shapes(fresh, bundle.params, "policy from --init")
            ckpt.check_shapes(
                trainer.init_normalizer(), bundle.normalizer, "normaliser from --init"
            )
            params, normalizer = bundle.params, bundle.normalizer
            print_fn(f"initialised actor, critic and normaliser from {init_path}")
        state = trainer.init_state(config.seed, params, normalizer)
    from srsa_jax.io import atomic_write_json

    atomic_write_json(out / "config.json", meta_base)

    evaluator = trainer.evaluator(config.eval.episodes)
    writer = _tensorboard(out / "tb")
    num_iterations = max(1, math.ceil(config.total_env_steps / layout.env_steps_per_iteration))
    start_iteration = int(np.asarray(state.iteration)[0])
    steps_per_iteration = layout.env_steps_per_iteration
    print_fn(
        f"training {num_iterations} iterations x {steps_per_iteration} env steps on "
        f"{layout.num_devices} {jax.default_backend()} device(s), "
        f"{config.num_envs} envs, SIL {'on' if trainer.sil_enabled else 'off'}"
    )
    eval_success = None
    t_start = time.time()
    t_window, steps_window, first_window = t_start, 0, True
    steady_steps, steady_s = 0, 0.0  # the windows after the first, as their log lines measure
    episode_keys = ("episodes", "successes", "return_sum")
    recent = None  # episode counts summed on device since the last log line
    last_train_success = float("nan")
    for iteration in range(start_iteration, num_iterations):
        state, metrics = trainer.iteration(state)
        counts = {k: metrics[k] for k in episode_keys}
        recent = counts if recent is None else jax.tree.map(jnp.add, recent, counts)
        done = iteration + 1
        steps_window += steps_per_iteration
        out_of_time = bool(config.time_limit_s) and time.time() - t_start >= config.time_limit_s
        is_last = done == num_iterations or out_of_time
        log_now = done % max(1, config.log_interval) == 0 or is_last
        ckpt_now = is_last or (
            config.checkpoint.interval and done % config.checkpoint.interval == 0
        )
        # every checkpoint is evaluated, so "best" always compares deterministic success rates
        eval_now = config.eval.episodes > 0 and (
            ckpt_now or (config.eval.interval and done % config.eval.interval == 0)
        )
        if not (log_now or eval_now or ckpt_now):
            continue
        host = {k: float(v[0]) for k, v in jax.device_get(metrics).items()}
        host.update({k: float(v[0]) for k, v in jax.device_get(recent).items()})
        if "nan_resets" in state.env_state.info:  # envs reset because their state went NaN
            host["nan_resets"] = float(jnp.sum(state.env_state.info["nan_resets"]))
        recent = None
        now = time.time()
        rate = steps_window / max(now - t_window, 1e-9)
        if not first_window:
            steady_steps, steady_s = steady_steps + steps_window, steady_s + now - t_window
        record = {"iteration": done, "env_steps": done * steps_per_iteration, **host}
        if host["episodes"] > 0:
            last_train_success = host["successes"] / host["episodes"]
            record["train_success_rate"] = last_train_success
            record["train_return"] = host["return_sum"] / host["episodes"]
        # The first window's rate holds the compile; it gets its wall time instead.
        record["first_window_s" if first_window else "env_steps_per_s"] = (
            now - t_window if first_window else rate
        )
        if eval_now:
            policy = networks.policy_params_from(
                unreplicate(state.params), unreplicate(state.normalizer)
            )
            result = evaluator(policy, config.seed + 7919 * done)
            eval_success = result.success_rate
            record.update(eval_success_rate=result.success_rate, eval_return=result.mean_return)
        history.append(record)
        if log_now:
            parts = [f"it {done}/{num_iterations}", f"steps {record['env_steps']:,}"]
            # The first window holds the jit compile: its rate would promise hours for minutes.
            if first_window:
                parts.append(f"{now - t_window:.0f} s incl. any compile")
            else:
                parts.append(f"{rate:,.0f} steps/s")
            if "train_success_rate" in record:
                parts.append(f"success {record['train_success_rate']:.2f}")
                parts.append(f"return {record['train_return']:.3f}")
            if eval_now:
                parts.append(f"eval success {eval_success:.2f}")
            if host.get("nan_resets"):
                parts.append(f"NaN resets {host['nan_resets']:.0f}")
            if not first_window:
                left = (num_iterations - done) * steps_per_iteration / max(rate, 1e-9)
                parts.append(f"left {format_duration(left)}")
            print_fn("  ".join(parts))
        for k, v in record.items():
            if k != "iteration" and isinstance(v, float) and math.isfinite(v):
                writer.add_scalar(k, v, record["env_steps"])
        t_window, steps_window, first_window = time.time(), 0, False
        if ckpt_now:
            metrics_for_ckpt = {
                "iteration": done,
                "env_steps": done * steps_per_iteration,
                "success_rate": eval_success,
            }
            store.save(state, done, {**meta_base, "metrics": metrics_for_ckpt}, history)
        if out_of_time:
            print_fn(f"time limit of {config.time_limit_s:.0f} s reached after {done} iterations")
            break
    writer.close()
    wall = time.time() - t_start
    done = int(np.asarray(state.iteration)[0])
    steps_done = (done - start_iteration) * steps_per_iteration
    steady_rate = steady_steps / steady_s if steady_s > 0 else None
    summary = TrainSummary(
        out_dir=str(out),
        iterations=done,
        env_steps=done * steps_per_iteration,
        wall_time_s=wall,
        env_steps_per_s=steps_done / max(wall, 1e-9),
        steady_env_steps_per_s=steady_rate,
        train_success_rate=last_train_success,
        eval_success_rate=eval_success,
        best_success_rate=store.best_success(),
        best_checkpoint=store.best_path(),
        latest_checkpoint=store.latest_path(),
        history=history,
    )
    atomic_write_json(out / "summary.json", summary.to_json())
    (out / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in history))
    _plot_curve(history, out / "learning_curve.png")
    return summary


class _NullWriter:
    def add_scalar(self, *args, **kwargs):
        pass

    def close(self):
        pass


def _tensorboard(path: Path):
    try:
        from tensorboardX import SummaryWriter
    except ImportError:  # optional at run time
        return _NullWriter()
    return SummaryWriter(str(path))


def _plot_curve(history: list[dict], path: Path) -> None:
    if not history:
        return
    try:
        import matplotlib
    except ImportError:  # a bare accelerator image; metrics.jsonl holds the same numbers
        return

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in (
        ("train_success_rate", "train (stochastic)"),
        ("eval_success_rate", "eval (deterministic)"),
    ):
        xs = [r["env_steps"] for r in history if key in r]
        ys = [r[key] for r in history if key in r]
        if xs:
            ax.plot(xs, ys, marker="o" if len(xs) < 30 else None, label=label)
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
