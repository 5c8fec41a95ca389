"""Convex decomposition for MJX: coacd in worker processes, hull simplification, hole opening.

coacd 1.0.14 can abort the whole process (`std::logic_error: unexpected code path was hit`), so
every call runs in a spawned child process; a crashed or timed-out child moves on to the next
settings in the attempt list and, when all fail, to a slab fallback (with a warning). Without
coacd installed, or when a child dies before it takes its work, it is an error, not a fallback.

MJX collides mesh pairs as convex hulls and wants at most 32 vertices per hull, so each hull is
reduced to a subset of its own vertices: the hull of a subset lies inside the original hull, so
simplification only shrinks pieces, which cannot close a hole (it can only loosen the fit).
"""

import dataclasses
import importlib.util
import json
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

from srsa_jax.errors import SrsaError
from srsa_jax.io import READ_ERRORS, atomic_save_npz, atomic_write_json
from srsa_jax.paths import cache_dir
from srsa_jax.tasks.meshio import content_hash
from srsa_jax.tasks.overlap import insertion_overlap_details

MAX_PIECE_VERTICES = 32
# Bump when the decomposition code changes what it returns: it is part of the cache key.
DECOMPOSE_VERSION = "3"


class WorkerCrashed(RuntimeError):
    """A child process died (abort, segfault, timeout) or raised."""


class WorkerNotStarted(SrsaError):
    """A child process died before it took its work (not a coacd failure: no retry helps)."""


@dataclasses.dataclass(frozen=True)
class CoacdSettings:
    """The coacd.run_coacd arguments one attempt uses."""

    threshold: float = 0.08
    max_convex_hull: int = 16
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 30
    resolution: int = 400
    mcts_nodes: int = 6
    mcts_iterations: int = 20
    mcts_max_depth: int = 2
    seed: int = 0

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def attempt_schedule(max_pieces: int, watertight: bool = True) -> tuple[CoacdSettings, ...]:
    """Settings tried in order after a crash.

    A watertight mesh goes in as it is (preprocess "off"): coacd's voxel remeshing moves the
    surface by up to a voxel (0.4 mm on a 40 mm plug at resolution 30), which would make the
    pieces bulge into the fit. Retries change preprocessing, seed and threshold (the 1.0.14 abort
    depends on all of them).
    """
    first = "off" if watertight else "auto"
    return (
        CoacdSettings(max_convex_hull=max_pieces, preprocess_mode=first),
        CoacdSettings(
            max_convex_hull=max_pieces, preprocess_mode="auto", seed=1, preprocess_resolution=50
        ),
        CoacdSettings(
            threshold=0.12,
            max_convex_hull=max(2, max_pieces // 2),
            preprocess_mode="on",
            resolution=600,
            seed=2,
        ),
    )


# ---------------------------------------------------------------------------------------------
# Worker processes


def _exit_with_parent(parent_pid: int) -> None:
    """Watchdog thread body: end this worker when the process that started it is gone."""
    while True:
        time.sleep(2.0)
        if os.getppid() != parent_pid:
            os._exit(3)


def _child_main(conn, parent_pid: int) -> None:
    import threading

    threading.Thread(target=_exit_with_parent, args=(parent_pid,), daemon=True).start()
    try:
        fn, args = conn.recv()
        conn.send(("ok", fn(*args)))
    except BaseException:  # report any failure to the parent instead of dying silently
        conn.send(("error", traceback.format_exc(limit=4)))
    finally:
        conn.close()


def run_isolated(fn: Callable, *args: Any, timeout_s: float | None = 600.0) -> Any:
    """fn(*args) in a fresh spawned process; WorkerCrashed if it aborts, raises or times out,
    WorkerNotStarted if it dies before it takes the work.

    fn must be importable (a module-level function) and its arguments and result picklable.
    """
    name = getattr(fn, "__name__", fn)
    ctx = multiprocessing.get_context("spawn")
    parent_conn, child_conn = ctx.Pipe()
    proc = ctx.Process(target=_child_main, args=(child_conn, os.getpid()), daemon=False)
    proc.start()
    child_conn.close()
    try:
        # The work goes through our pipe, not Process's arguments: multiprocessing blocks forever
        # writing large arguments to a child that died at start; our pipe breaks instead.
        try:
            parent_conn.send((fn, args))
        except OSError as err:
            proc.join(5.0)
            raise WorkerNotStarted(
                f"a {name} worker process died at start (exit code {proc.exitcode}); a script that "
                'builds tasks when imported needs an `if __name__ == "__main__":` guard'
            ) from err
        if not parent_conn.poll(timeout_s):
            raise WorkerCrashed(f"{name} timed out after {timeout_s} s")
        try:
            status, payload = parent_conn.recv()
        except EOFError as err:
            proc.join(5.0)
            raise WorkerCrashed(f"{name} worker died (exit code {proc.exitcode})") from err
    finally:
        if proc.is_alive():
            proc.join(1.0)
        if proc.is_alive():
            proc.kill()
            proc.join()
        parent_conn.close()
    if status != "ok":
        raise WorkerCrashed(f"{name} raised: {payload.strip()}")
    return payload


def coacd_hulls(vertices: np.ndarray, faces: np.ndarray, settings: CoacdSettings) -> list:
    """Run coacd (in the calling process: call it through run_isolated); list of (V, 3) arrays."""
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64)),
        threshold=settings.threshold,
        max_convex_hull=settings.max_convex_hull,
        preprocess_mode=settings.preprocess_mode,
        preprocess_resolution=settings.preprocess_resolution,
        resolution=settings.resolution,
        mcts_nodes=settings.mcts_nodes,
        mcts_iterations=settings.mcts_iterations,
        mcts_max_depth=settings.mcts_max_depth,
        seed=settings.seed,
    )
    return [np.asarray(v, np.float64) for v, _ in parts]


# ---------------------------------------------------------------------------------------------
# Hull geometry


def _hull(points: np.ndarray) -> ConvexHull:
    try:
        return ConvexHull(points)
    except QhullError:
        return ConvexHull(points, qhull_options="QJ")


def hull_vertices(points: np.ndarray) -> np.ndarray:
    """The extreme points of a point set; (N, 3) -> (V, 3)."""
    return np.asarray(points, np.float64)[_hull(points).vertices]


@dataclasses.dataclass(frozen=True)
class SimplifiedHull:
    vertices: np.ndarray  # (<= max_vertices, 3), a subset of the input hull's vertices
    max_shrink: float  # m, largest distance of a dropped vertex outside the kept hull
    volume_ratio: float  # kept volume / original volume


def simplify_hull(
    points: np.ndarray, max_vertices: int = MAX_PIECE_VERTICES, weights: np.ndarray | None = None
) -> SimplifiedHull:
    """Greedy vertex subset of the hull of `points` with at most `max_vertices` vertices.

    Starts from the extreme points along the axes and diagonals, then repeatedly adds the vertex
    farthest outside the current hull, so the kept hull tracks the support extent in every
    direction. The result lies inside the original hull (a subset's hull always does).
    `weights` (N,), one per point, scale how far outside a vertex counts when choosing the next
    one (where the fit matters, a vertex is kept sooner); max_shrink stays unweighted.
    """
    points = np.asarray(points, np.float64)
    hull_ids = _hull(points).vertices
    verts = points[hull_ids]
    vertex_weights = np.ones(len(verts)) if weights is None else np.asarray(weights)[hull_ids]
    original_volume = _hull(verts).volume
    if len(verts) <= max_vertices:
        return SimplifiedHull(verts, 0.0, 1.0)
    centred = verts - verts.mean(axis=0)
    seed_dirs = np.array(
        [[1, 0, 0], [0, 1, 0], [0, 0, 1]] + [[sx, sy, 1] for sx in (-1, 1) for sy in (-1, 1)],
        float,
    )
    chosen: list[int] = []
    for d in np.concatenate([seed_dirs, -seed_dirs]):
        for idx in (int(np.argmax(centred @ d)),):
            if idx not in chosen:
                chosen.append(idx)
    chosen = chosen[: max(4, min(len(chosen), max_vertices))]
    max_out = np.inf
    while True:
        hull = _hull(verts[chosen])
        outside = verts @ hull.equations[:, :3].T + hull.equations[:, 3]  # (V, F)
        dist = outside.max(axis=1)
        dist[chosen] = -np.inf
        max_out = max(float(dist.max()), 0.0)
        if len(chosen) >= max_vertices or max_out <= 1e-9:
            break
        chosen.append(int(np.argmax(np.where(dist > 0, dist * vertex_weights, dist))))
    kept = verts[sorted(chosen)]
    kept = kept[_hull(kept).vertices]
    return SimplifiedHull(kept, max_out, float(_hull(kept).volume / original_volume))


def clip_piece(vertices: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray | None:
    """The part of a convex piece with normal . x <= offset; None if (almost) nothing is left."""
    normal = np.asarray(normal, np.float64)
    proj = vertices @ normal
    if proj.max() <= offset:
        return vertices
    if proj.min() >= offset - 1e-6:
        return None
    hull = _hull(vertices)
    halfspaces = np.concatenate([hull.equations, np.append(normal, -offset)[None]], axis=0)
    interior = _chebyshev_centre(halfspaces)
    if interior is None:
        return None
    try:
        clipped = HalfspaceIntersection(halfspaces, interior).intersections
    except (QhullError, ValueError):
        return None
    if len(clipped) < 4:
        return None
    try:
        return hull_vertices(clipped)
    except (QhullError, ValueError):
        return None


def _chebyshev_centre(halfspaces: np.ndarray) -> np.ndarray | None:
    """A point strictly inside {x: A x + b <= 0}, or None if the region is (nearly) empty."""
    from scipy.optimize import linprog

    a, b = halfspaces[:, :3], halfspaces[:, 3]
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    res = linprog(
        c=[0.0, 0.0, 0.0, -1.0],
        A_ub=np.hstack([a, norms]),
        b_ub=-b,
        bounds=[(None, None)] * 3 + [(0.0, None)],
        method="highs",
    )
    if not res.success or res.x[3] < 1e-7:
        return None
    return res.x[:3]


def piece_volume(vertices: np.ndarray) -> float:
    try:
        return float(_hull(vertices).volume)
    except (QhullError, ValueError):
        return 0.0


# ---------------------------------------------------------------------------------------------
# Decomposition with retries


@dataclasses.dataclass(frozen=True)
class Decomposition:
    pieces: tuple[np.ndarray, ...]  # each (<= 32, 3)
    method: str  # "coacd" or "slab-fallback"
    settings: dict | None  # the coacd settings that produced the pieces
    attempts: tuple[str, ...]  # one line per failed attempt
    max_shrink: float  # m, worst simplification shrink over the pieces
    seconds: float


def slab_pieces(mesh: trimesh.Trimesh, cells: int = 3, samples: int = 20_000) -> list[np.ndarray]:
    """Fallback without coacd: hulls of the surface points in each of cells x cells xy columns."""
    points, _ = trimesh.sample.sample_surface(mesh, samples, seed=0)
    points = np.concatenate([mesh.vertices, points])
    lo, hi = mesh.bounds
    ij = np.floor((points[:, :2] - lo[:2]) / np.maximum(hi[:2] - lo[:2], 1e-12) * cells)
    ij = np.clip(ij.astype(int), 0, cells - 1)
    pieces = []
    for cell in np.unique(ij[:, 0] * cells + ij[:, 1]):
        members = points[ij[:, 0] * cells + ij[:, 1] == cell]
        if len(members) >= 4 and piece_volume(members) > 0:
            pieces.append(hull_vertices(members))
    return pieces or [hull_vertices(mesh.vertices)]


def _merge_smallest(pieces: list[np.ndarray], max_pieces: int) -> list[np.ndarray]:
    """Drop the smallest pieces beyond max_pieces (coacd's cap is usually met already)."""
    if len(pieces) <= max_pieces:
        return pieces
    order = np.argsort([-piece_volume(p) for p in pieces])
    return [pieces[i] for i in sorted(order[:max_pieces])]


def decompose(
    mesh: trimesh.Trimesh,
    max_pieces: int,
    attempts: Sequence[CoacdSettings] | None = None,
    max_vertices: int = MAX_PIECE_VERTICES,
    timeout_s: float = 600.0,
    hull_fn: Callable = coacd_hulls,
    label: str = "a mesh",
) -> Decomposition:
    """Convex pieces of `mesh` (<= max_pieces, each <= max_vertices vertices).

    Each coacd attempt runs in its own process; the first that returns wins; when none does,
    a warning naming `label` says the pieces are the slab fallback. `hull_fn` is the worker
    function (tests pass one that crashes).
    """
    if hull_fn is coacd_hulls and importlib.util.find_spec("coacd") is None:
        # every attempt would fail on the import and the mesh would get the coarse slab pieces
        raise SrsaError(
            "coacd is not installed, so meshes cannot be split into convex pieces: install it "
            "(`pip install coacd`; `make install` does) or carry a cache that holds the tasks"
        )
    start = time.perf_counter()
    failures: list[str] = []
    hulls, method, used = None, "slab-fallback", None
    if attempts is None:
        attempts = attempt_schedule(max_pieces, bool(mesh.is_watertight))
    for settings in attempts:
        try:
            hulls = run_isolated(hull_fn, mesh.vertices, mesh.faces, settings, timeout_s=timeout_s)
        except WorkerCrashed as err:
            failures.append(f"{settings.as_dict()}: {str(err).splitlines()[-1][:200]}")
            continue
        hulls = [h for h in hulls if len(h) >= 4 and piece_volume(h) > 0]
        if hulls:
            method, used = "coacd", settings.as_dict()
            break
        failures.append(f"{settings.as_dict()}: no pieces")
    if not hulls:
        last = failures[-1][-120:] if failures else "no attempt given"
        print(
            f"srsa: warning: every coacd attempt on {label} failed (last: {last}); "
            "its pieces are the coarser slab fallback",
            file=sys.stderr,
            flush=True,
        )
        hulls = slab_pieces(mesh)
    hulls = _merge_smallest(hulls, max_pieces)
    simplified = [simplify_hull(h, max_vertices) for h in hulls]
    return Decomposition(
        pieces=tuple(s.vertices for s in simplified),
        method=method,
        settings=used,
        attempts=tuple(failures),
        max_shrink=max((s.max_shrink for s in simplified), default=0.0),
        seconds=time.perf_counter() - start,
    )


# ---------------------------------------------------------------------------------------------
# Keeping the hole open


@dataclasses.dataclass(frozen=True)
class HoleOpening:
    plug_pieces: tuple[np.ndarray, ...]
    socket_pieces: tuple[np.ndarray, ...]
    opening: float  # m, deepest real surface removed by the cuts (0: only hull bulges went)
    deepest_cut: float  # m, deepest cut into a piece
    cuts: int  # socket-side plus plug-side cuts
    plug_cuts: int
    removed_pieces: int
    overlap_before: float  # m
    overlap_after: float  # m
    surface_loss: float = 0.0  # m, like opening but over the whole surface (not only the fit)


def swept_piece(vertices: np.ndarray, lift: float) -> np.ndarray:
    """The convex volume a piece sweeps when moved by `lift` along +z."""
    return hull_vertices(np.concatenate([vertices, vertices + [0.0, 0.0, lift]]))


def _boxes_apart(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    return bool(
        np.any(a.min(axis=0) - b.max(axis=0) > margin)
        or np.any(b.min(axis=0) - a.max(axis=0) > margin)
    )


def _separating_cut(fixed, piece: np.ndarray) -> tuple[float, np.ndarray, float]:
    """Minimum-overlap SAT axis between a fixed convex volume (HullAxes) and a piece.

    Returns (overlap, normal, offset): keeping {x: normal . x <= offset} of the piece
    separates the two.
    """
    from srsa_jax.tasks.overlap import _candidate_axes, hull_axes

    axes = _candidate_axes(fixed, hull_axes(piece))
    proj_f = fixed.vertices @ axes.T
    proj_s = piece @ axes.T
    push_plus = proj_f.max(axis=0) - proj_s.min(axis=0)  # piece moved to the + side
    push_minus = proj_s.max(axis=0) - proj_f.min(axis=0)
    overlap = np.minimum(push_plus, push_minus)
    k = int(np.argmin(overlap))
    if push_plus[k] <= push_minus[k]:
        return float(overlap[k]), -axes[k], float(-proj_f[:, k].max())
    return float(overlap[k]), axes[k], float(proj_f[:, k].min())


def _cut_cost(pieces, index: int, normal, offset, points, tol: float = 1e-6) -> float:
    """How deep real surface points (of the part) would be lost by cutting pieces[index]."""
    if points is None:
        return 0.0
    inside = points[_inside(points, pieces[index], tol)]
    if len(inside) == 0:
        return 0.0
    beyond = inside @ normal - offset
    lost, depth = inside[beyond > tol], beyond[beyond > tol]
    for k, other in enumerate(pieces):
        if k == index or other is None or len(lost) == 0:
            continue
        still = _inside(lost, other, tol)
        lost, depth = lost[~still], depth[~still]
    return float(depth.max()) if len(depth) else 0.0


def _apply_cut(pieces, index, normal, offset) -> bool:
    """Cut pieces[index] in place; True when the piece vanished."""
    clipped = clip_piece(pieces[index], normal, offset)
    if clipped is None or piece_volume(clipped) < 1e-12:
        pieces[index] = None
        return True
    pieces[index] = clipped
    return False


def _lost_depth(original, final, points, tol: float = 1e-6) -> float:
    """Real surface points covered by an original piece but by no final piece: how far the
    deepest lies outside the final pieces (largest face-plane distance, a lower bound)."""
    if points is None or len(points) == 0:
        return 0.0
    covered = np.zeros(len(points), bool)
    for piece in original:
        covered |= _inside(points, piece, tol)
    lost = points[covered]
    for piece in final:
        if len(lost) == 0:
            return 0.0
        lost = lost[~_inside(lost, piece, tol)]
    if len(lost) == 0:
        return 0.0
    distance = np.full(len(lost), np.inf)
    for piece in final:
        eq = _hull(piece).equations
        distance = np.minimum(distance, (lost @ eq[:, :3].T + eq[:, 3]).max(axis=1))
    return float(distance.max()) if np.isfinite(distance).all() else float("inf")


def open_hole(
    plug_pieces: Sequence[np.ndarray],
    socket_pieces: Sequence[np.ndarray],
    insertion_depth: float,
    tolerance: float = 2e-4,
    socket_points: np.ndarray | None = None,
    plug_points: np.ndarray | None = None,
    max_socket_pieces: int = 20,
    max_rounds: int = 8,
    n_samples: int = 20,
) -> HoleOpening:
    """Cut pieces apart until no plug/socket pair overlaps by more than `tolerance` anywhere on
    the insertion path.

    For an overlapping pair, the separating plane is that of the minimum-overlap axis between
    the socket piece and the volume the plug piece sweeps over the path (or, on the plug side,
    between the plug piece and the socket piece swept the other way). `socket_points` and
    `plug_points` (N, 3), samples of the real surfaces, price a cut: the depth of real surface
    it removes that no other piece still covers (0 when it takes only a hull's bulge into the
    gap). A free cut is made; a costly one splits the socket piece at the plane instead (both
    halves stay, later rounds cut the far half against the plug along other axes, which carves
    a hole that a hull had filled) while there is room under `max_socket_pieces`; otherwise
    the cheaper of the socket and plug cuts is made. `opening` is, at the end, how far real
    surface that the original pieces covered lies outside every final piece.
    """
    from srsa_jax.tasks.overlap import hull_axes

    before = insertion_overlap_details(plug_pieces, socket_pieces, insertion_depth, n_samples)
    if before.worst <= tolerance:
        return HoleOpening(
            tuple(plug_pieces), tuple(socket_pieces), 0.0, 0.0, 0, 0, 0, before.worst, before.worst
        )
    plugs: list[np.ndarray | None] = [np.asarray(p) for p in plug_pieces]
    sockets: list[np.ndarray | None] = [np.asarray(s) for s in socket_pieces]
    deepest = 0.0
    cuts = plug_cuts = removed = 0
    for _ in range(max_rounds):
        changed = False
        j = 0
        while j < len(sockets):
            for i in range(len(plugs)):
                if sockets[j] is None:
                    break
                if plugs[i] is None or _boxes_apart(
                    plugs[i], sockets[j], tolerance + insertion_depth
                ):
                    continue
                sweep_up = hull_axes(swept_piece(plugs[i], insertion_depth))
                overlap, s_normal, s_offset = _separating_cut(sweep_up, sockets[j])
                if overlap <= tolerance:
                    continue
                deepest = max(deepest, overlap)
                cuts += 1
                changed = True
                socket_cost = _cut_cost(sockets, j, s_normal, s_offset, socket_points)
                alive = sum(s is not None for s in sockets)
                if socket_cost > tolerance and alive < max_socket_pieces:
                    kept = clip_piece(sockets[j], s_normal, s_offset)
                    far = clip_piece(sockets[j], -s_normal, -s_offset)
                    if (
                        kept is not None
                        and far is not None
                        and min(piece_volume(kept), piece_volume(far)) > 1e-12
                    ):
                        sockets[j] = kept
                        sockets.append(far)
                        continue
                plug_cost = np.inf
                if plug_points is not None and socket_cost > tolerance:
                    sweep_down = hull_axes(swept_piece(sockets[j], -insertion_depth))
                    _, p_normal, p_offset = _separating_cut(sweep_down, plugs[i])
                    plug_cost = _cut_cost(plugs, i, p_normal, p_offset, plug_points)
                plug_kept = None
                if plug_cost < socket_cost:
                    plug_kept = clip_piece(plugs[i], p_normal, p_offset)
                if plug_kept is not None and piece_volume(plug_kept) > 1e-12:
                    # Never let a plug piece vanish: the plug would lose its shape.
                    plugs[i] = plug_kept
                    plug_cuts += 1
                else:
                    removed += _apply_cut(sockets, j, s_normal, s_offset)
            j += 1
        if not changed:
            break
    final_plugs = [simplify_hull(p).vertices for p in plugs if p is not None]
    final_sockets = [simplify_hull(s).vertices for s in sockets if s is not None]
    after = insertion_overlap_details(final_plugs, final_sockets, insertion_depth, n_samples)
    if socket_points is None and plug_points is None:
        opening = deepest
    else:
        opening = max(
            _lost_depth(socket_pieces, final_sockets, socket_points),
            _lost_depth(plug_pieces, final_plugs, plug_points),
        )
    return HoleOpening(
        plug_pieces=tuple(final_plugs),
        socket_pieces=tuple(final_sockets),
        opening=opening,
        deepest_cut=deepest,
        cuts=cuts,
        plug_cuts=plug_cuts,
        removed_pieces=removed,
        overlap_before=before.worst,
        overlap_after=after.worst,
    )


def _inside(points: np.ndarray, piece: np.ndarray, tol: float) -> np.ndarray:
    """Which points (N, 3) lie in the convex piece, up to `tol`; (N,) bool."""
    eq = _hull(piece).equations
    lo, hi = piece.min(axis=0) - tol, piece.max(axis=0) + tol
    mask = np.all((points >= lo) & (points <= hi), axis=1)
    if mask.any():
        mask[mask] = (points[mask] @ eq[:, :3].T + eq[:, 3]).max(axis=1) <= tol
    return mask


# ---------------------------------------------------------------------------------------------
# Cache


def _pack_pieces(pieces: Sequence[np.ndarray]) -> dict:
    lengths = np.array([len(p) for p in pieces], np.int64)
    stacked = np.concatenate(pieces, axis=0) if len(pieces) else np.zeros((0, 3))
    return {"vertices": stacked, "lengths": lengths}


def _unpack_pieces(vertices: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, ...]:
    ends = np.cumsum(lengths)
    return tuple(vertices[e - n : e].copy() for n, e in zip(lengths, ends, strict=True))


def decomposition_key(
    mesh_bytes: bytes, max_pieces: int, attempts: Sequence[CoacdSettings], max_vertices: int
) -> str:
    settings = json.dumps(
        {
            "attempts": [a.as_dict() for a in attempts],
            "max_pieces": max_pieces,
            "max_vertices": max_vertices,
            "version": DECOMPOSE_VERSION,
        },
        sort_keys=True,
    )
    return content_hash(mesh_bytes, settings)


def cached_decompose(
    mesh: trimesh.Trimesh,
    mesh_bytes: bytes,
    max_pieces: int,
    attempts: Sequence[CoacdSettings] | None = None,
    max_vertices: int = MAX_PIECE_VERTICES,
    timeout_s: float = 900.0,
    label: str = "a mesh",
) -> Decomposition:
    """decompose() with the result stored under cache_dir()/pieces, keyed by the mesh file's bytes,
    the settings and DECOMPOSE_VERSION."""
    if attempts is None:
        attempts = attempt_schedule(max_pieces, bool(mesh.is_watertight))
    attempts = tuple(attempts)
    key = decomposition_key(mesh_bytes, max_pieces, attempts, max_vertices)
    folder = cache_dir() / "pieces"
    meta_path, npz_path = folder / f"{key}.json", folder / f"{key}.npz"
    if meta_path.exists() and npz_path.exists():
        try:
            meta = json.loads(meta_path.read_text())
            with np.load(npz_path) as data:
                pieces = _unpack_pieces(data["vertices"], data["lengths"])
            return Decomposition(
                pieces=pieces,
                method=meta["method"],
                settings=meta["settings"],
                attempts=tuple(meta["attempts"]),
                max_shrink=meta["max_shrink"],
                seconds=meta["seconds"],
            )
        except READ_ERRORS:
            pass  # a damaged (e.g. truncated) entry is rebuilt below
    result = decompose(mesh, max_pieces, attempts, max_vertices, timeout_s, label=label)
    atomic_save_npz(npz_path, **_pack_pieces(result.pieces))
    atomic_write_json(
        meta_path,
        {
            "method": result.method,
            "settings": result.settings,
            "attempts": list(result.attempts),
            "max_shrink": result.max_shrink,
            "seconds": result.seconds,
        },
    )
    return result
