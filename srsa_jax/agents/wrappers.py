"""Training and evaluation wrappers around an unbatched brax Env.

Training: `TaskBatch` -> `TimeLimit` -> `AutoResetFinalObs`, an auto-reset that also keeps
the observation reached before the reset in `info["final_obs"]`, so the learner can bootstrap
truncated episodes from V(final obs). Evaluation: TaskBatch -> TimeLimit, without auto-reset.
`TaskBatch` is brax's VmapWrapper that can also pin each env slot to a task (`reset_task` of
multi-task envs such as the insertion env); auto-resets keep every slot on its task. An env whose
info holds a curriculum band (`CURRICULUM_KEY`) gets each slot's band back at every auto-reset,
so a band the trainer sets holds across episodes; a reset without one is the full task.

`TimeLimit` replaces brax's EpisodeWrapper because that one marks a step as terminal whenever the
env itself said done, which is wrong for envs that enforce their own time limit and report it as
`info["truncation"]` (the insertion env does): here an env's own truncation stays a truncation.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper

CURRICULUM_KEY = "curriculum_band"
# info keys owned by TimeLimit / AutoResetFinalObs: they must survive an auto-reset.
_EPISODE_KEYS = ("steps", "truncation", "episode_return")
_OWN_KEYS = (
    "first_pipeline_state",
    "first_obs",
    "first_info",
    "final_obs",
    "reset_rng",
    "slot_task",
    "nan_resets",
)


def episode_length_of(env: Env, default: int | None = None) -> int:
    """The env's episode length: `episode_length` attribute, or `config.episode_length` /
    `_config.episode_length`, else `default`."""
    for owner in (env, getattr(env, "unwrapped", env)):
        if isinstance(getattr(owner, "episode_length", None), int):
            return owner.episode_length
        for name in ("config", "_config"):
            cfg = getattr(owner, name, None)
            length = getattr(cfg, "episode_length", None) if cfg is not None else None
            if isinstance(length, int):
                return length
    if default is None:
        raise ValueError("cannot tell the env's episode length; set config.episode_length")
    return default


def member_bands(env_state: State) -> jax.Array:
    """[D, P, 2] each population member's curriculum band, from a [D, P, E, ...] env state (a
    member's envs share one band: its first env's)."""
    return env_state.info[CURRICULUM_KEY][:, :, 0]


def _env_info(info: dict) -> dict:
    return {k: v for k, v in info.items() if k not in _EPISODE_KEYS + _OWN_KEYS}


def select(done: jax.Array, reset_tree, stepped_tree):
    """Per leaf, `reset_tree` where done [B] is set, else `stepped_tree`; leaves [B, ...]."""

    def where(reset_leaf, stepped_leaf):
        mask = jnp.reshape(done, done.shape + (1,) * (stepped_leaf.ndim - done.ndim))
        return jnp.where(mask.astype(bool), reset_leaf, stepped_leaf)

    return jax.tree.map(where, reset_tree, stepped_tree)


class TaskBatch(Wrapper):
    """Batched env: reset(keys [B, 2], task_index [B] | None), step over [B]. With a task index
    an env with `reset_task(key, index)` starts each slot's episode on its task; an env without
    one has a single task and ignores it."""

    def reset(self, rng: jax.Array, task_index: jax.Array | None = None, band=None) -> State:
        extra = () if band is None else (band,)
        if task_index is None or not hasattr(self.env, "reset_task"):
            return jax.vmap(self.env.reset)(rng, *extra)
        return jax.vmap(self.env.reset_task)(rng, task_index, *extra)

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)


def finite_rows(state: State) -> jax.Array:
    """[B] bool: every observation entry and the reward of that env are finite."""
    ok = jnp.isfinite(state.reward)
    for leaf in jax.tree.leaves(state.obs):
        ok = ok & jnp.all(jnp.isfinite(leaf).reshape(leaf.shape[0], -1), axis=-1)
    return ok


class TimeLimit(Wrapper):
    """Batched time limit: done at `episode_length` steps; info["truncation"] is 1 where an
    episode ended without a terminal state (time limit, ours or the env's own); info["steps"]
    counts steps and info["episode_return"] sums rewards since the episode started."""

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = episode_length

    def reset(self, rng: jax.Array, task_index: jax.Array | None = None, band=None) -> State:
        state = self.env.reset(rng, task_index, band)
        zeros = jnp.zeros(rng.shape[:-1])
        state.info["steps"] = zeros
        state.info["truncation"] = zeros
        state.info["episode_return"] = zeros
        return state

    def step(self, state: State, action: jax.Array) -> State:
        steps = state.info["steps"]
        episode_return = state.info["episode_return"]
        state = self.env.step(state, action)
        env_done = state.done.astype(jnp.float32)
        env_truncation = state.info.get("truncation", jnp.zeros_like(env_done))
        terminal = env_done * (1.0 - jnp.asarray(env_truncation, jnp.float32))
        steps = steps + 1
        done = jnp.maximum(env_done, (steps >= self.episode_length).astype(jnp.float32))
        state.info["steps"] = steps
        state.info["truncation"] = done * (1.0 - terminal)
        state.info["episode_return"] = episode_return + state.reward
        return state.replace(done=done)


RESET_MODES = ("batch", "cached", "every_step")


class AutoResetFinalObs(Wrapper):
    """Auto-reset of a batched env; keeps `info["final_obs"]` (the obs before any reset).

    reset_mode:
      "cached": a finished env restarts from its cached first state (pipeline state, obs and the
        env's own info entries), like brax's AutoResetWrapper: cheap, but each env replays the
        same start forever.
      "batch" (default): as "cached", except that when every env of the batch finishes at the
        same step (fixed-length episodes, as in the insertion env) the whole batch gets a fresh
        randomised reset inside one lax.cond, which also becomes the new cache: one reset per
        episode, and every episode is new.
      "every_step": env.reset with a fresh key for every env at every step, kept where an episode
        ended: exact for any env, at the price of one reset per step.
    """

    def __init__(self, env: Env, reset_mode: str = "batch"):
        super().__init__(env)
        if reset_mode not in RESET_MODES:
            raise ValueError(f"reset_mode={reset_mode!r}; use one of {RESET_MODES}")
        self.reset_mode = reset_mode

    def reset(self, rng: jax.Array, task_index: jax.Array | None = None, band=None) -> State:
        state = self.env.reset(rng, task_index, band)
        if task_index is not None:
            state.info["slot_task"] = jnp.asarray(task_index, jnp.int32)
        state.info["final_obs"] = state.obs
        state.info["reset_rng"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)
        state.info["nan_resets"] = jnp.zeros(rng.shape[:-1], jnp.int32)
        if self.reset_mode != "every_step":
            state.info["first_pipeline_state"] = state.pipeline_state
            state.info["first_obs"] = state.obs
            state.info["first_info"] = _env_info(state.info)
        return state

    def _fresh(self, reset_rng: jax.Array, slot_task: jax.Array | None, band=None):
        keys = jax.vmap(lambda k: jax.random.split(k, 2))(reset_rng)
        fresh = self.env.reset(keys[:, 0], slot_task, band)
        return fresh.pipeline_state, fresh.obs, _env_info(fresh.info), keys[:, 1]

    def step(self, state: State, action: jax.Array) -> State:
        # wrappers update info dicts in place: copy it so the caller's state is untouched.
        state = state.replace(info=dict(state.info), metrics=dict(state.metrics))
        started = state.done.astype(bool)  # the previous step ended an episode: counters restart
        for key in ("steps", "episode_return"):
            if key in state.info:
                state.info[key] = jnp.where(started, 0.0, state.info[key])
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        # An env whose state went non-finite is reset like a finished episode and counted in
        # info["nan_resets"] (per env, cumulative); its step becomes a termination with reward
        # 0 and the reset obs as final obs, so nothing non-finite reaches the learner.
        blown = ~finite_rows(state)
        done = jnp.maximum(state.done, blown.astype(state.done.dtype))
        info = state.info
        info["nan_resets"] = info["nan_resets"] + blown.astype(jnp.int32)
        for key in ("truncation", "episode_return"):
            if key in info:
                info[key] = jnp.where(blown, 0.0, info[key])
        metrics = {
            k: jnp.where(blown, 0.0, v) if jnp.issubdtype(v.dtype, jnp.floating) else v
            for k, v in state.metrics.items()
        }
        state = state.replace(
            done=done, reward=jnp.where(blown, 0.0, state.reward), metrics=metrics
        )
        if self.reset_mode == "every_step":
            first_pipeline, first_obs, first_info, info["reset_rng"] = self._fresh(
                info["reset_rng"], info.get("slot_task"), info.get(CURRICULUM_KEY)
            )
        else:
            cached = (
                info["first_pipeline_state"],
                info["first_obs"],
                info["first_info"],
                info["reset_rng"],
            )
            if self.reset_mode == "batch":
                cached = jax.lax.cond(
                    jnp.all(done.astype(bool)),
                    lambda c: self._fresh(c[3], info.get("slot_task"), info.get(CURRICULUM_KEY)),
                    lambda c: c,
                    cached,
                )
            first_pipeline, first_obs, first_info, info["reset_rng"] = cached
            info["first_pipeline_state"] = first_pipeline
            info["first_obs"] = first_obs
            info["first_info"] = first_info
        info["final_obs"] = select(blown, first_obs, state.obs)
        pipeline_state = select(done, first_pipeline, state.pipeline_state)
        obs = select(done, first_obs, state.obs)
        own_info = _env_info(info)
        band = info.get(CURRICULUM_KEY)
        info.update(select(done, first_info, {k: own_info[k] for k in first_info}))
        if band is not None:  # each slot keeps its band (the trainer's), not the cached one
            info[CURRICULUM_KEY] = band
        return state.replace(pipeline_state=pipeline_state, obs=obs, info=info)


def wrap_for_training(env: Env, episode_length: int, reset_mode: str = "batch") -> Env:
    """Batched (reset takes keys [B, 2]), time-limited, auto-resetting env with final_obs."""
    return AutoResetFinalObs(TimeLimit(TaskBatch(env), episode_length), reset_mode)


def wrap_for_eval(env: Env, episode_length: int) -> Env:
    """Batched, time-limited env without auto-reset."""
    return TimeLimit(TaskBatch(env), episode_length)
