"""Deterministic policy evaluation on any brax Env with dict obs and a latched success metric.

Each episode runs on its own env (vmapped) for episode_length steps without auto-reset; an
episode's outcome is read at its first `done` (the time limit or a termination).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env
from flax import struct

from srsa_jax.agents import networks, wrappers
from srsa_jax.agents.networks import ACTOR_OBS_KEY, PolicyParams

Z_95 = 1.959963984540054


@dataclasses.dataclass(frozen=True)
class EvalResult:
    episodes: int
    successes: int
    success_rate: float
    ci_low: float  # Wilson 95% interval
    ci_high: float
    mean_return: float


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@struct.dataclass
class _EvalCarry:
    env_state: object
    carry: networks.LSTMCarry
    episode_start: jax.Array
    active: jax.Array  # [N] episode not finished yet
    success: jax.Array  # [N] outcome at the first done
    ret: jax.Array  # [N] summed reward while active


def rollout_outcomes(
    env: Env,
    policy_params: PolicyParams,
    keys: jax.Array,
    episode_length: int,
    success_key: str = "success",
):
    """Pure, jittable: runs len(keys) deterministic episodes -> (success [N], return [N])."""
    batched = wrappers.wrap_for_eval(env, episode_length)
    state = batched.reset(keys)
    n = keys.shape[0]
    lstm_size = networks.lstm_size_of(policy_params.actor)

    def step(c: _EvalCarry, _):
        carry, action = networks.policy_step(
            policy_params, c.carry, c.env_state.obs[ACTOR_OBS_KEY], c.episode_start
        )
        nxt = batched.step(c.env_state, action)
        done = nxt.done.astype(bool)
        ended_now = c.active & done
        success = jnp.where(ended_now, nxt.metrics[success_key] > 0.5, c.success)
        ret = c.ret + jnp.where(c.active, nxt.reward, 0.0)
        return (
            _EvalCarry(nxt, carry, jnp.zeros_like(c.episode_start), c.active & ~done, success, ret),
            None,
        )

    init = _EvalCarry(
        state,
        networks.init_policy_carry(n, lstm_size),
        jnp.ones((n,), bool),
        jnp.ones((n,), bool),
        jnp.zeros((n,), bool),
        jnp.zeros((n,)),
    )
    final, _ = jax.lax.scan(step, init, None, length=episode_length)
    return final.success, final.ret


def make_evaluator(
    env: Env,
    episodes: int,
    episode_length: int,
    success_key: str = "success",
    chunk: int | None = None,
):
    """Compiles once; returns evaluate(policy_params, seed, progress=None) -> EvalResult.

    chunk: episodes run per call (default all at once); the last call is padded to the same
    size, so there is one compile. progress(done, episodes, successes) is called after each."""
    chunk = max(1, min(episodes, chunk or episodes))

    @jax.jit
    def run(policy_params, keys):
        return rollout_outcomes(env, policy_params, keys, episode_length, success_key)

    def evaluate(policy_params: PolicyParams, seed: int, progress=None) -> EvalResult:
        keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
        success, ret = [], []
        for start in range(0, episodes, chunk):
            part = keys[start : start + chunk]
            n = part.shape[0]
            if n < chunk:
                part = jnp.concatenate([part, keys[: chunk - n]])  # padding, dropped below
            s, r = jax.device_get(run(policy_params, part))
            success.append(np.asarray(s)[:n])
            ret.append(np.asarray(r)[:n])
            if progress is not None:
                progress(start + n, episodes, int(sum(np.sum(x) for x in success)))
        success, ret = np.concatenate(success), np.concatenate(ret)
        successes = int(np.sum(success))
        low, high = wilson_interval(successes, episodes)
        return EvalResult(
            episodes=episodes,
            successes=successes,
            success_rate=successes / episodes,
            ci_low=low,
            ci_high=high,
            mean_return=float(np.mean(ret)),
        )

    return evaluate


def evaluate_policy(
    env: Env,
    policy_params: PolicyParams,
    episodes: int,
    seed: int,
    episode_length: int | None = None,
    success_key: str = "success",
    chunk: int | None = None,
    progress=None,
) -> EvalResult:
    """Deterministic success rate of `policy_params` on `env` (unbatched brax Env) over
    `episodes` episodes from seed `seed`, with a Wilson 95% interval; `chunk` and `progress`
    as in make_evaluator."""
    length = episode_length or wrappers.episode_length_of(env)
    evaluate = make_evaluator(env, episodes, length, success_key, chunk)
    return evaluate(policy_params, seed, progress)
