"""Surface point clouds of a task's plug, socket and assembled pair, for the geometry encoder."""

import numpy as np
import trimesh

from srsa_jax.tasks.base import Task


def _triangles(mesh: trimesh.Trimesh) -> np.ndarray:
    return np.asarray(mesh.vertices, dtype=np.float64)[np.asarray(mesh.faces)]  # (F, 3, 3)


def sample_triangles(triangles: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform over the surface of triangles (F, 3, 3) -> (n, 3) float32."""
    edges_a = triangles[:, 1] - triangles[:, 0]
    edges_b = triangles[:, 2] - triangles[:, 0]
    areas = 0.5 * np.linalg.norm(np.cross(edges_a, edges_b), axis=1)
    chosen = rng.choice(len(triangles), size=n, p=areas / areas.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0  # fold the unit square onto the triangle so that samples stay uniform
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    points = triangles[chosen, 0] + u[:, None] * edges_a[chosen] + v[:, None] * edges_b[chosen]
    return points.astype(np.float32)


def sample_point_clouds(task: Task, n: int = 2000, seed: int = 0) -> dict[str, np.ndarray]:
    """Surface samples in the task frame: "plug", "socket", "assembled", each (n, 3) float32.

    "assembled" samples the plug and socket surfaces together at the assembled pose, area-weighted
    over both. The same (task, n, seed) always gives the same points.
    """
    rng_plug, rng_socket, rng_assembled = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3)
    )
    plug, socket = _triangles(task.plug_mesh), _triangles(task.socket_mesh)
    return {
        "plug": sample_triangles(plug, n, rng_plug),
        "socket": sample_triangles(socket, n, rng_socket),
        "assembled": sample_triangles(np.concatenate([plug, socket]), n, rng_assembled),
    }
