"""A hand-built square peg-in-hole task for developing and testing the env without the catalogue.

Square plug of one box piece; socket of a floor and four wall boxes. Frames follow
srsa_jax/tasks/base.py: socket base at z = 0, plug at its assembled pose (resting on the floor).
"""

import numpy as np
import trimesh

from srsa_jax.tasks.base import Task


def _box_vertices(lo, hi) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    return lo + corners * (hi - lo)


def _mesh_of(pieces) -> trimesh.Trimesh:
    parts = [trimesh.convex.convex_hull(p) for p in pieces]
    return trimesh.util.concatenate(parts)


def square_peg_task(
    half_width: float = 0.008,
    depth: float = 0.015,
    clearance: float = 0.0005,
    friction: float = 0.5,
    plug_mass: float = 0.05,
    wall: float = 0.008,
    floor: float = 0.004,
    task_id: str = "dev_square",
) -> Task:
    """Square plug of side 2*half_width in a socket `depth` deep with `clearance` per side."""
    plug_length = depth + 0.025
    plug = _box_vertices(
        [-half_width, -half_width, floor], [half_width, half_width, floor + plug_length]
    )
    s = half_width + clearance
    top = floor + depth
    outer = s + wall
    socket_pieces = (
        _box_vertices([-outer, -outer, 0.0], [outer, outer, floor]),
        _box_vertices([s, -outer, floor], [outer, outer, top]),
        _box_vertices([-outer, -outer, floor], [-s, outer, top]),
        _box_vertices([-s, s, floor], [s, outer, top]),
        _box_vertices([-s, -outer, floor], [s, -s, top]),
    )
    # Fingertip 10 mm below the plug top, z pointing down (180 deg about x).
    grasp = np.array([0.0, 0.0, floor + plug_length - 0.010, 0.0, 1.0, 0.0, 0.0])
    return Task(
        id=task_id,
        source="procedural",
        shape="square",
        geometry_id=task_id,
        plug_mesh=_mesh_of([plug]),
        socket_mesh=_mesh_of(socket_pieces),
        plug_pieces=(plug,),
        socket_pieces=socket_pieces,
        insertion_depth=depth,
        clearance=clearance,
        friction=friction,
        plug_mass=plug_mass,
        grasp_pose=grasp,
    )
