"""The CPU world of the env tests (test_env.py, test_env_contacts.py): one multi-task env with
EASY_TASK_ID (1 plug piece, 9 socket pieces) and SMOKE_TASK_IDS[0] (a square, 1 x 5 pieces, so
its spare socket slots are parked) side by side in one batch, its brax-wrapped jitted step, and
rollouts of it. A pytest plugin (tests/conftest.py): the fixtures are module-scoped, so each
test file builds and compiles the env once."""

import jax
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import collision, insertion
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS

BATCH = 8
SEED = 3


@pytest.fixture(scope="module")
def env():
    config = insertion.default_config()
    config.done_at_time_limit = False  # brax's EpisodeWrapper owns done and truncation here
    return insertion.make_env([EASY_TASK_ID, SMOKE_TASK_IDS[0]], config)


@pytest.fixture(scope="module")
def wrapped(env):
    """brax's training wrappers (episode, vmap, auto-reset) around the env, jitted once."""
    w = brax_training.wrap(env, episode_length=env.config.episode_length)
    return w, jax.jit(w.reset), jax.jit(w.step)


@pytest.fixture(scope="module")
def start(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.split(jax.random.PRNGKey(SEED), BATCH))


@pytest.fixture(scope="module")
def pushed_down(wrapped, start):
    """(final state, records) of 30 random actions pushing down, so the plugs meet their
    sockets; the collision and solver tests compare contacts on its final state."""
    keys = jax.random.split(jax.random.PRNGKey(11), 30)

    def down(state, i):
        a = jax.random.uniform(keys[i], (BATCH, 6), minval=-1.0, maxval=1.0)
        return a.at[:, 2].set(-1.0)

    return rollout(wrapped, start, down, 30)


def rollout(wrapped, state, policy, steps):
    """Python loop over the jitted step; returns the final state and per-step records."""
    w, _, step = wrapped
    env = w.unwrapped
    records = []
    for i in range(steps):
        state = step(state, policy(state, i))
        d = state.pipeline_state
        dist = np.where(plug_socket_mask(env, state), np.asarray(d._impl.contact.dist), np.inf)
        records.append(
            dict(
                success=np.asarray(state.metrics["success"]),
                height=np.asarray(state.metrics["plug_height"]),
                lateral=np.asarray(state.metrics["plug_lateral_error"]),
                min_dist=dist.min(axis=1),
                finite=np.isfinite(np.asarray(d.qpos)).all(axis=1)
                & np.isfinite(np.asarray(state.reward))
                & np.isfinite(np.asarray(state.obs["privileged_state"])).all(axis=1),
                done=np.asarray(state.done),
                truncation=np.asarray(state.info["truncation"]),
                spin=np.asarray(env.plug_spin(d)),
                active=np.asarray(jax.vmap(collision.active_contacts)(d)),
            )
        )
    stacked = {k: np.stack([r[k] for r in records]) for k in records[0]}
    return state, stacked


def plug_socket_mask(env, state):
    """(B, ncon) True where a contact is between a plug piece and a socket piece."""
    geom = np.asarray(state.pipeline_state._impl.contact.geom)
    plug, sock = list(env.index.plug_geoms), list(env.index.socket_geoms)
    a, b = geom[..., 0], geom[..., 1]
    return (np.isin(a, plug) & np.isin(b, sock)) | (np.isin(b, plug) & np.isin(a, sock))


def task_of(state):
    """(B,) each env's task index."""
    return np.asarray(state.info["task_index"])
