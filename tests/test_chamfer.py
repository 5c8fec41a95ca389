"""Chamfer distance against a brute-force numpy reference, its gradient, and the chunking."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.features.chamfer import chamfer_distance, one_sided_chamfer


def brute_force_chamfer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = ((a[:, :, None, :].astype(np.float64) - b[:, None, :, :]) ** 2).sum(-1)
    return d.min(axis=2).mean(axis=1) + d.min(axis=1).mean(axis=1)


@pytest.mark.parametrize("n, m, chunk", [(300, 200, 64), (257, 511, 100), (50, 50, 512)])
def test_matches_brute_force(n, m, chunk):
    rng = np.random.default_rng(n)
    a = rng.normal(size=(4, n, 3)).astype(np.float32)
    b = (rng.normal(size=(4, m, 3)) * 0.5 + 0.2).astype(np.float32)
    got = np.asarray(chamfer_distance(jnp.asarray(a), jnp.asarray(b), chunk_size=chunk))
    np.testing.assert_allclose(got, brute_force_chamfer(a, b), rtol=1e-4)


def test_hand_computed_and_zero_for_identical_clouds():
    a = np.array([[[0.0, 0, 0], [1.0, 0, 0]]], np.float32)
    b = np.array([[[0.0, 0, 2.0]]], np.float32)
    # a->b: (4 + 5) / 2 = 4.5; b->a: nearest is the origin, 4.
    assert float(chamfer_distance(jnp.asarray(a), jnp.asarray(b))[0]) == pytest.approx(8.5)
    cloud = np.random.default_rng(0).normal(size=(2, 2000, 3)).astype(np.float32)
    permuted = cloud[:, np.random.default_rng(1).permutation(2000)]
    zero = chamfer_distance(jnp.asarray(cloud), jnp.asarray(permuted))
    np.testing.assert_allclose(np.asarray(zero), 0.0, atol=1e-7)


def test_gradient_matches_dense_min():
    rng = np.random.default_rng(3)
    a = jnp.asarray(rng.normal(size=(2, 64, 3)).astype(np.float32))
    b = jnp.asarray(rng.normal(size=(2, 40, 3)).astype(np.float32))

    def dense(x):
        d = jnp.sum((x[:, :, None] - b[:, None]) ** 2, -1)
        return jnp.sum(d.min(2).mean(1) + d.min(1).mean(1))

    got = jax.grad(lambda x: jnp.sum(chamfer_distance(x, b, chunk_size=16)))(a)
    np.testing.assert_allclose(np.asarray(got), np.asarray(jax.grad(dense)(a)), atol=1e-5)


def test_one_sided_is_not_symmetric():
    a = jnp.zeros((1, 1, 3))
    b = jnp.asarray([[[0.0, 0, 1], [0.0, 0, 3]]])
    assert float(one_sided_chamfer(a, b)[0]) == pytest.approx(1.0)
    assert float(one_sided_chamfer(b, a)[0]) == pytest.approx(5.0)
