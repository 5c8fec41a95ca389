"""The compiled pieces of PPO + SIL training for a population of P independent learners.

One iteration is one jitted (pmapped) function: a rollout of every member's envs in one batched
env program, then, vmapped over members, GAE, PPO epochs over minibatches of LSTM sequences and the
SIL update. Members share the config and the compiled program; each has its own parameters,
optimiser states, normaliser, episode ring, replay, RNG, env slice, task, reward mode and SIL
switch, and nothing statistical crosses between them. A solo run is a population of one.
An env that offers a curriculum (its `curriculum`: initial_band, update) gets each member's
start-height band moved after every iteration by that member's own training success.

Leaves of `TrainingState` are [D, P, ...] (D local devices, P members); each device holds
envs_per_device envs of every member, and parameters are kept identical over devices by
averaging gradients and statistics over `DEVICE_AXIS`.
"""

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.base import Env, State
from brax.training.acme import running_statistics
from ml_collections import ConfigDict

from srsa_jax.agents import losses, networks, replay, sil, wrappers
from srsa_jax.agents.networks import ACTOR_OBS_KEY, CRITIC_OBS_KEY, AgentParams, LSTMCarry
from srsa_jax.agents.replay import SILSample
from srsa_jax.agents.trainer_state import (
    MemberInit,
    MemberSettings,
    Rollout,
    TrainingState,
    _RolloutCarry,
    env_spec_of,
    make_layout,
)
from srsa_jax.errors import SrsaError

DEVICE_AXIS = "devices"


def _optimizer(
    learning_rate: float, max_grad_norm: float | None, critic_learning_rate: float | None = None
) -> optax.GradientTransformation:
    """Adam over AgentParams, the critic at its own rate when given; the global-norm clip (over
    actor and critic together) only when max_grad_norm is set."""
    if critic_learning_rate is None:
        adam = optax.adam(learning_rate)
    else:
        adam = optax.multi_transform(
            {"actor": optax.adam(learning_rate), "critic": optax.adam(critic_learning_rate)},
            lambda params: AgentParams(actor="actor", critic="critic"),
        )
    if not max_grad_norm:
        return adam
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), adam)


def _tree_where(flag, new, old):
    return jax.tree.map(lambda a, b: jnp.where(flag, a, b), new, old)


def _stack(trees):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def to_sequences(data: losses.SequenceBatch, carry: LSTMCarry, length: int):
    """Cuts a rollout [T, E] into T/length sequences per env: fields [length, T/length * E].

    carry [T, E, H] is the carry entering each step; a sequence starts from the one of its step.
    """
    t, e = data.obs_state.shape[:2]
    n = t // length

    def cut(x):
        x = x.reshape(n, length, e, *x.shape[2:])
        x = jnp.swapaxes(x, 0, 1)
        return x.reshape(length, n * e, *x.shape[3:])

    starts = jax.tree.map(lambda x: x[::length].reshape(n * e, *x.shape[2:]), carry)
    fields = {f.name: getattr(data, f.name) for f in dataclasses.fields(data)}
    fields = {k: (v if k == "initial_carry" else cut(v)) for k, v in fields.items()}
    return losses.SequenceBatch(**{**fields, "initial_carry": starts})


class Trainer:
    """Init and the pmapped iteration of a population of `members` learners on one env."""

    def __init__(
        self, env: Env, config: ConfigDict, num_devices: int | None = None, members: int = 1
    ):
        self.config = config
        self.raw_env = env
        self.spec = env_spec_of(env)
        self.episode_length = int(
            config.episode_length or wrappers.episode_length_of(env, default=None)
        )
        self.num_devices = num_devices or jax.local_device_count()
        self.members = int(members)
        self.curriculum = getattr(env, "curriculum", None)
        self.layout = make_layout(config, self.episode_length, self.num_devices)
        self.env = wrappers.wrap_for_training(env, self.episode_length, config.reset_mode)
        self.sil_enabled = bool(config.sil.enabled)
        # matmul precision of the rollout and the updates; parameters and losses stay f32
        self.compute_dtype = networks.compute_dtype_of(
            config.network.get("compute_dtype", "float32")
        )
        ppo = config.ppo
        self.ppo_optimizer = _optimizer(
            ppo.learning_rate, ppo.max_grad_norm, ppo.critic_learning_rate
        )
        self.sil_optimizer = _optimizer(config.sil.learning_rate, ppo.max_grad_norm)
        self.iteration = jax.pmap(self._iteration, axis_name=DEVICE_AXIS, donate_argnums=0)
        self._reset_envs = jax.pmap(self._device_env_reset, axis_name=DEVICE_AXIS)
        self._init_device = jax.pmap(
            self._device_init, axis_name=DEVICE_AXIS, in_axes=(None, None, 0, 0, None)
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

    def _flat_envs(self, tree):
        """[P, E, ...] -> [P * E, ...] (the env program is one batch over every member)."""
        return jax.tree.map(lambda x: x.reshape(x.shape[0] * x.shape[1], *x.shape[2:]), tree)

    def _member_envs(self, tree):
        p = self.members
        return jax.tree.map(lambda x: x.reshape(p, x.shape[0] // p, *x.shape[1:]), tree)

    def _device_env_reset(self, env_keys, task_index, band=None):
        """env_keys [P, E, 2], task_index [P], band [P, 2] (None: the curriculum's initial
        band) -> env state, carry, episode_start, all [P, E]."""
        e = self.layout.envs_per_device
        tasks = jnp.repeat(task_index.astype(jnp.int32), e)
        slot_band = None
        if self.curriculum is not None:
            if band is None:
                band = jnp.tile(jnp.asarray(self.curriculum.initial_band), (self.members, 1))
            slot_band = jnp.repeat(band.astype(jnp.float32), e, axis=0)
        flat = self.env.reset(self._flat_envs(env_keys), tasks, slot_band)
        env_state = self._member_envs(flat)
        carry = networks.init_policy_carry(self.members * e, self.config.network.lstm_size)
        carry = self._member_envs(carry)
        return env_state, carry, jnp.ones((self.members, e), bool)

    def _device_init(self, params, normalizer, env_keys, rng, settings):
        env_state, carry, episode_start = self._device_env_reset(env_keys, settings.task_index)

        def member(params):
            ring, buffer, sil_opt = None, None, None
            if self.sil_enabled:
                example = self._sil_example()
                ring = sil.ring_init(self.layout.ring_length, example)
                one = jax.tree.map(lambda x: x[0], example)
                buffer = replay.replay_init(self.layout.replay_capacity, one)
                sil_opt = self.sil_optimizer.init(params)
            return self.ppo_optimizer.init(params), sil_opt, ring, buffer

        ppo_opt, sil_opt, ring, buffer = jax.vmap(member)(params)
        return TrainingState(
            params=params,
            ppo_opt_state=ppo_opt,
            sil_opt_state=sil_opt,
            normalizer=normalizer,
            env_state=env_state,
            carry=carry,
            episode_start=episode_start,
            ring=ring,
            replay=buffer,
            rng=rng,
            iteration=jnp.zeros((self.members,), jnp.int32),
            settings=settings,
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

    def init_population(self, members: Sequence[MemberInit]) -> TrainingState:
        """A fresh state; member m's keys come from its own seed only (named splits), so a
        member starts as the same seed would alone."""
        if len(members) != self.members:
            raise SrsaError(f"{len(members)} member inits for a {self.members}-member trainer")
        params, norms, env_keys, loop_keys = [], [], [], []
        for m in members:
            key_params, key_envs, key_loop = jax.random.split(jax.random.PRNGKey(m.seed), 3)
            params.append(m.params if m.params is not None else self.init_params(key_params))
            norms.append(m.normalizer if m.normalizer is not None else self.init_normalizer())
            env_keys.append(self.env_keys(key_envs))
            loop_keys.append(jnp.broadcast_to(key_loop, (self.num_devices, *key_loop.shape)))
        settings = MemberSettings(
            task_index=jnp.asarray([m.task_index for m in members], jnp.int32),
            sparse_reward=jnp.asarray([m.sparse_reward for m in members], bool),
            sil=jnp.asarray([m.sil for m in members], bool),
        )
        return self._init_device(
            _stack(params),
            _stack(norms),
            jnp.stack(env_keys, axis=1),
            jnp.stack(loop_keys, axis=1),
            settings,
        )

    def init_state(
        self, seed: int, params: AgentParams | None = None, normalizer=None
    ) -> TrainingState:
        """A one-member state from one seed; params/normalizer override the init (fine-tuning)."""
        return self.init_population([MemberInit(seed, 0, params, normalizer)])

    def reseed_envs(self, state: TrainingState, seeds: Sequence[int], iteration: int, band=None):
        """Fresh env reset and LSTM carries (resume without a saved env state); the episode ring
        is emptied because its unfinished episodes can no longer end. band [D, P, 2]: each
        member's curriculum band (None: the one in state.env_state)."""
        keys = [
            self.env_keys(jax.random.fold_in(jax.random.PRNGKey(s), 1_000_003 + iteration))
            for s in seeds
        ]
        if self.curriculum is None:
            band = None
        elif band is None:
            band = wrappers.member_bands(state.env_state)
        env_state, carry, episode_start = self._reset_envs(
            jnp.stack(keys, axis=1), state.settings.task_index, band
        )
        ring = state.ring
        if ring is not None:
            ring = ring.replace(valid=jnp.zeros_like(ring.valid))
        return state.replace(
            env_state=env_state, carry=carry, episode_start=episode_start, ring=ring
        )

    # ----- one iteration (per device, inside pmap) -----

    def _act(self, params, normalizer, carry, episode_start, obs, key):
        """One member's policy step on its E envs -> (next carry, carry in, action, log prob)."""
        actor_norm = networks.sub_normalizer(normalizer, ACTOR_OBS_KEY)
        carry_in = networks.reset_carry(carry, episode_start)
        no_reset = jnp.zeros_like(episode_start)
        next_carry, mean, log_std = networks.actor_step(
            params.actor, actor_norm, carry_in, obs[ACTOR_OBS_KEY], no_reset, self.compute_dtype
        )
        action = mean + jnp.exp(log_std) * self._slot_normal(key, mean.shape)
        log_prob = losses.gaussian_log_prob(action, mean, log_std)
        return next_carry, carry_in, action, log_prob

    def _rollout(self, state: TrainingState, keys: jax.Array):
        """The horizon's env and actor steps in a scan; the critic runs after it, once over all
        steps of the observations and of the ones reached (before auto-reset)."""
        success_key = self.config.success_key
        act = jax.vmap(self._act)
        values_of = jax.vmap(
            lambda p, n, o: networks.critic_value(
                p.critic, networks.sub_normalizer(n, CRITIC_OBS_KEY), o, self.compute_dtype
            )
        )
        sparse = state.settings.sparse_reward[:, None]

        def step(c: _RolloutCarry, _):
            split = jax.vmap(jax.random.split)(c.key)
            key, key_noise = split[:, 0], split[:, 1]
            obs = c.env_state.obs
            next_carry, carry_in, action, log_prob = act(
                state.params, state.normalizer, c.carry, c.episode_start, obs, key_noise
            )
            before = c.env_state.metrics[success_key] * (1.0 - c.episode_start)
            flat = self.env.step(
                self._flat_envs(c.env_state), self._flat_envs(jnp.clip(action, -1.0, 1.0))
            )
            next_env = self._member_envs(flat)
            done = next_env.done.astype(jnp.float32)
            truncation = next_env.info["truncation"].astype(jnp.float32)
            success = next_env.metrics[success_key].astype(jnp.float32)
            latched_now = jnp.maximum(success - before, 0.0)
            reward = jnp.where(sparse, latched_now, next_env.reward.astype(jnp.float32))
            record = Rollout(
                obs_state=obs[ACTOR_OBS_KEY],
                obs_priv=obs[CRITIC_OBS_KEY],
                episode_start=c.episode_start,
                carry=carry_in,
                actions=action,
                log_probs=log_prob,
                values=None,  # filled after the scan
                next_values=None,
                rewards=reward,
                terminations=done * (1.0 - truncation),
                dones=done,
                success=success,
                episode_return=next_env.info["episode_return"],
            )
            final_priv = next_env.info["final_obs"][CRITIC_OBS_KEY]
            return _RolloutCarry(next_env, next_carry, done.astype(bool), key), (record, final_priv)

        init = _RolloutCarry(state.env_state, state.carry, state.episode_start, keys)
        final, outputs = jax.lax.scan(step, init, None, length=self.layout.horizon)
        # [T, P, E, ...] -> [P, T, E, ...]: the learning half is vmapped over members
        rollout, final_priv = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), outputs)
        rollout = rollout.replace(
            values=values_of(state.params, state.normalizer, rollout.obs_priv),
            next_values=values_of(state.params, state.normalizer, final_priv),
        )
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
            compute_dtype=self.compute_dtype,
            lstm_unroll=int(self.config.network.get("lstm_unroll", 1)),
        )
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        sequences = data.obs_state.shape[1]

        def minibatch(carry, batch):
            params, opt_state = carry
            (_, metrics), grads = grad_fn(params, normalizer, batch)
            grads = jax.lax.pmean(grads, DEVICE_AXIS)
            updates, opt_state = self.ppo_optimizer.update(grads, opt_state, params)
            metrics["grad_norm"] = optax.tree.norm(grads)
            return (optax.apply_updates(params, updates), opt_state), metrics

        def epoch(carry, key_epoch):
            # one shuffle of the whole rollout an epoch; the scan takes the minibatches as slices
            perm = jax.random.permutation(key_epoch, sequences)
            count, size = layout.num_minibatches, layout.sequences_per_minibatch

            def split_time_major(x):  # [length, N, ...] -> [count, length, size, ...]
                x = x[:, perm].reshape(x.shape[0], count, size, *x.shape[2:])
                return jnp.swapaxes(x, 0, 1)

            fields = {
                f.name: (
                    jax.tree.map(
                        lambda x: x[perm].reshape(count, size, *x.shape[1:]), data.initial_carry
                    )
                    if f.name == "initial_carry"
                    else split_time_major(getattr(data, f.name))
                )
                for f in dataclasses.fields(data)
            }
            return jax.lax.scan(minibatch, carry, losses.SequenceBatch(**fields))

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
        loss_fn = functools.partial(
            sil.sil_loss, value_coef=cfg.value_coef, compute_dtype=self.compute_dtype
        )
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        critic_norm = networks.sub_normalizer(state.normalizer, CRITIC_OBS_KEY)

        # priorities from the critic entering the SIL phase, once for all of its updates
        values = networks.critic_value(
            params.critic, critic_norm, buffer.data.obs_priv, self.compute_dtype
        )
        priorities = replay.sil_priorities(buffer.data.ret, values, buffer.valid, cfg.alpha)
        keys = jax.random.split(key_updates, cfg.num_updates)
        indices, any_positive = jax.vmap(
            lambda k: replay.sample_proportional(k, priorities, self.layout.sil_batch)
        )(keys)
        any_positive = jax.lax.pmin(any_positive[0].astype(jnp.int32), DEVICE_AXIS) > 0
        active = any_positive & state.settings.sil

        slices = self.layout.sil_slices

        def gradient(params, batch):
            """The batch's mean SIL gradient, over `slices` equal slices of it at a time."""

            def of(part):
                (_, metrics), grads = grad_fn(
                    params, state.normalizer, part, jnp.ones_like(part.ret)
                )
                return grads, metrics

            if slices == 1:
                return of(batch)

            def add(total, part):
                grads, metrics = of(part)
                return jax.tree.map(jnp.add, total, grads), metrics

            parts = jax.tree.map(lambda x: x.reshape(slices, -1, *x.shape[1:]), batch)
            zeros = jax.tree.map(jnp.zeros_like, params)
            total, metrics = jax.lax.scan(add, zeros, parts)
            return jax.tree.map(lambda g: g / slices, total), jax.tree.map(jnp.mean, metrics)

        def update(carry, batch):
            params, opt_state = carry
            grads, metrics = gradient(params, batch)
            grads = jax.tree.map(lambda g: g * cfg.loss_weight, grads)
            grads = jax.lax.pmean(grads, DEVICE_AXIS)
            updates, new_opt = self.sil_optimizer.update(grads, opt_state, params)
            new_params = optax.apply_updates(params, updates)
            params = _tree_where(active, new_params, params)
            opt_state = _tree_where(active, new_opt, opt_state)
            metrics["sil_active"] = active.astype(jnp.float32)
            return (params, opt_state), metrics

        # all updates' batches gathered at once ([updates, batch, ...]); the scan slices them
        batches = replay.gather(buffer, indices)
        (params, opt_state), metrics = jax.lax.scan(update, (params, state.sil_opt_state), batches)
        metrics = jax.tree.map(jnp.mean, metrics)
        metrics["sil_added"] = jax.lax.psum(added, DEVICE_AXIS).astype(jnp.float32)
        metrics["sil_replay_size"] = jax.lax.psum(jnp.sum(buffer.valid), DEVICE_AXIS).astype(
            jnp.float32
        )
        return ring, buffer, params, opt_state, metrics

    def _ppo_data(self, state: TrainingState, rollout: Rollout):
        """One member's normaliser updated by its rollout, and the rollout's PPO sequences with
        GAE advantages and returns -> (normaliser, SequenceBatch)."""
        ppo = self.config.ppo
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
            initial_carry=None,
            actions=rollout.actions,
            old_log_probs=rollout.log_probs,
            old_values=rollout.values,
            advantages=advantages,
            returns=returns,
        )
        return normalizer, to_sequences(data, rollout.carry, self.layout.sequence_length)

    def learn_keys(self, key: jax.Array):
        """(PPO key, SIL key) of one member's learning half; distinct on every device, since
        minibatch shuffles and SIL samples are per device shard."""
        key_ppo, key_sil = jax.random.split(key)
        device = jax.lax.axis_index(DEVICE_AXIS)
        return jax.random.fold_in(key_ppo, device), jax.random.fold_in(key_sil, device)

    def _learn(self, state: TrainingState, rollout: Rollout, key: jax.Array):
        """One member's update from its rollout (inside vmap over members): normaliser, GAE,
        PPO epochs, SIL. Returns (state with new learning parts, metrics)."""
        key_ppo, key_sil = self.learn_keys(key)
        normalizer, data = self._ppo_data(state, rollout)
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
        learned = state.replace(
            params=params,
            ppo_opt_state=ppo_opt,
            sil_opt_state=sil_opt,
            normalizer=normalizer,
            ring=ring,
            replay=buffer,
            iteration=state.iteration + 1,
        )
        return learned, metrics

    @staticmethod
    def iteration_keys(rng: jax.Array):
        """Each member's (rollout, learning, next iteration) keys from its rng [P, 2]."""
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(rng)
        return keys[:, 0], keys[:, 1], keys[:, 2]

    def _iteration(self, state: TrainingState) -> tuple[TrainingState, dict]:
        key_rollout, key_learn, key_next = self.iteration_keys(state.rng)
        final, rollout = self._rollout(state, key_rollout)
        learned, metrics = jax.vmap(self._learn)(state, rollout, key_learn)
        env_state = final.env_state
        if self.curriculum is not None:
            env_state, metrics["curriculum_low"] = self._advance_curriculum(env_state, metrics)
        new_state = learned.replace(
            env_state=env_state,
            carry=final.carry,
            episode_start=final.episode_start,
            rng=key_next,
        )
        return new_state, metrics

    def _advance_curriculum(self, env_state: State, metrics: dict):
        """Each member's band [P, E, 2] moved by its own training success of this iteration
        (unchanged where none of its episodes ended); -> (env state, band lows [P])."""
        band = env_state.info[wrappers.CURRICULUM_KEY]
        own = band[:, 0]
        episodes = metrics["episodes"]
        moved = self.curriculum.update(own, metrics["successes"] / jnp.maximum(episodes, 1.0))
        own = jnp.where((episodes > 0)[:, None], moved, own).astype(band.dtype)
        info = dict(env_state.info)
        info[wrappers.CURRICULUM_KEY] = jnp.broadcast_to(own[:, None], band.shape)
        return env_state.replace(info=info), own[:, 0]

    # ----- host-side helpers -----

    def evaluator(self, episodes: int):
        """A compiled deterministic evaluator of one policy on the raw env (cached)."""
        from srsa_jax.agents import evaluate as evaluation

        cache = self.__dict__.setdefault("_evaluators", {})
        if episodes not in cache:
            cache[episodes] = evaluation.make_evaluator(
                self.raw_env, episodes, self.episode_length, self.config.success_key
            )
        return cache[episodes]


def member(tree, index: int = 0):
    """Member `index` of device 0 (host numpy) of a [D, P, ...] tree."""
    return jax.tree.map(lambda x: np.asarray(x[0, index]), jax.device_get(tree))
