"""Truncated path signatures in JAX (the Signature baseline, seed A.4.3).

A piecewise-linear path with increments d_1 .. d_L has signature exp(d_1) x ... x exp(d_L) in the
truncated tensor algebra (Chen's identity), where exp(d) has level k = d^{(x)k} / k!. Levels are
kept as flat arrays of size D^k; the product of A = (1, A1, A2, ...) and B is
(A x B)_k = sum_{i+j=k} A_i (x) B_j.
"""

import functools
import math

import jax
import jax.numpy as jnp
from ml_collections import ConfigDict


def default_config() -> ConfigDict:
    return ConfigDict(
        dict(
            depth=3,
            position_scale=0.01,  # m; fingertip positions are divided by this (cm) first
            include_time=False,  # add t / T as a channel (makes the signature see speed)
        )
    )


def _outer(a: jax.Array, b: jax.Array) -> jax.Array:
    return (a[..., :, None] * b[..., None, :]).reshape(*a.shape[:-1], -1)


def segment_signature(increment: jax.Array, depth: int) -> list[jax.Array]:
    """Levels 1..depth of exp(increment): d^{(x)k} / k!. increment: (..., D)."""
    levels = [increment]
    for k in range(2, depth + 1):
        levels.append(_outer(levels[-1], increment) / k)
    return levels


def chen_product(a: list[jax.Array], b: list[jax.Array]) -> list[jax.Array]:
    """Levels 1..depth of A x B (both with implicit level 0 = 1)."""
    depth = len(a)
    out = []
    for k in range(1, depth + 1):
        total = a[k - 1] + b[k - 1]
        for i in range(1, k):
            total = total + _outer(a[i - 1], b[k - i - 1])
        out.append(total)
    return out


def signature(path: jax.Array, depth: int) -> jax.Array:
    """Truncated signature of a piecewise-linear path.

    Args:
      path: (T, D) points.
    Returns:
      (D + D^2 + ... + D^depth,) levels 1..depth concatenated (level 0 = 1 left out).
    """
    increments = path[1:] - path[:-1]
    dim = path.shape[-1]
    init = [jnp.zeros((dim**k,), path.dtype) for k in range(1, depth + 1)]

    def step(levels, increment):
        return chen_product(levels, segment_signature(increment, depth)), None

    levels, _ = jax.lax.scan(step, init, increments)
    return jnp.concatenate(levels)


def signature_dim(dim: int, depth: int) -> int:
    return sum(dim**k for k in range(1, depth + 1))


def straight_line_signature(displacement: jax.Array, depth: int) -> jax.Array:
    """Closed form for a straight path: level k = displacement^{(x)k} / k!."""
    levels = [displacement]
    for _ in range(2, depth + 1):
        levels.append(_outer(levels[-1], displacement))
    return jnp.concatenate([lv / math.factorial(k + 1) for k, lv in enumerate(levels)])


def trajectory_paths(fingertip_pos: jax.Array, config: ConfigDict) -> jax.Array:
    """Paths (N, T, 3 or 4) from fingertip positions (N, T, 3) in metres, relative to the start."""
    paths = (fingertip_pos - fingertip_pos[:, :1]) / config.position_scale
    if config.include_time:
        steps = fingertip_pos.shape[1]
        time = jnp.broadcast_to(jnp.linspace(0.0, 1.0, steps)[None, :, None], (*paths.shape[:2], 1))
        paths = jnp.concatenate([paths, time], axis=-1)
    return paths


@functools.partial(jax.jit, static_argnames="depth")
def batched_signature(paths: jax.Array, depth: int) -> jax.Array:
    """(..., T, D) paths -> (..., signature_dim)."""
    flat = paths.reshape(-1, *paths.shape[-2:])
    signatures = jax.vmap(lambda p: signature(p, depth))(flat)
    return signatures.reshape(*paths.shape[:-2], -1)


def trajectory_signatures(fingertip_pos: jax.Array, config: ConfigDict) -> jax.Array:
    """(..., N, signature_dim) signatures of each disassembly trajectory's fingertip path, from
    positions (..., N, T, 3)."""
    positions = jnp.asarray(fingertip_pos)
    flat = positions.reshape(-1, *positions.shape[-2:])
    paths = trajectory_paths(flat, config)
    return batched_signature(paths, config.depth).reshape(*positions.shape[:-2], -1)
