"""Carving plug and socket hulls around the insertion path, from samples of the real surface.

A coacd hull of a socket region bridges the hole wherever the hole's concavity is under coacd's
threshold, so it overlaps the plug by up to a few mm (and a plug hull can bridge a groove that a
socket rib runs in). A single plane cut through such a hull either keeps the bridge or throws
real wall away. Here a hull that overlaps a convex obstacle Q (on the socket side: the volume a
plug piece sweeps on its way out; on the plug side: a cluster of real socket samples inside the
plug piece's sweep, swept down) is rebuilt from the real surface samples it holds instead:

1. split: each sample goes to the face of Q it lies farthest outside of (samples of a face few
   share join a shared face they also clear); a sample more than `tolerance` inside every face
   (real material inside the other part's path) is dropped, and shows up as hole opening;
2. thicken: each sample is copied into the hull's material, moving only farther outside its
   face (at most THICKNESS), so pieces have volume behind the wall;
3. merge: groups are merged greedily (least hull growth first) while the merged hull still
   overlaps every Q by at most `tolerance`, which for a round hole leaves about as many pieces
   around the hole as its curvature needs;
4. simplify to at most 32 of each hull's own vertices (a subset: it only shrinks), favouring
   vertices near the other part's path and halving a piece that would still lose more than
   half the tolerance of the fit (simplify_for_fit).

Every piece is the hull of points that are each at most `tolerance` inside one face of each Q,
all on the same face, so by that face's axis it overlaps Q by at most `tolerance`: the carved
pieces keep the hole open by construction and cover every real sample of the hull except the
dropped ones. keep_hole_open runs both sides, the piece budgets and caps, and the cut-based
decompose.open_hole as a last resort (a no-op when carving succeeded).
"""

import dataclasses
import itertools
from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from srsa_jax.tasks.decompose import _hull, _inside, simplify_hull
from srsa_jax.tasks.overlap import HullAxes, _penetration_along_path, hull_axes

THICKNESS = 2e-3  # m, how far behind a carved wall a piece reaches (inside the coacd hull)
MIN_GROUP_POINTS = 4
# Pieces are kept at most this many vertices while carving and merging (the exact overlap test
# costs edges x edges); the final simplification takes them to 32.
WORK_VERTICES = 96
# m: real surface this close to the other part's path counts towards the hole opening.
NEAR_PATH = 3e-3
# m: only pieces whose bounding boxes come this close are tried as a merge.
NEIGHBOUR_GAP = 1e-3
# How much more a hull vertex near the other part's path counts in the last simplification.
FIT_WEIGHT = 10.0


@dataclasses.dataclass(frozen=True)
class Sweep:
    """One plug piece swept over the insertion path: a convex set Q."""

    axes: HullAxes
    equations: np.ndarray  # (F, 4) outward unit normal and offset: n . x + b <= 0 inside


@dataclasses.dataclass(frozen=True)
class Carving:
    pieces: tuple[np.ndarray, ...]  # each (V, 3), hull vertices, not yet simplified
    carved: int  # how many input pieces were rebuilt
    dropped_depth: float  # m, deepest real sample inside a plug sweep (0: none dropped)
    dropped_points: int

    @classmethod
    def of(cls, pieces, carved: int, dropped: list[np.ndarray]) -> "Carving":
        """From the pieces and the depths (each (K,)) of the samples each carving dropped."""
        depths = np.concatenate(dropped) if dropped else np.zeros(0)
        return cls(
            pieces=tuple(pieces),
            carved=carved,
            dropped_depth=float(depths.max()) if len(depths) else 0.0,
            dropped_points=int(len(depths)),
        )


def _hull_vertices(points: np.ndarray) -> np.ndarray | None:
    """Extreme points, or None when the points span no volume."""
    if len(points) < MIN_GROUP_POINTS:
        return None
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        return None
    if hull.volume <= 1e-13:
        return None
    return points[hull.vertices]


def make_sweeps(plug_pieces: Sequence[np.ndarray], lift: float) -> list[Sweep]:
    """Each plug piece (V, 3) swept by `lift` along +z."""
    sweeps = []
    for piece in plug_pieces:
        piece = np.asarray(piece, np.float64)
        points = np.concatenate([piece, piece + [0.0, 0.0, lift]])
        hull = _hull(points)
        verts = points[hull.vertices]
        sweeps.append(Sweep(hull_axes(verts), _dedup_planes(hull.equations)))
    return sweeps


def _dedup_planes(equations: np.ndarray) -> np.ndarray:
    """Qhull splits a planar face into triangles: keep one row per plane."""
    _, keep = np.unique(np.round(equations, 9), axis=0, return_index=True)
    return equations[np.sort(keep)]


def penetration(vertices: np.ndarray, sweep: Sweep) -> float:
    """Penetration depth (m) of the hull of `vertices` into the sweep."""
    return float(_penetration_along_path(hull_axes(vertices), sweep.axes, np.zeros(1))[0])


def clear_by_face(points: np.ndarray, sweep: Sweep, tolerance: float) -> bool:
    """Whether one face plane of the sweep has every point (N, 3) at most `tolerance` inside:
    a sufficient test for the overlap, cheap for many points."""
    signed = points @ sweep.equations[:, :3].T + sweep.equations[:, 3]
    return bool(signed.min(axis=0).max() >= -tolerance)


def _box_clear(vertices: np.ndarray, sweep: Sweep, margin: float) -> bool:
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    s = sweep.axes.vertices
    return bool(np.any(lo - s.max(axis=0) > margin) or np.any(s.min(axis=0) - hi > margin))


def fits(vertices: np.ndarray, sweeps: Sequence[Sweep], tolerance: float) -> bool:
    """Whether the hull of `vertices` (V, 3) overlaps every sweep by at most `tolerance`
    (exact separating-axis test after the cheap ones)."""
    return all(
        _box_clear(vertices, s, tolerance)
        or clear_by_face(vertices, s, tolerance)
        or penetration(vertices, s) <= tolerance
        for s in sweeps
    )


def _reach(points: np.ndarray, directions: np.ndarray, equations: np.ndarray, cap: float):
    """How far each point (N, 3) can move along its direction (N, 3) and stay in the convex set
    {x: A x + b <= 0}; (N,), clipped to [0, cap]."""
    rate = directions @ equations[:, :3].T  # (N, F)
    slack = -(points @ equations[:, :3].T + equations[:, 3])  # (N, F), >= 0 inside
    with np.errstate(divide="ignore", invalid="ignore"):
        limit = np.where(rate > 1e-12, slack / rate, np.inf)
    return np.clip(limit.min(axis=1), 0.0, cap)


def _split(
    points: np.ndarray, sweep: Sweep, tolerance: float
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray]:
    """Group points (N, 3) by the face of the sweep they are farthest outside of.

    Returns ([(member indices, face outward normal)], dropped depths): the depths of the points
    more than `tolerance` inside every face.
    """
    eq = sweep.equations
    signed = points @ eq[:, :3].T + eq[:, 3]  # (N, F), > 0 outside the face
    best = signed.argmax(axis=1)
    outside = signed.max(axis=1)
    keep = outside >= -tolerance
    # A face that a few samples alone lie farthest outside of would give a piece of no volume:
    # those samples go to the best face that many samples share, when they clear it too.
    faces, counts = np.unique(best[keep], return_counts=True)
    big = faces[counts >= MIN_GROUP_POINTS]
    small = keep & ~np.isin(best, big)
    if len(big) and small.any():
        on_big = signed[np.ix_(np.flatnonzero(small), big)]
        fits_big = on_big.max(axis=1) >= -tolerance
        rows = np.flatnonzero(small)[fits_big]
        best[rows] = big[on_big[fits_big].argmax(axis=1)]
    parts = [(np.flatnonzero(keep & (best == f)), eq[f, :3]) for f in np.unique(best[keep])]
    return parts, -outside[~keep]


THICKEN_FACTORS = (1.0, 0.5, 0.25, 0.1, 0.03, 0.0)


def _thicken_direction(points: np.ndarray, normal: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Unit directions (N, 3) to thicken surface samples along: towards the piece's centre
    (into the material), less any component against the face's outward normal, so a sample
    only moves farther outside that face; the normal itself where little is left."""
    towards = centre - points
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
    along = towards @ normal
    direction = towards - np.minimum(along, 0.0)[:, None] * normal
    length = np.linalg.norm(direction, axis=1, keepdims=True)
    return np.where(length > 0.1, direction / np.maximum(length, 1e-12), normal)


def carve_piece(
    piece: np.ndarray,
    points: np.ndarray,
    sweeps: Sequence[Sweep],
    tolerance: float,
    thickness: float = THICKNESS,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Convex pieces that cover the real surface samples `points` (N, 3) held by `piece`
    (V, 3) and overlap every sweep by at most `tolerance`; (pieces as hull vertices, depths of
    the dropped real samples)."""
    piece_eq = _hull(piece).equations
    centre = piece.mean(axis=0)
    conflicts = [s for s in sweeps if not fits(piece, [s], tolerance)]
    inside = points[_inside(points, piece, 1e-6)]
    # A group: real samples (M, 3) and each one's thickening offset (M, 3), away from the face
    # of the last sweep that split it.
    groups = [(inside, np.zeros_like(inside), np.zeros_like(inside))]
    dropped: list[np.ndarray] = []
    for sweep in conflicts:
        next_groups = []
        for group, offsets, alt in groups:
            if len(group) < MIN_GROUP_POINTS:
                continue
            if _box_clear(group, sweep, tolerance) or clear_by_face(group, sweep, tolerance):
                next_groups.append((group, offsets, alt))
                continue
            parts, lost = _split(group, sweep, tolerance)
            dropped.append(lost)
            for members, normal in parts:
                part = group[members]
                direction = _thicken_direction(part, normal, centre)
                reach = _reach(part, direction, piece_eq, thickness)[:, None]
                normals = np.broadcast_to(normal, part.shape)
                alt_reach = _reach(part, normals, piece_eq, thickness)[:, None]
                next_groups.append((part, direction * reach, normals * alt_reach))
        groups = next_groups
    hulls = []
    for group, offsets, alt in groups:
        # A thickening for one sweep can reach into another: try the other direction, shorter.
        for factor, shift in itertools.product(THICKEN_FACTORS, (offsets, alt)):
            verts = _hull_vertices(np.concatenate([group, group + factor * shift]))
            if verts is not None and all(
                _box_clear(verts, s, tolerance) or clear_by_face(verts, s, tolerance)
                for s in conflicts
            ):
                hulls.append(simplify_hull(verts, WORK_VERTICES).vertices)
                break
    merged = merge_groups(hulls, conflicts, tolerance)
    lost = np.concatenate(dropped) if dropped else np.zeros(0)
    return merged, lost


def merge_groups(
    hulls: list[np.ndarray], sweeps: Sequence[Sweep], tolerance: float
) -> list[np.ndarray]:
    """Greedily merge convex pieces (hull vertices) while the merged hull overlaps no sweep by
    more than `tolerance`."""
    return greedy_merge(hulls, lambda v: fits(v, sweeps, tolerance), budget=1)


def _boxes_near(a: np.ndarray, b: np.ndarray, gap: float) -> bool:
    return bool(
        np.all(a.min(axis=0) - b.max(axis=0) <= gap)
        and np.all(b.min(axis=0) - a.max(axis=0) <= gap)
    )


def greedy_merge(
    pieces: Sequence[np.ndarray],
    accept: Callable[[np.ndarray], bool],
    budget: int,
    gap: float = NEIGHBOUR_GAP,
) -> list[np.ndarray]:
    """Merge neighbouring pieces (bounding boxes within `gap`) pairwise, the pair whose hull
    grows least past their own volumes first, until at most `budget` remain or no merged hull
    passes `accept` (hull vertices -> bool). A merged hull covers both pieces, so no real
    surface is lost; it may fill a gap of the part away from the other part's path. The
    acceptance test runs lazily, in growth order, at most once per pair."""
    store = {k: np.asarray(p, np.float64) for k, p in enumerate(pieces)}
    vol = {k: _hull(p).volume for k, p in store.items()}
    growth: dict[tuple[int, int], float] = {}
    verdict: dict[tuple[int, int], np.ndarray | None] = {}

    def add_pairs(new: int) -> None:
        for other in store:
            if other != new and _boxes_near(store[new], store[other], gap):
                key = (min(new, other), max(new, other))
                joined = np.concatenate([store[key[0]], store[key[1]]])
                growth[key] = _hull(joined).volume - vol[key[0]] - vol[key[1]]

    for k in list(store):
        add_pairs(k)
    next_id = len(store)
    while len(store) > budget and growth:
        merged = None
        for key in sorted(growth, key=growth.get):
            if key not in verdict:
                joined = _hull_vertices(np.concatenate([store[key[0]], store[key[1]]]))
                if joined is not None:
                    joined = simplify_hull(joined, WORK_VERTICES).vertices
                verdict[key] = joined if joined is not None and accept(joined) else None
            if verdict[key] is not None:
                merged = key
                break
        if merged is None:
            break
        joined = verdict[merged]
        for k in merged:
            del store[k]
        growth = {key: g for key, g in growth.items() if not set(key) & set(merged)}
        store[next_id], vol[next_id] = joined, _hull(joined).volume
        add_pairs(next_id)
        next_id += 1
    return [store[k] for k in sorted(store)]


def carve_socket(
    socket_pieces: Sequence[np.ndarray],
    plug_pieces: Sequence[np.ndarray],
    insertion_depth: float,
    socket_points: np.ndarray,
    tolerance: float = 2e-4,
    thickness: float = THICKNESS,
) -> Carving:
    """Rebuild every socket piece that overlaps a plug piece's insertion sweep by more than
    `tolerance` from the real socket samples (N, 3) it holds; keep the others as they are."""
    sweeps = make_sweeps(plug_pieces, insertion_depth)
    out: list[np.ndarray] = []
    lost: list[np.ndarray] = []
    carved = 0
    for piece in socket_pieces:
        piece = np.asarray(piece, np.float64)
        if fits(piece, sweeps, tolerance):
            out.append(piece)
            continue
        carved += 1
        parts, dropped = carve_piece(piece, socket_points, sweeps, tolerance, thickness)
        out.extend(parts)
        lost.append(dropped)
    return Carving.of(out, carved, lost)


def merge_to_budget(
    pieces: Sequence[np.ndarray], accept: Callable[[np.ndarray], bool], budget: int
) -> list[np.ndarray]:
    """greedy_merge down to `budget` pieces (what is left when no merge passes `accept`)."""
    if len(pieces) <= budget:
        return [np.asarray(p, np.float64) for p in pieces]
    return greedy_merge(pieces, accept, budget)


# ---------------------------------------------------------------------------------------------
# The plug side: a plug hull that bulges into the real socket


def _clusters(points: np.ndarray, radius: float) -> list[np.ndarray]:
    """Connected groups of points (N, 3) closer than `radius`; list of index arrays."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(points), len(points))
    )
    count, labels = connected_components(graph, directed=False)
    return [np.flatnonzero(labels == k) for k in range(count)]


def _obstacle(points: np.ndarray, lift: float) -> Sweep | None:
    """The socket points (N, 3) as seen from the plug over its path: their hull swept down."""
    both = np.concatenate([points, points - [0.0, 0.0, lift]])
    verts = _hull_vertices(both)
    if verts is None:
        return None
    verts = simplify_hull(verts, WORK_VERTICES).vertices
    hull = _hull(verts)
    return Sweep(hull_axes(verts), _dedup_planes(hull.equations))


def sweep_holds_no_points(
    piece: np.ndarray, lift: float, points: np.ndarray, tolerance: float
) -> bool:
    """Whether no point (N, 3) lies more than `tolerance` inside the piece (V, 3) swept by
    `lift` along +z."""
    swept = np.concatenate([piece, piece + [0.0, 0.0, lift]])
    lo, hi = swept.min(axis=0) + tolerance, swept.max(axis=0) - tolerance
    near = points[np.all((points >= lo) & (points <= hi), axis=1)]
    if len(near) == 0:
        return True
    eq = _hull(swept).equations
    return bool((near @ eq[:, :3].T + eq[:, 3]).max(axis=1).min() >= -tolerance)


def socket_obstacles(
    piece: np.ndarray,
    socket_points: np.ndarray,
    plug_points: np.ndarray,
    lift: float,
    tolerance: float,
    radius: float = 1e-3,
    min_points: int = 8,
) -> list[Sweep]:
    """Convex obstacles for one plug piece (V, 3): the real socket samples (N, 3) more than
    `tolerance` inside the piece's insertion sweep, in connected clusters, each cluster's hull
    swept down by `lift`. A cluster whose obstacle would swallow real plug samples (M, 3) is
    halved along its longest extent until it does not (or is too small to matter)."""
    swept = np.concatenate([piece, piece + [0.0, 0.0, lift]])
    eq = _hull(swept).equations
    lo, hi = swept.min(axis=0), swept.max(axis=0)
    near = np.all((socket_points >= lo) & (socket_points <= hi), axis=1)
    candidates = socket_points[near]
    depth = -(candidates @ eq[:, :3].T + eq[:, 3]).max(axis=1)
    conflict = candidates[depth > tolerance]
    if len(conflict) == 0:
        return []
    plug_near = plug_points[_inside(plug_points, swept, tolerance)]
    todo = [conflict[idx] for idx in _clusters(conflict, radius)]
    out = []
    while todo:
        cluster = todo.pop()
        obstacle = _obstacle(cluster, lift)
        if obstacle is None:
            continue
        swallowed = (
            -(plug_near @ obstacle.equations[:, :3].T + obstacle.equations[:, 3]).max(axis=1)
            > tolerance
        )
        if not swallowed.any() or len(cluster) < 2 * min_points:
            out.append(obstacle)
            continue
        axis = int(np.argmax(np.ptp(cluster, axis=0)))
        cut = np.median(cluster[:, axis])
        todo += [cluster[cluster[:, axis] <= cut], cluster[cluster[:, axis] > cut]]
    return out


def carve_plug(
    plug_pieces: Sequence[np.ndarray],
    socket_points: np.ndarray,
    plug_points: np.ndarray,
    insertion_depth: float,
    tolerance: float = 2e-4,
    budget: int = 8,
) -> Carving:
    """Rebuild the plug pieces whose insertion sweep holds real socket samples more than
    `tolerance` deep, from the real plug samples they hold, around those samples (as convex
    obstacles); then merge down to `budget` pieces while every obstacle stays clear."""
    out: list[np.ndarray] = []
    lost: list[np.ndarray] = []
    carved = 0
    for piece in plug_pieces:
        piece = np.asarray(piece, np.float64)
        obstacles = socket_obstacles(piece, socket_points, plug_points, insertion_depth, tolerance)
        if not obstacles:
            out.append(piece)
            continue
        carved += 1
        parts, dropped = carve_piece(piece, plug_points, obstacles, tolerance)
        out.extend(parts)
        lost.append(dropped)
    if len(out) > budget:
        # Any two plug pieces may merge (the test is exact on the samples): the plug is small.
        out = greedy_merge(
            out,
            lambda v: sweep_holds_no_points(v, insertion_depth, socket_points, tolerance),
            budget,
            gap=np.inf,
        )
    return Carving.of(out, carved, lost)


# ---------------------------------------------------------------------------------------------
# Both sides


def near_path(
    points: np.ndarray, other: np.ndarray, lift: float, radius: float, cell: float = 5e-4
) -> np.ndarray:
    """Which points (N, 3) lie within about `radius` of the volume the samples `other` (M, 3)
    sweep when moved by `lift` along z (negative: down); (N,) bool.

    On an xy grid of `cell`, each column of `other` spans [lowest, highest] z; the span is
    extended by the lift and by `radius`, and dilated by `radius` in xy (a superset of the
    true neighbourhood: it treats each column as solid between its extremes).
    """
    from scipy import ndimage

    lo = np.minimum(points.min(axis=0), other.min(axis=0))[:2] - 2 * radius
    hi = np.maximum(points.max(axis=0), other.max(axis=0))[:2] + 2 * radius
    shape = tuple(np.ceil((hi - lo) / cell).astype(int) + 1)

    def cells(xyz):
        ij = np.floor((xyz[:, :2] - lo) / cell).astype(np.int64)
        return ij[:, 0] * shape[1] + ij[:, 1]

    top = np.full(shape[0] * shape[1], -np.inf)
    bottom = np.full(shape[0] * shape[1], np.inf)
    np.maximum.at(top, cells(other), other[:, 2] + max(lift, 0.0))
    np.minimum.at(bottom, cells(other), other[:, 2] + min(lift, 0.0))
    k = int(np.ceil(radius / cell))
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    disc = (xx**2 + yy**2) <= (radius / cell) ** 2 + 1
    top = ndimage.maximum_filter(top.reshape(shape), footprint=disc, cval=-np.inf).ravel()
    bottom = ndimage.minimum_filter(bottom.reshape(shape), footprint=disc, cval=np.inf).ravel()
    at = cells(points)
    return (points[:, 2] >= bottom[at] - radius) & (points[:, 2] <= top[at] + radius)


def simplify_for_fit(
    piece: np.ndarray,
    fit_points: np.ndarray,
    other_points: np.ndarray,
    lift: float,
    tolerance: float,
    max_vertices: int = 32,
    splits: int = 2,
) -> list[np.ndarray]:
    """The piece (V, 3) as one or more hulls of at most `max_vertices` of its vertices, keeping
    the real samples near the fit (`fit_points`, (N, 3)) within `tolerance` when it can.

    Tries the plain greedy subset and one that favours vertices near the other part's path
    (`other_points` swept by `lift`); when both lose more than `tolerance` of the fit, halves
    the piece across its longest extent (up to `splits` times) and simplifies the halves.
    """
    from srsa_jax.tasks.decompose import _lost_depth, clip_piece

    piece = np.asarray(piece, np.float64)
    held = fit_points[_inside(fit_points, piece, 1e-6)] if len(fit_points) else fit_points
    near = near_path(piece, other_points, lift, 1e-3) if len(other_points) else None
    best, best_loss = None, np.inf
    for weights in (None, None if near is None else 1.0 + FIT_WEIGHT * near):
        simple = simplify_hull(piece, max_vertices, weights).vertices
        loss = _lost_depth([piece], [simple], held) if len(held) else 0.0
        if loss < best_loss:
            best, best_loss = simple, loss
        if loss <= tolerance / 2:
            break
    if best_loss <= tolerance / 2 or splits == 0:
        return [best]
    # Halve where it helps most: across x, y or z, whichever leaves the halves' worst loss least
    # (a tall cylinder needs a vertical cut, not one across its height).
    choice, choice_loss = None, np.inf
    for k in range(3):
        axis = np.zeros(3)
        axis[k] = 1.0
        middle = float(np.median(piece @ axis))
        halves = [clip_piece(piece, axis, middle), clip_piece(piece, -axis, -middle)]
        if any(h is None for h in halves):
            continue
        loss = 0.0
        for h in halves:
            inner = held[_inside(held, h, 1e-6)] if len(held) else held
            if len(inner):
                loss = max(loss, _lost_depth([h], [simplify_hull(h, max_vertices).vertices], inner))
        if loss < choice_loss:
            choice, choice_loss = halves, loss
    if choice is None:
        return [best]
    return [
        v
        for h in choice
        for v in simplify_for_fit(
            h, fit_points, other_points, lift, tolerance, max_vertices, splits - 1
        )
    ]


def _any(vertices: np.ndarray) -> bool:
    return True


def _simplify_all(pieces, fit_points, other_points, lift, tolerance, max_vertices, cap):
    """simplify_for_fit of every piece, halving at most 3 times, fewer when that would pass
    `cap` pieces."""
    for splits in (3, 2, 1):
        out = [
            v
            for p in pieces
            for v in simplify_for_fit(
                p, fit_points, other_points, lift, tolerance, max_vertices, splits
            )
        ]
        if len(out) <= cap:
            return out
    return [
        v
        for p in pieces
        for v in simplify_for_fit(p, fit_points, other_points, lift, tolerance, max_vertices, 0)
    ]


def keep_hole_open(
    plug_pieces: Sequence[np.ndarray],
    socket_pieces: Sequence[np.ndarray],
    insertion_depth: float,
    socket_points: np.ndarray,
    plug_points: np.ndarray,
    tolerance: float = 2e-4,
    max_plug_pieces: int = 8,
    max_socket_pieces: int = 24,
    max_vertices: int = 32,
    hard_plug_pieces: int = 16,
    hard_socket_pieces: int = 32,
):
    """Plug and socket pieces that overlap by at most `tolerance` along the insertion path.

    The plug first (its hulls must not bulge into the real socket, or the socket would have to
    give up real wall), then the socket around the carved plug's sweeps, then both merged to
    their budgets and simplified to `max_vertices`; the cut-based open_hole last, which leaves
    clean pieces as they are and otherwise cuts what carving could not fix. Returns a
    decompose.HoleOpening whose `opening` is how deep real surface covered by the input pieces
    lies outside every output piece (plug and socket).
    """
    from srsa_jax.tasks.decompose import HoleOpening, _lost_depth, open_hole
    from srsa_jax.tasks.overlap import insertion_overlap_details

    before = insertion_overlap_details(plug_pieces, socket_pieces, insertion_depth).worst
    plug = carve_plug(
        plug_pieces, socket_points, plug_points, insertion_depth, tolerance, max_plug_pieces
    )
    # A plug carved away entirely (its samples all inside socket material) keeps its hulls.
    carved_plugs = list(plug.pieces or plug_pieces)
    if len(carved_plugs) > hard_plug_pieces:
        # Too many to simulate: merge regardless, and let the cuts below pay for it.
        carved_plugs = greedy_merge(carved_plugs, _any, hard_plug_pieces, gap=np.inf)
    plug_fit = plug_points[near_path(plug_points, socket_points, -insertion_depth, NEAR_PATH)]
    plugs = _simplify_all(
        carved_plugs,
        plug_fit,
        socket_points,
        -insertion_depth,
        tolerance,
        max_vertices,
        hard_plug_pieces,
    )
    socket = carve_socket(socket_pieces, plugs, insertion_depth, socket_points, tolerance)
    sweeps = make_sweeps(plugs, insertion_depth)
    merged = merge_to_budget(socket.pieces, lambda v: fits(v, sweeps, tolerance), max_socket_pieces)
    if len(merged) > hard_socket_pieces:
        merged = greedy_merge(merged, _any, hard_socket_pieces, gap=np.inf)
    fit_points = socket_points[near_path(socket_points, plug_points, insertion_depth, NEAR_PATH)]
    sockets = _simplify_all(
        merged,
        fit_points,
        plug_points,
        insertion_depth,
        tolerance,
        max_vertices,
        hard_socket_pieces,
    )
    cut = open_hole(
        plugs,
        sockets,
        insertion_depth,
        tolerance,
        socket_points=socket_points,
        plug_points=plug_points,
        max_socket_pieces=max(max_socket_pieces, len(sockets)),
    )
    # The fit: real surface near the other part's path (the hole's walls, floor and rim; the
    # plug's sides and tip), not the outside of the socket or the plug's top.
    socket_near = near_path(socket_points, plug_points, insertion_depth, NEAR_PATH)
    plug_near = near_path(plug_points, socket_points, -insertion_depth, NEAR_PATH)
    opening = max(
        _lost_depth(socket_pieces, cut.socket_pieces, socket_points[socket_near]),
        _lost_depth(plug_pieces, cut.plug_pieces, plug_points[plug_near]),
    )
    surface_loss = max(
        _lost_depth(socket_pieces, cut.socket_pieces, socket_points),
        _lost_depth(plug_pieces, cut.plug_pieces, plug_points),
    )
    return HoleOpening(
        plug_pieces=cut.plug_pieces,
        socket_pieces=cut.socket_pieces,
        opening=opening,
        deepest_cut=cut.deepest_cut,
        cuts=plug.carved + socket.carved + cut.cuts,
        plug_cuts=plug.carved + cut.plug_cuts,
        removed_pieces=cut.removed_pieces,
        overlap_before=before,
        overlap_after=cut.overlap_after,
        surface_loss=surface_loss,
    )
