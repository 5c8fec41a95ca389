"""Soft dynamic time warping (Cuturi and Blondel, 2017) in JAX, for AutoMate's imitation reward.

The recursion R[i, j] = C[i, j] + softmin_gamma(R[i-1, j-1], R[i-1, j], R[i, j-1]) runs as one
`lax.scan` over the anti-diagonals of the cost matrix (n + m - 1 steps, each vectorised over a
diagonal), and every prefix of the second sequence is read off the last row, so a reference
segment of variable length costs one fixed-shape program. softmin_gamma(a) = -gamma log sum
exp(-a / gamma); gamma -> 0 gives classic DTW.

Not ott-jax's: it brings jaxopt, lineax and equinox (wheels to carry to the GPU machines) and
scores whole sequences, where the imitation reward needs a segment whose length varies per env.
"""

import jax
import jax.numpy as jnp

# Stands for an unreachable cell: finite, so that softmin over three of them stays finite.
_FAR = 1e10


def squared_distances(x: jax.Array, y: jax.Array) -> jax.Array:
    """Pairwise squared Euclidean distances: x (n, d), y (m, d) -> (n, m)."""
    return jnp.sum((x[:, None, :] - y[None, :, :]) ** 2, axis=-1)


def soft_dtw_prefixes(cost: jax.Array, gamma: float) -> jax.Array:
    """Soft-DTW of all of the first sequence against every prefix of the second: cost (n, m)
    -> (m,), entry L - 1 the value for the prefix of length L (R[n, L])."""
    cost = jnp.asarray(cost)
    n, m = cost.shape
    rows = jnp.arange(n)

    def softmin(a, b, c):
        stacked = jnp.stack([a, b, c]) / -gamma
        return -gamma * jax.nn.logsumexp(stacked, axis=0)

    def diagonal(carry, k):
        # carry: previous two diagonals, indexed by row i (0-based); diagonal k holds (i, k - i).
        before, last = carry
        cols = k - rows
        valid = (cols >= 0) & (cols < m)
        c = jnp.where(valid, cost[rows, jnp.clip(cols, 0, m - 1)], _FAR)
        up_left = jnp.concatenate([jnp.where(k == 0, 0.0, _FAR)[None], before[:-1]])
        up = jnp.concatenate([jnp.array([_FAR]), last[:-1]])
        left = last
        new = jnp.where(valid, c + softmin(up_left, up, left), _FAR).astype(cost.dtype)
        return (last, new), new[n - 1]

    init = (jnp.full((n,), _FAR, cost.dtype), jnp.full((n,), _FAR, cost.dtype))
    _, last_row = jax.lax.scan(diagonal, init, jnp.arange(n + m - 1))
    # Diagonal k's last-row cell is column k - (n - 1): prefixes of length 1..m.
    return last_row[n - 1 :]


def soft_dtw(x: jax.Array, y: jax.Array, gamma: float) -> jax.Array:
    """Soft-DTW with squared Euclidean cost between x (n, d) and y (m, d); a scalar."""
    return soft_dtw_prefixes(squared_distances(x, y), gamma)[-1]
