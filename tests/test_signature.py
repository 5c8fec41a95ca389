"""Path signatures: closed forms for straight paths, a hand-computed corner, Chen's identity."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401
from srsa_jax.features import signature as sig


@pytest.mark.parametrize("depth", [1, 2, 3])
def test_straight_path_matches_closed_form(depth):
    displacement = np.array([0.7, -1.3, 0.4], np.float32)
    # unevenly spaced points along one line: the signature only sees the total displacement
    fractions = np.sort(np.r_[0.0, np.random.default_rng(0).uniform(size=30), 1.0])
    path = jnp.asarray(fractions[:, None] * displacement[None] + 2.0)
    got = np.asarray(sig.signature(path, depth))
    expected = []
    level = np.ones(())
    for k in range(1, depth + 1):
        level = np.multiply.outer(level, displacement)
        expected.append(level.reshape(-1) / math.factorial(k))
    np.testing.assert_allclose(got, np.concatenate(expected), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        got, np.asarray(sig.straight_line_signature(displacement, depth)), rtol=1e-5, atol=1e-6
    )
    assert got.shape == (sig.signature_dim(3, depth),)


def test_corner_path_by_hand():
    # (0,0) -> (1,0) -> (1,1): S^{11} = 1/2, S^{12} = int x1 dx2... = 1, S^{21} = 0, S^{22} = 1/2
    path = jnp.asarray([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    np.testing.assert_allclose(np.asarray(sig.signature(path, 2)), [1, 1, 0.5, 1, 0, 0.5])
    # level 3 of a corner: S^{112} = 1/2 (x1 twice, then x2), S^{122} = 1/2, S^{121} = 0
    level3 = np.asarray(sig.signature(path, 3))[6:].reshape(2, 2, 2)
    assert level3[0, 0, 1] == pytest.approx(0.5)
    assert level3[0, 1, 1] == pytest.approx(0.5)
    assert level3[0, 1, 0] == pytest.approx(0.0)
    assert level3[1, 0, 0] == pytest.approx(0.0)


def test_chen_identity_for_concatenated_paths():
    rng = np.random.default_rng(1)
    first = np.cumsum(rng.normal(size=(6, 3)), axis=0).astype(np.float32)
    second = (first[-1] + np.cumsum(rng.normal(size=(5, 3)), axis=0)).astype(np.float32)
    whole = np.concatenate([first, second])
    a = sig.signature(jnp.asarray(first), 3)
    b = sig.signature(jnp.asarray(np.concatenate([first[-1:], second])), 3)
    split = [a[:3], a[3:12], a[12:]], [b[:3], b[3:12], b[12:]]
    product = np.concatenate([np.asarray(x) for x in sig.chen_product(*split)])
    np.testing.assert_allclose(
        product, np.asarray(sig.signature(jnp.asarray(whole), 3)), rtol=1e-4, atol=1e-4
    )


def test_trajectory_signatures_are_relative_and_scaled():
    config = sig.default_config()
    steps = np.linspace(0, 1, 16)[:, None] * np.array([0.0, 0.0, 0.05])
    positions = np.stack([steps + [0.5, 0.0, 0.1], steps - [0.2, 0.3, 0.0]]).astype(np.float32)
    signatures = np.asarray(sig.trajectory_signatures(positions, config))
    assert signatures.shape == (2, 39)
    np.testing.assert_allclose(signatures[0], signatures[1], atol=1e-5)  # start position drops out
    assert signatures[0, 2] == pytest.approx(0.05 / config.position_scale, rel=1e-5)
