"""Batched Chamfer distance on device, memory-aware for clouds of thousands of points.

L_CD(P, Q) = mean_p min_q |p - q|^2 + mean_q min_p |p - q|^2 (seed A.4.1; squared distances).

The nearest neighbours are searched in chunks of `chunk_size` points of P against all of Q, so the
largest live array is (B, chunk_size, M) rather than (B, N, M). The search runs under
`stop_gradient` and the distances are then recomputed from the gathered neighbours, so the backward
pass holds only (B, N, 3)-sized residuals: the gradient is the (sub)gradient of the min.
"""

import jax
import jax.numpy as jnp


def _nearest_indices(queries: jax.Array, points: jax.Array, chunk_size: int) -> jax.Array:
    """Index into `points` of each query's nearest point.

    Args:
      queries: (B, N, 3).
      points: (B, M, 3).
    Returns:
      (B, N) int32.
    """
    batch, num_queries, _ = queries.shape
    chunk = max(1, min(chunk_size, num_queries))
    num_chunks = -(-num_queries // chunk)
    padded = num_chunks * chunk
    if padded != num_queries:
        # Padding queries repeat the last one; their answers are dropped below.
        fill = jnp.repeat(queries[:, -1:], padded - num_queries, axis=1)
        queries = jnp.concatenate([queries, fill], axis=1)
    chunks = queries.reshape(batch, num_chunks, chunk, 3).swapaxes(0, 1)
    points_sq = jnp.sum(points**2, axis=-1)  # (B, M)

    def search(query_chunk):  # (B, chunk, 3) -> (B, chunk)
        cross = jnp.einsum("bnd,bmd->bnm", query_chunk, points)
        # |q|^2 is the same for every candidate, so it is left out of the argmin.
        return jnp.argmin(points_sq[:, None, :] - 2.0 * cross, axis=-1).astype(jnp.int32)

    indices = jax.lax.map(search, chunks)  # (num_chunks, B, chunk)
    return indices.swapaxes(0, 1).reshape(batch, padded)[:, :num_queries]


def one_sided_chamfer(queries: jax.Array, points: jax.Array, chunk_size: int = 512) -> jax.Array:
    """mean over queries of the squared distance to the nearest point.

    Args:
      queries: (B, N, 3).
      points: (B, M, 3).
    Returns:
      (B,).
    """
    indices = jax.lax.stop_gradient(_nearest_indices(queries, points, chunk_size))
    nearest = jnp.take_along_axis(points, indices[..., None], axis=1)  # (B, N, 3)
    return jnp.mean(jnp.sum((queries - nearest) ** 2, axis=-1), axis=-1)


def chamfer_distance(points_a: jax.Array, points_b: jax.Array, chunk_size: int = 512) -> jax.Array:
    """Symmetric Chamfer distance (squared Euclidean) per batch element.

    Args:
      points_a: (B, N, 3).
      points_b: (B, M, 3).
      chunk_size: query points searched at once; memory is O(B * chunk_size * max(N, M)).
    Returns:
      (B,) float.
    """
    return one_sided_chamfer(points_a, points_b, chunk_size) + one_sided_chamfer(
        points_b, points_a, chunk_size
    )
