"""Does the decomposition keep the hole open? Exact penetration depth between convex pieces.

Two convex polytopes overlap exactly when no separating axis exists, and the candidate axes are
the face normals of both and the cross products of their edge directions (separating axis
theorem). Along an axis n the overlap is min(max_A n - min_B n, max_B n - min_A n); the minimum over
the candidate axes is the penetration depth when positive (the shortest translation that
separates them), and minus a lower bound on the gap when negative.

The plug moves along +z during insertion, which shifts its projection on axis n by n_z * dz, so a
whole insertion path costs one projection per axis.
"""

import dataclasses

import numpy as np
from scipy.spatial import ConvexHull, QhullError

_AXIS_DEDUP_DECIMALS = 6


@dataclasses.dataclass(frozen=True)
class HullAxes:
    """The SAT ingredients of one convex piece."""

    vertices: np.ndarray  # (V, 3)
    face_normals: np.ndarray  # (F, 3) unit, deduplicated up to sign
    edge_dirs: np.ndarray  # (E, 3) unit, deduplicated up to sign


def _unique_directions(dirs: np.ndarray) -> np.ndarray:
    """Unit directions with parallel and antiparallel duplicates removed; (N, 3) -> (M, 3)."""
    norms = np.linalg.norm(dirs, axis=1)
    dirs = dirs[norms > 1e-12] / norms[norms > 1e-12, None]
    if len(dirs) == 0:
        return dirs.reshape(0, 3)
    # Flip to a canonical half-space so that n and -n round to the same key.
    first_nonzero = np.argmax(np.abs(dirs) > 1e-9, axis=1)
    signs = np.sign(dirs[np.arange(len(dirs)), first_nonzero])
    dirs = dirs * signs[:, None]
    _, keep = np.unique(np.round(dirs, _AXIS_DEDUP_DECIMALS), axis=0, return_index=True)
    return dirs[np.sort(keep)]


def hull_axes(vertices: np.ndarray) -> HullAxes:
    """Face normals and edge directions of the convex hull of `vertices` (V, 3).

    Flat (coplanar) pieces get their plane normal plus in-plane edge normals via a joggled hull.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    if len(vertices) < 4:
        raise ValueError(f"a convex piece needs at least 4 vertices, got {len(vertices)}")
    try:
        hull = ConvexHull(vertices)
    except QhullError:
        hull = ConvexHull(vertices, qhull_options="QJ")
    simplices = hull.simplices
    normals = hull.equations[:, :3]
    edges = np.concatenate(
        [simplices[:, [0, 1]], simplices[:, [1, 2]], simplices[:, [2, 0]]], axis=0
    )
    edge_vectors = vertices[edges[:, 1]] - vertices[edges[:, 0]]
    return HullAxes(
        vertices=vertices,
        face_normals=_unique_directions(normals),
        edge_dirs=_unique_directions(edge_vectors),
    )


def _as_axes(piece) -> HullAxes:
    return piece if isinstance(piece, HullAxes) else hull_axes(piece)


def _candidate_axes(a: HullAxes, b: HullAxes) -> np.ndarray:
    """All SAT axes for the pair: (N, 3) unit vectors (duplicates are harmless, not removed)."""
    cross = np.cross(a.edge_dirs[:, None, :], b.edge_dirs[None, :, :]).reshape(-1, 3)
    norms = np.linalg.norm(cross, axis=1)
    keep = norms > 1e-9
    return np.concatenate([a.face_normals, b.face_normals, cross[keep] / norms[keep, None]])


def _penetration_along_path(a: HullAxes, b: HullAxes, dz: np.ndarray) -> np.ndarray:
    """Penetration depth of (a + dz e_z) into b for each dz; (D,) -> (D,)."""
    axes = _candidate_axes(a, b)
    proj_a = a.vertices @ axes.T  # (Va, N)
    proj_b = b.vertices @ axes.T  # (Vb, N)
    shift = dz[:, None] * axes[None, :, 2]  # (D, N)
    a_max = proj_a.max(axis=0) + shift
    a_min = proj_a.min(axis=0) + shift
    b_max = proj_b.max(axis=0)
    b_min = proj_b.min(axis=0)
    overlap = np.minimum(a_max - b_min, b_max - a_min)  # (D, N)
    return overlap.min(axis=1)


def pair_penetration(a: np.ndarray, b: np.ndarray) -> float:
    """Penetration depth (m) between the convex hulls of vertex sets a (Va, 3) and b (Vb, 3).

    Positive: the hulls overlap, and this is the smallest translation that separates them.
    Zero: touching. Negative: separated, and minus the value is a lower bound on their distance.
    """
    return float(_penetration_along_path(_as_axes(a), _as_axes(b), np.zeros(1))[0])


@dataclasses.dataclass(frozen=True)
class InsertionOverlap:
    """The worst piece overlap along the insertion path, and where it happens."""

    worst: float  # m, max over dz and pairs (<= 0: no overlap anywhere)
    worst_dz: float  # m, plug lift at the worst overlap
    worst_plug_piece: int
    worst_socket_piece: int
    dz: np.ndarray  # (D,) plug lifts sampled
    per_dz: np.ndarray  # (D,) worst pair penetration at each lift
    per_pair: np.ndarray  # (P, S) worst penetration of each plug/socket pair over the path


def insertion_overlap_details(
    plug_pieces, socket_pieces, insertion_depth: float, n_samples: int = 20
) -> InsertionOverlap:
    """Pair penetrations with the plug lifted by dz in linspace(0, insertion_depth, n_samples).

    Pieces are (V, 3) vertex arrays (or HullAxes) in the task frame, plug at its assembled pose.
    Pairs whose bounding boxes stay apart over the whole path are skipped (their value is the
    box gap, a lower bound on the separation, negative).
    """
    plug = [_as_axes(p) for p in plug_pieces]
    socket = [_as_axes(s) for s in socket_pieces]
    dz = np.linspace(0.0, float(insertion_depth), int(n_samples)) if n_samples > 1 else np.zeros(1)
    per = np.full((len(plug), len(socket), len(dz)), -np.inf)
    for i, p in enumerate(plug):
        p_lo, p_hi = p.vertices.min(axis=0), p.vertices.max(axis=0)
        # The swept box of the plug piece over the path.
        sweep_lo = p_lo + np.array([0.0, 0.0, dz.min()])
        sweep_hi = p_hi + np.array([0.0, 0.0, dz.max()])
        for j, s in enumerate(socket):
            s_lo, s_hi = s.vertices.min(axis=0), s.vertices.max(axis=0)
            gap = np.maximum(s_lo - sweep_hi, sweep_lo - s_hi).max()
            if gap > 0:
                per[i, j] = -gap
                continue
            per[i, j] = _penetration_along_path(p, s, dz)
    if per.size == 0:
        none = np.full(len(dz), -np.inf)
        return InsertionOverlap(-np.inf, 0.0, -1, -1, dz, none, per.max(axis=2, initial=-np.inf))
    flat = int(np.argmax(per))
    i, j, k = np.unravel_index(flat, per.shape)
    return InsertionOverlap(
        worst=float(per[i, j, k]),
        worst_dz=float(dz[k]),
        worst_plug_piece=int(i),
        worst_socket_piece=int(j),
        dz=dz,
        per_dz=per.max(axis=(0, 1)),
        per_pair=per.max(axis=2),
    )


def insertion_overlap(
    plug_pieces, socket_pieces, insertion_depth: float, n_samples: int = 20
) -> float:
    """Max pair penetration (m) between plug and socket pieces along the insertion path.

    The plug is translated by dz in linspace(0, insertion_depth, n_samples) along +z from the
    assembled pose; <= 0 means the hole stays open everywhere on the path.
    """
    return insertion_overlap_details(plug_pieces, socket_pieces, insertion_depth, n_samples).worst
