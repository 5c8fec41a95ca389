"""Training and evaluation wrappers around an unbatched brax Env.

Training: brax VmapWrapper -> `TimeLimit` -> `AutoResetFinalObs`, an auto-reset that also keeps
the observation reached before the reset in `info["final_obs"]`, so the learner can bootstrap
truncated episodes from V(final obs). Evaluation: VmapWrapper -> TimeLimit, without auto-reset.

`TimeLimit` replaces brax's EpisodeWrapper because that one marks a step as terminal whenever the
env itself said done, which is wrong for envs that enforce their own time limit and report it as
`info["truncation"]` (the insertion env does): here an env's own truncation stays a truncation.
"""

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import VmapWrapper

# info keys owned by TimeLimit / AutoResetFinalObs: they must survive an auto-reset.
_EPISODE_KEYS = ("steps", "truncation", "episode_return")
_OWN_KEYS = ("first_pipeline_state", "first_obs", "first_info", "final_obs", "reset_rng")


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


def _env_info(info: dict) -> dict:
    return {k: v for k, v in info.items() if k not in _EPISODE_KEYS + _OWN_KEYS}


def _select(done: jax.Array, reset_tree, stepped_tree):
    def where(reset_leaf, stepped_leaf):
        mask = jnp.reshape(done, done.shape + (1,) * (stepped_leaf.ndim - done.ndim))
        return jnp.where(mask.astype(bool), reset_leaf, stepped_leaf)

    return jax.tree.map(where, reset_tree, stepped_tree)


class TimeLimit(Wrapper):
    """Batched time limit: done at `episode_length` steps; info["truncation"] is 1 where an
    episode ended without a terminal state (time limit, ours or the env's own); info["steps"]
    counts steps and info["episode_return"] sums rewards since the episode started."""

    def __init__(self, env: Env, episode_length: int):
        super().__init__(env)
        self.episode_length = episode_length

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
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


class AutoResetFinalObs(Wrapper):
    """Auto-reset of a batched env; keeps `info["final_obs"]` (the obs before any reset).

    full_reset=False restarts a finished env from its cached first state (pipeline state, obs
    and the env's own info entries), like brax's AutoResetWrapper; full_reset=True calls
    env.reset with a fresh key for every env at every step and keeps it where an episode ended.
    """

    def __init__(self, env: Env, full_reset: bool = False):
        super().__init__(env)
        self.full_reset = full_reset

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["final_obs"] = state.obs
        if self.full_reset:
            state.info["reset_rng"] = jax.vmap(lambda k: jax.random.fold_in(k, 1))(rng)
        else:
            state.info["first_pipeline_state"] = state.pipeline_state
            state.info["first_obs"] = state.obs
            state.info["first_info"] = _env_info(state.info)
        return state

    def step(self, state: State, action: jax.Array) -> State:
        # wrappers update info dicts in place: copy it so the caller's state is untouched.
        state = state.replace(info=dict(state.info), metrics=dict(state.metrics))
        started = state.done.astype(bool)  # the previous step ended an episode: counters restart
        for key in ("steps", "episode_return"):
            if key in state.info:
                state.info[key] = jnp.where(started, 0.0, state.info[key])
        state = state.replace(done=jnp.zeros_like(state.done))
        state = self.env.step(state, action)
        done = state.done
        state.info["final_obs"] = state.obs
        if self.full_reset:
            keys = jax.vmap(lambda k: jax.random.split(k, 2))(state.info["reset_rng"])
            fresh = self.env.reset(keys[:, 0])
            state.info["reset_rng"] = keys[:, 1]
            first_pipeline, first_obs, first_info = (
                fresh.pipeline_state,
                fresh.obs,
                _env_info(fresh.info),
            )
        else:
            first_pipeline = state.info["first_pipeline_state"]
            first_obs = state.info["first_obs"]
            first_info = state.info["first_info"]
        pipeline_state = _select(done, first_pipeline, state.pipeline_state)
        obs = _select(done, first_obs, state.obs)
        own_info = _env_info(state.info)
        state.info.update(_select(done, first_info, {k: own_info[k] for k in first_info}))
        return state.replace(pipeline_state=pipeline_state, obs=obs)


def wrap_for_training(env: Env, episode_length: int, full_reset: bool = False) -> Env:
    """Batched (reset takes keys [B, 2]), time-limited, auto-resetting env with final_obs."""
    return AutoResetFinalObs(TimeLimit(VmapWrapper(env), episode_length), full_reset)


def wrap_for_eval(env: Env, episode_length: int) -> Env:
    """Batched, time-limited env without auto-reset."""
    return TimeLimit(VmapWrapper(env), episode_length)
