"""Prioritised replay and SIL episode buffers: insertion order, priorities, sampling, returns."""

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.agents import networks, replay, sil
from srsa_jax.agents.replay import SILSample


def _items(ids, hidden=2):
    """Items whose every field encodes an integer id, so we can see where each one went."""
    ids = jnp.asarray(ids, jnp.float32)
    n = ids.shape[0]
    col = ids[:, None]
    return SILSample(
        obs_state=jnp.tile(col, (1, 3)),
        carry=networks.LSTMCarry(
            cell=jnp.tile(col, (1, hidden)), hidden=-jnp.tile(col, (1, hidden))
        ),
        obs_priv=jnp.tile(col, (1, 4)),
        action=jnp.tile(col, (1, 2)),
        ret=ids.reshape(n),
    )


def _empty(capacity):
    one = jax.tree.map(lambda x: x[0], _items([0]))
    return replay.replay_init(capacity, one)


def test_fifo_insertion_respects_mask_and_wraps():
    buf = _empty(4)
    buf = replay.replay_add(buf, _items([1, 2, 3]), jnp.array([True, False, True]))
    np.testing.assert_array_equal(buf.data.ret, [1, 3, 0, 0])
    np.testing.assert_array_equal(buf.valid, [True, True, False, False])
    assert int(buf.write_index) == 2
    buf = replay.replay_add(buf, _items([4, 5, 6]), jnp.ones(3, bool))
    # 4, 5 fill slots 2, 3; 6 overwrites the oldest (slot 0)
    np.testing.assert_array_equal(buf.data.ret, [6, 3, 4, 5])
    np.testing.assert_array_equal(buf.data.carry.hidden[:, 0], [-6, -3, -4, -5])
    assert int(buf.write_index) == 1 and bool(buf.valid.all())


def test_overflow_keeps_the_newest_or_a_random_subset_without_collisions():
    buf = replay.replay_add(_empty(4), _items(range(1, 11)), jnp.ones(10, bool))
    assert sorted(np.asarray(buf.data.ret).tolist()) == [7, 8, 9, 10]
    buf = replay.replay_add(
        _empty(4), _items(range(1, 11)), jnp.ones(10, bool), key=jax.random.PRNGKey(0)
    )
    kept = np.asarray(buf.data.ret)
    assert len(set(kept.tolist())) == 4 and set(kept.tolist()) <= set(range(1, 11))
    # every field of a slot comes from the same item
    np.testing.assert_array_equal(buf.data.obs_priv[:, 0], kept)
    np.testing.assert_array_equal(buf.data.action[:, 1], kept)


def test_sil_priorities_by_hand():
    p = replay.sil_priorities(
        jnp.array([1.0, 5.0, 3.0, 9.0]),
        jnp.array([2.0, 1.0, 0.0, 0.0]),
        jnp.array([True, True, False, True]),
        alpha=0.5,
    )
    # (R - V)+ = 0, 4, (invalid), 9 -> ^0.5 = 0, 2, 0, 3
    np.testing.assert_allclose(p, [0.0, 2.0, 0.0, 3.0], rtol=1e-6)


def test_sampling_frequencies_follow_priorities():
    priorities = jnp.array([0.0, 1.0, 2.0, 3.0, 0.0, 4.0, 0.5, 0.0])
    n = 200_000
    idx, any_positive = replay.sample_proportional(jax.random.PRNGKey(42), priorities, n)
    assert bool(any_positive)
    counts = np.bincount(np.asarray(idx), minlength=8)
    expected = np.asarray(priorities) / float(priorities.sum()) * n
    assert counts[[0, 4, 7]].sum() == 0  # zero priority is never drawn
    live = expected > 0
    chi2 = float(np.sum((counts[live] - expected[live]) ** 2 / expected[live]))
    # 4 degrees of freedom: P(chi2 > 18.5) ~ 0.001
    assert chi2 < 18.5, (counts, expected)
    _, none = replay.sample_proportional(jax.random.PRNGKey(0), jnp.zeros(5), 10)
    assert not bool(none)


def test_completed_returns_by_hand():
    rewards = jnp.ones((5, 2))
    done = jnp.array([[0, 0], [1, 0], [0, 1], [0, 0], [1, 0]], bool)
    valid = jnp.ones((5, 2), bool)
    returns, ready = sil.completed_returns(rewards, done, valid, gamma=0.5, newest=3)
    # env 0: episodes [0, 1] (ended at old step 1) and [2, 4] (ended at new step 4)
    # env 1: episode [0, 2] ended at new step 2; [3, 4] still running
    np.testing.assert_allclose(returns[:, 0], [1.5, 1.0, 1.75, 1.5, 1.0])
    np.testing.assert_allclose(returns[:3, 1], [1.75, 1.5, 1.0])
    np.testing.assert_array_equal(ready[:, 0], [False, False, True, True, True])
    np.testing.assert_array_equal(ready[:, 1], [True, True, True, False, False])


def test_ring_flush_inserts_every_finished_step_exactly_once():
    """Two envs, episodes of length 3 and 2, rollouts of T=2 into a ring of L=5: after several
    rollouts the replay holds each step of each finished episode once, with its return."""
    horizon, envs, length = 2, 2, 5
    example = SILSample(
        obs_state=jnp.zeros((envs, 3)),
        carry=networks.init_policy_carry(envs, 2),
        obs_priv=jnp.zeros((envs, 4)),
        action=jnp.zeros((envs, 2)),
        ret=jnp.zeros(envs),
    )
    ring = sil.ring_init(length, example)
    buf = replay.replay_init(64, jax.tree.map(lambda x: x[0], example))
    episode_lengths = (3, 2)
    finished = set()
    for it in range(6):
        t_global = np.arange(it * horizon, (it + 1) * horizon)
        ids = np.stack([1000 * e + t_global for e in range(envs)], axis=1)  # [T, B]
        dones = np.stack([(t_global + 1) % episode_lengths[e] == 0 for e in range(envs)], 1)
        rewards = np.ones((horizon, envs))
        col = jnp.asarray(ids, jnp.float32)[..., None]
        steps = SILSample(
            obs_state=jnp.tile(col, (1, 1, 3)),
            carry=networks.LSTMCarry(jnp.tile(col, (1, 1, 2)), jnp.tile(col, (1, 1, 2))),
            obs_priv=jnp.tile(col, (1, 1, 4)),
            action=jnp.tile(col, (1, 1, 2)),
            ret=jnp.asarray(rewards, jnp.float32),
        )
        ring = sil.ring_write(ring, steps, jnp.asarray(dones))
        buf, added = sil.flush_completed(ring, buf, 0.5, horizon, jax.random.PRNGKey(it))
        for e in range(envs):
            L = episode_lengths[e]
            for t in range(int(t_global[-1]) + 1):
                if (t // L + 1) * L - 1 <= t_global[-1]:
                    finished.add(1000 * e + t)
    stored = np.asarray(buf.data.obs_state[:, 0])[np.asarray(buf.valid)]
    assert sorted(stored.tolist()) == sorted(finished)  # each finished step exactly once
    rets = np.asarray(buf.data.ret)[np.asarray(buf.valid)]
    for sid, r in zip(stored.astype(int), rets, strict=True):
        e, t = divmod(sid, 1000)
        L = episode_lengths[e]
        remaining = L - t % L  # steps left in its episode, this one included
        assert np.isclose(r, sum(0.5**k for k in range(remaining))), (sid, r)
