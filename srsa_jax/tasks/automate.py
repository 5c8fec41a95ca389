"""Importer for the AutoMate assemblies (mesh/<id>/asset_{plug,socket}.obj, plug_grasps.json,
asset_info.yaml): tasks with convex pieces, insertion depth, clearance and grasp, cached on disk.

Nothing here is copied from the assets into the repository: everything derived lives under
srsa_jax.paths.cache_dir()/automate, keyed by a hash of the input bytes, the settings and the code
version.
"""

import dataclasses
import functools
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError, cKDTree

from srsa_jax.errors import SrsaError
from srsa_jax.io import READ_ERRORS, atomic_save_npz, atomic_write_json
from srsa_jax.paths import AUTOMATE_ENV, automate_dir, cache_dir
from srsa_jax.tasks.base import Task
from srsa_jax.tasks.carve import keep_hole_open
from srsa_jax.tasks.decompose import DECOMPOSE_VERSION, cached_decompose
from srsa_jax.tasks.meshio import (
    close_holes,
    content_hash,
    mesh_from_obj_bytes,
    open_edges,
    read_mesh_bytes,
)
from srsa_jax.tasks.overlap import insertion_overlap_details

# Bump when anything below changes what a task contains: it is part of the cache key.
# 5: carved pieces (srsa_jax.tasks.carve); 6: depth also clears the socket's cross-section hulls
AUTOMATE_VERSION = "6"
FINGERTIP_OFFSET = 0.1034  # m along the hand's local z, hand frame to fingertip-centre frame
MAX_PLUG_PIECES = 8
MAX_SOCKET_PIECES = 16  # from coacd; carving may split up to MAX_OPENED_SOCKET_PIECES
MAX_OPENED_SOCKET_PIECES = 24
# Carving merges down to MAX_PLUG_PIECES / MAX_OPENED_SOCKET_PIECES while the path stays clear;
# past these it merges regardless (the cuts of open_hole then pay for it in hole opening).
HARD_PLUG_PIECES = 16
HARD_SOCKET_PIECES = 32
OVERLAP_TOLERANCE = 2e-4  # m
# A task whose pieces had to open the hole by more than this, or than its clearance if that is
# larger, is refused: past its clearance its fit is more than twice as loose as the real parts'.
# $SRSA_MAX_HOLE_OPENING_MM (or `srsa --max-hole-opening MM`) sets a limit in mm instead; "inf"
# accepts every task.
MAX_HOLE_OPENING = OVERLAP_TOLERANCE  # m
MAX_HOLE_OPENING_ENV = "SRSA_MAX_HOLE_OPENING_MM"
PART_FILES = ("asset_plug.obj", "asset_socket.obj")
DEFAULT_DENSITY = 8000.0
DEFAULT_FRICTION = 0.5


def resolve_root(root: str | os.PathLike | None = None) -> Path:
    """The AutoMate directory: `root`, else $SRSA_AUTOMATE_DIR, else ../shared/automate."""
    if root is not None and not Path(root).is_dir():
        raise SrsaError(
            f"AutoMate directory {root} does not exist: pass --automate-dir or set "
            f"{AUTOMATE_ENV} to the folder that holds mesh/ and plug_grasps.json"
        )
    return automate_dir(root)


def list_automate_ids(root: str | os.PathLike | None = None, warn=None) -> list[str]:
    """Sorted folder names under mesh/ that hold both asset_plug.obj and asset_socket.obj; a
    folder that lacks one is left out with a warning naming the missing file (`warn`, default:
    a line on stderr)."""
    mesh_root = resolve_root(root) / "mesh"
    warn = warn or (lambda line: print(f"srsa: warning: {line}", file=sys.stderr))
    ids = []
    for entry in sorted(os.scandir(mesh_root), key=lambda e: e.name):
        if not entry.is_dir():
            continue
        missing = [f for f in PART_FILES if not os.path.isfile(os.path.join(entry.path, f))]
        if not missing:
            ids.append(entry.name)
        else:
            files = " and ".join(str(Path(entry.path) / f) for f in missing)
            warn(f"AutoMate task {entry.name} left out: {files} does not exist")
    return ids


def max_hole_opening() -> float | None:
    """The hole-opening limit (m) $SRSA_MAX_HOLE_OPENING_MM sets, None when it is not set."""
    text = os.environ.get(MAX_HOLE_OPENING_ENV, "").strip()
    if not text:
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0.0:
        raise SrsaError(f"{MAX_HOLE_OPENING_ENV}={text!r}: give a limit in mm (>= 0, or inf)")
    return value * 1e-3


def hole_opening_limit(task: Task, limit: float | None = None) -> float:
    """The most (m) `task`'s pieces may open its hole: `limit`, else $SRSA_MAX_HOLE_OPENING_MM,
    else the larger of MAX_HOLE_OPENING and the task's clearance."""
    if limit is None:
        limit = max_hole_opening()
    if limit is None:
        clearance = task.clearance if math.isfinite(task.clearance) else 0.0
        limit = max(MAX_HOLE_OPENING, clearance)
    return limit


def check_hole_opening(task: Task, limit: float | None = None) -> Task:
    """`task`, or SrsaError naming its hole opening when that is over hole_opening_limit()."""
    default = limit is None and max_hole_opening() is None
    limit = hole_opening_limit(task, limit)
    if task.hole_opening > limit:
        why = f"limit {limit * 1e3:.2f} mm"
        if default:
            why += f": the larger of {MAX_HOLE_OPENING * 1e3:g} mm and its clearance"
        mm = f"{math.ceil(task.hole_opening * 1e5) / 1e2:.2f}"
        raise SrsaError(
            f"AutoMate task {task.id}: its convex pieces open the hole by "
            f"{task.hole_opening * 1e3:.2f} mm ({why}), so its fit is looser than the real "
            f"parts'; to use it anyway pass `srsa --max-hole-opening {mm} ...` or set "
            f"{MAX_HOLE_OPENING_ENV}={mm}"
        )
    return task


def open_edge_count(mesh: trimesh.Trimesh) -> int:
    """Edges that belong to one triangle only: the rims of holes in the surface. (A surface
    with edges shared by three or more triangles is closed but not watertight: that is kept.)"""
    return len(open_edges(mesh))


def closed_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike, say=None) -> tuple:
    """(`mesh` with its holes closed, what was done: "" when it had no open edge), said on
    stderr (`say`). Open edges a repair cannot close (seams whose rim is no simple loop) are
    kept and named in the same line: the convex decomposition closes them, and a loose fit
    that results is refused by check_hole_opening."""
    closed, repair = close_holes(mesh)
    if repair is None:
        return mesh, ""
    how = repair.describe()
    say = say or (lambda line: print(f"srsa: warning: {line}", file=sys.stderr, flush=True))
    say(f"mesh file {path} is not closed: {how}")
    return closed, how


# ---------------------------------------------------------------------------------------------
# Metadata files


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as err:
        raise SrsaError(f"{path} does not exist: the AutoMate directory needs it") from err
    except (OSError, ValueError) as err:
        raise SrsaError(f"cannot read {path}: {err}") from err


def read_grasps(root: Path) -> dict[str, np.ndarray]:
    """plug_grasps.json: asset id -> (7,) hand pose in the plug frame, x y z qw qx qy qz."""
    raw = _read_json(root / "plug_grasps.json")
    grasps = {}
    for key, value in raw.items():
        pose = np.asarray(value, np.float64)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)):
            raise SrsaError(f"{root / 'plug_grasps.json'}: {key} is not 7 finite numbers")
        grasps[key.removeprefix("asset_")] = pose
    return grasps


def read_asset_info(root: Path) -> dict[str, dict[str, float]]:
    """asset_info.yaml: asset id -> {plug_density, plug_friction, socket_friction} (parsed once
    per version of the file: a task set reads it for every task)."""
    path = root / "asset_info.yaml"
    if not path.exists():
        return {}
    stat = path.stat()
    return _asset_info(str(path), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=8)
def _asset_info(path_name: str, mtime_ns: int, size: int) -> dict[str, dict[str, float]]:
    import yaml

    path = Path(path_name)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as err:
        raise SrsaError(f"cannot read {path}: {str(err).splitlines()[0]}") from err
    info = {}
    for key, parts in raw.items():
        asset_id = str(key).removeprefix("asset_")
        plug = parts.get(f"{asset_id}_plug", {}) if isinstance(parts, dict) else {}
        socket = parts.get(f"{asset_id}_socket", {}) if isinstance(parts, dict) else {}
        info[asset_id] = {
            "plug_density": float(plug.get("density", DEFAULT_DENSITY)),
            "plug_friction": float(plug.get("friction", DEFAULT_FRICTION)),
            "socket_friction": float(socket.get("friction", DEFAULT_FRICTION)),
        }
    return info


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion w x y z; (4,) -> (3, 3)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def fingertip_pose_from_hand(hand_pose: np.ndarray, offset: float = FINGERTIP_OFFSET) -> np.ndarray:
    """Fingertip-centre pose (7,) from a hand pose (7,), both x y z qw qx qy qz in the plug frame:
    the same orientation, moved `offset` along the hand's local z."""
    hand_pose = np.asarray(hand_pose, np.float64)
    quat = hand_pose[3:] / np.linalg.norm(hand_pose[3:])
    position = hand_pose[:3] + quat_to_matrix(quat) @ np.array([0.0, 0.0, offset])
    return np.concatenate([position, quat])


# ---------------------------------------------------------------------------------------------
# Geometry measured from the meshes


def surface_points(
    mesh: trimesh.Trimesh, spacing: float, seed: int, max_points: int = 1_500_000
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices plus area-uniform samples about `spacing` apart: points (N, 3), face ids (N,)
    (-1 for vertices)."""
    count = int(np.clip(4.0 * mesh.area / spacing**2, 20_000, max_points))
    samples, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    points = np.concatenate([mesh.vertices, samples])
    face_ids = np.concatenate([np.full(len(mesh.vertices), -1), faces])
    return points, face_ids


def insertion_depth_from_meshes(
    plug: trimesh.Trimesh,
    socket: trimesh.Trimesh,
    lateral_radius: float = 2e-3,
    cell: float = 2.5e-4,
    slab: float = 5e-4,
) -> float:
    """How far (m) the plug must rise along +z from its assembled pose until it is free.

    Free: every plug point is above all socket material within `lateral_radius` of it in xy
    (so the plug can also move that far sideways), and at every height the plug's cross-section
    lies outside the convex hull of the socket's cross-section (`cross_section_lift`). The first
    alone misses socket parts farther than the radius that the plug sits between or around.
    """
    return max(
        _lateral_lift(plug, socket, lateral_radius, cell),
        cross_section_lift(plug, socket, slab),
    )


def _lateral_lift(plug, socket, lateral_radius: float, cell: float) -> float:
    """Lift after which every plug point is above all socket material within `lateral_radius`
    of it in xy: on an xy grid of `cell`, the socket's top height dilated by the radius minus
    the plug's lowest height, the largest difference over cells."""
    plug_pts, _ = surface_points(plug, cell, seed=0)
    socket_pts, _ = surface_points(socket, cell, seed=1)
    lo = np.minimum(plug_pts.min(0), socket_pts.min(0))[:2] - 2 * lateral_radius
    hi = np.maximum(plug_pts.max(0), socket_pts.max(0))[:2] + 2 * lateral_radius
    shape = tuple(np.ceil((hi - lo) / cell).astype(int) + 1)

    def flat_cells(points: np.ndarray) -> np.ndarray:
        ij = np.floor((points[:, :2] - lo) / cell).astype(np.int64)
        return ij[:, 0] * shape[1] + ij[:, 1]

    socket_top = np.full(shape[0] * shape[1], -np.inf)
    np.maximum.at(socket_top, flat_cells(socket_pts), socket_pts[:, 2])
    plug_bottom = np.full(shape[0] * shape[1], np.inf)
    np.minimum.at(plug_bottom, flat_cells(plug_pts), plug_pts[:, 2])
    k = int(np.ceil(lateral_radius / cell))
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    disc = (xx**2 + yy**2) <= (lateral_radius / cell) ** 2
    dilated = ndimage.maximum_filter(
        socket_top.reshape(shape), footprint=disc, mode="constant", cval=-np.inf
    ).ravel()
    both = np.isfinite(plug_bottom) & np.isfinite(dilated)
    if not both.any():
        return 0.0
    return max(0.0, float((dilated[both] - plug_bottom[both]).max()))


def _slab_hulls(points: np.ndarray, z0: float, slab: float, count: int) -> tuple[list, list]:
    """Per horizontal slab of thickness `slab` from z0: the xy convex hull (H, 2) of the points
    in it (None where fewer than three points or a degenerate hull), and their z range."""
    index = np.floor((points[:, 2] - z0) / slab).astype(np.int64)
    hulls, ranges = [], []
    for k in range(count):
        inside = points[index == k]
        ranges.append((inside[:, 2].min(), inside[:, 2].max()) if len(inside) else None)
        try:
            hulls.append(
                inside[ConvexHull(inside[:, :2]).vertices, :2] if len(inside) >= 3 else None
            )
        except QhullError:
            hulls.append(None)
    return hulls, ranges


def _hulls_overlap(a: np.ndarray, b: np.ndarray, tolerance: float) -> bool:
    """Whether two convex polygons (H, 2) overlap by more than `tolerance` along every edge
    normal of either (separating axis test)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-15
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) < pb.min(0) + tolerance) | (pb.max(0) < pa.min(0) + tolerance)):
            return False
    return True


def cross_section_lift(
    plug: trimesh.Trimesh, socket: trimesh.Trimesh, slab: float = 5e-4, tolerance: float = 1e-4
) -> float:
    """Lift (m, to within `slab`) above which, at every height, the convex hull of the
    plug's cross-section no longer overlaps that of the socket's: the plug has left the
    socket's footprint, holes and gaps between its parts included (a pin between two tall
    plates, a cap over a post). Cross-sections are slabs of surface samples."""
    plug_pts, _ = surface_points(plug, 3e-4, seed=2, max_points=400_000)
    socket_pts, _ = surface_points(socket, 3e-4, seed=3, max_points=400_000)
    z0 = min(plug_pts[:, 2].min(), socket_pts[:, 2].min())
    top = max(plug_pts[:, 2].max(), socket_pts[:, 2].max())
    count = int(np.ceil((top - z0) / slab)) + 1
    plug_hulls, plug_z = _slab_hulls(plug_pts, z0, slab, count)
    socket_hulls, socket_z = _slab_hulls(socket_pts, z0, slab, count)
    # From the largest lift down: the first at which some plug slab meets the socket slab it
    # is lifted into decides (every larger lift was clear); the lift that clears such a pair
    # is the socket slab's top minus the plug slab's bottom.
    for shift in range(count - 1, -1, -1):
        lifts = [
            socket_z[k + shift][1] - plug_z[k][0]
            for k in range(count - shift)
            if plug_hulls[k] is not None
            and socket_hulls[k + shift] is not None
            and _hulls_overlap(plug_hulls[k], socket_hulls[k + shift], tolerance)
        ]
        if lifts:
            return max(0.0, float(max(lifts)))
    return 0.0


def estimate_clearance(
    plug: trimesh.Trimesh,
    socket: trimesh.Trimesh,
    insertion_depth: float,
    near: float = 2e-3,
    spacing: float = 3e-4,
) -> float:
    """Per-side lateral gap (m) between plug and socket walls in the insertion band.

    Plug surface samples with a near-horizontal normal, in the lowest `insertion_depth` of the
    plug, are matched to the exact closest point on the socket's triangles (candidates from a
    k-d tree of socket samples); the median of the distances under `near` (the walls the plug
    faces, not far-away features). NaN when no plug wall faces a socket wall.
    """
    plug_pts, plug_faces = surface_points(plug, spacing, seed=2, max_points=200_000)
    keep = plug_faces >= 0
    plug_pts, normals = plug_pts[keep], plug.face_normals[plug_faces[keep]]
    z0 = plug.bounds[0, 2]
    band = (plug_pts[:, 2] <= z0 + insertion_depth) & (np.abs(normals[:, 2]) < 0.3)
    queries = plug_pts[band]
    if len(queries) == 0:
        return float("nan")
    if len(queries) > 20_000:
        queries = queries[np.random.default_rng(0).choice(len(queries), 20_000, replace=False)]
    socket_pts, socket_faces = surface_points(socket, spacing, seed=3, max_points=400_000)
    tree = cKDTree(socket_pts)
    dist, _ = tree.query(queries, k=1)
    candidates = queries[dist < near + spacing]
    if len(candidates) == 0:
        return float("nan")
    _, idx = tree.query(candidates, k=8)
    face_ids = socket_faces[idx]  # (Q, 8); vertices (-1) use a face that holds them
    vertex_face = socket.vertex_faces[:, 0]
    from_vertex = face_ids < 0
    face_ids[from_vertex] = vertex_face[np.clip(idx[from_vertex], 0, len(socket.vertices) - 1)]
    triangles = socket.triangles[face_ids.ravel()]
    closest = trimesh.triangles.closest_point(triangles, np.repeat(candidates, 8, axis=0))
    exact = np.linalg.norm(closest - np.repeat(candidates, 8, axis=0), axis=1).reshape(-1, 8)
    gaps = exact.min(axis=1)
    gaps = gaps[gaps < near]
    return float(np.median(gaps)) if len(gaps) else float("nan")


# ---------------------------------------------------------------------------------------------
# Tasks


@dataclasses.dataclass(frozen=True)
class AutomateBuild:
    """A task plus how it was made, for the decomposition report."""

    task: Task
    raw_overlap: float  # m, worst piece overlap before the hole was opened
    final_overlap: float  # m, after
    cuts: int
    removed_pieces: int
    max_shrink: float  # m, worst hull simplification shrink (plug and socket)
    methods: tuple[str, str]  # decomposition method of plug, socket
    attempts: tuple[str, ...]  # failed decomposition attempts
    fingertip_in_plug_box: bool
    fingertip_below_top: float  # m, plug top z minus fingertip z
    build_seconds: float
    from_cache: bool
    surface_loss: float = 0.0  # m, hole_opening measured over the whole surface, not the fit
    first_build_seconds: float = 0.0  # s the build took when it was not in the cache


def _asset_paths(asset_id: str, root: Path) -> tuple[Path, Path]:
    folder = root / "mesh" / asset_id
    if not folder.is_dir():
        import difflib

        known = list_automate_ids(root)
        if asset_id.isdigit():
            close = sorted(
                (k for k in known if k.isdigit()), key=lambda k: abs(int(k) - int(asset_id))
            )[:3]
        else:
            close = difflib.get_close_matches(asset_id, known, n=3, cutoff=0.5)
        hint = f" (closest: {', '.join(close)})" if close else ""
        raise SrsaError(f"unknown AutoMate asset id {asset_id!r}: no {folder}{hint}")
    return folder / "asset_plug.obj", folder / "asset_socket.obj"


def _cache_key(plug_bytes: bytes, socket_bytes: bytes, grasp: np.ndarray, info: dict) -> str:
    settings = json.dumps(
        {
            "grasp": [float(v) for v in grasp],
            "info": info,
            "pieces": [
                MAX_PLUG_PIECES,
                MAX_SOCKET_PIECES,
                MAX_OPENED_SOCKET_PIECES,
                HARD_PLUG_PIECES,
                HARD_SOCKET_PIECES,
            ],
            "tolerance": OVERLAP_TOLERANCE,
            "versions": [AUTOMATE_VERSION, DECOMPOSE_VERSION],
        },
        sort_keys=True,
    )
    return content_hash(plug_bytes, socket_bytes, settings)


def build_automate_task(
    asset_id: str, root: str | os.PathLike | None = None, cached_only: bool = False
) -> AutomateBuild:
    """The AutoMate task `asset_id` and its build record, from the cache when it is there
    (`cached_only`: SrsaError instead of building)."""
    start = time.perf_counter()
    root = resolve_root(root)
    plug_path, socket_path = _asset_paths(asset_id, root)
    plug_bytes, socket_bytes = read_mesh_bytes(plug_path), read_mesh_bytes(socket_path)
    grasps = read_grasps(root)
    if asset_id not in grasps:
        raise SrsaError(f"{root / 'plug_grasps.json'} has no grasp for asset_{asset_id}")
    info = read_asset_info(root).get(
        asset_id,
        {
            "plug_density": DEFAULT_DENSITY,
            "plug_friction": DEFAULT_FRICTION,
            "socket_friction": DEFAULT_FRICTION,
        },
    )
    key = _cache_key(plug_bytes, socket_bytes, grasps[asset_id], info)
    folder = cache_dir() / "automate"
    meta_path, npz_path = folder / f"{asset_id}-{key}.json", folder / f"{asset_id}-{key}.npz"
    cached = _load_cached(asset_id, meta_path, npz_path, start)
    # A cached build of meshes with holes predates their repair: built again, repaired.
    if cached is not None and not (
        open_edge_count(cached.task.plug_mesh) or open_edge_count(cached.task.socket_mesh)
    ):
        return cached
    plug, plug_repair = closed_mesh(mesh_from_obj_bytes(plug_bytes, plug_path), plug_path)
    socket, socket_repair = closed_mesh(mesh_from_obj_bytes(socket_bytes, socket_path), socket_path)
    if plug_repair or socket_repair:
        key = content_hash(key, "holes closed", plug_repair, socket_repair)
        meta_path, npz_path = folder / f"{asset_id}-{key}.json", folder / f"{asset_id}-{key}.npz"
        cached = _load_cached(asset_id, meta_path, npz_path, start)
        if cached is not None:
            return cached
    if cached_only:
        raise SrsaError(f"AutoMate task {asset_id} is not in the cache {folder} yet")
    print(
        f"decomposing AutoMate task {asset_id} into convex pieces (first time only: tens of "
        f"seconds to a few minutes; then read from {folder})",
        file=sys.stderr,
        flush=True,
    )

    depth = insertion_depth_from_meshes(plug, socket)
    clearance = estimate_clearance(plug, socket, depth)
    # the pieces are cached by the bytes they come from: a repaired mesh's include the repair
    plug_dec = cached_decompose(
        plug, _keyed(plug_bytes, plug_repair), MAX_PLUG_PIECES, label=str(plug_path)
    )
    socket_dec = cached_decompose(
        socket, _keyed(socket_bytes, socket_repair), MAX_SOCKET_PIECES, label=str(socket_path)
    )
    socket_points, _ = surface_points(socket, 3e-4, seed=4, max_points=300_000)
    plug_points, _ = surface_points(plug, 3e-4, seed=5, max_points=300_000)
    opening = keep_hole_open(
        plug_dec.pieces,
        socket_dec.pieces,
        depth,
        socket_points,
        plug_points,
        OVERLAP_TOLERANCE,
        max_plug_pieces=MAX_PLUG_PIECES,
        max_socket_pieces=MAX_OPENED_SOCKET_PIECES,
        hard_plug_pieces=HARD_PLUG_PIECES,
        hard_socket_pieces=HARD_SOCKET_PIECES,
    )
    fingertip = fingertip_pose_from_hand(grasps[asset_id])
    volume = abs(float(plug.volume)) if plug.is_volume else float(plug.convex_hull.volume)
    meta = {
        "asset_id": asset_id,
        "insertion_depth": depth,
        "clearance": clearance,
        "friction": info["plug_friction"],
        "socket_friction": info["socket_friction"],
        "plug_density": info["plug_density"],
        "plug_volume": volume,
        "plug_mass": volume * info["plug_density"],
        "grasp_pose": fingertip.tolist(),
        "hand_pose": grasps[asset_id].tolist(),
        "hole_opening": opening.opening,
        "surface_loss": opening.surface_loss,
        "raw_overlap": opening.overlap_before,
        "final_overlap": opening.overlap_after,
        "cuts": opening.cuts,
        "plug_cuts": opening.plug_cuts,
        "removed_pieces": opening.removed_pieces,
        "max_shrink": max(plug_dec.max_shrink, socket_dec.max_shrink),
        "methods": [plug_dec.method, socket_dec.method],
        "attempts": list(plug_dec.attempts + socket_dec.attempts),
        "repairs": {"plug": plug_repair, "socket": socket_repair},
        "plug_watertight": bool(plug.is_watertight),
        "socket_watertight": bool(socket.is_watertight),
        "build_seconds": time.perf_counter() - start,
    }
    atomic_save_npz(
        npz_path,
        plug_vertices=plug.vertices,
        plug_faces=plug.faces,
        socket_vertices=socket.vertices,
        socket_faces=socket.faces,
        **_pack("plug_pieces", opening.plug_pieces),
        **_pack("socket_pieces", opening.socket_pieces),
    )
    atomic_write_json(meta_path, meta)
    return _from_parts(meta, plug, socket, opening.plug_pieces, opening.socket_pieces, start, False)


def _keyed(data: bytes, repair: str) -> bytes:
    return data if not repair else data + f"\n# srsa_jax: {repair}\n".encode()


def pieces_cached(asset_id: str, root: str | os.PathLike | None = None) -> bool:
    """Whether both parts' convex pieces are in the cache (no decomposition is run)."""
    from srsa_jax.tasks.decompose import MAX_PIECE_VERTICES, attempt_schedule, decomposition_key

    root = resolve_root(root)
    caps = (MAX_PLUG_PIECES, MAX_SOCKET_PIECES)
    for path, cap in zip(_asset_paths(asset_id, root), caps, strict=True):
        data = read_mesh_bytes(path)
        mesh, repair = closed_mesh(mesh_from_obj_bytes(data, path), path, say=lambda _: None)
        attempts = attempt_schedule(cap, bool(mesh.is_watertight))
        key = decomposition_key(_keyed(data, repair), cap, attempts, MAX_PIECE_VERTICES)
        if not (cache_dir() / "pieces" / f"{key}.npz").exists():
            return False
    return True


def load_automate_task(asset_id: str, root: str | os.PathLike | None = None) -> Task:
    """The AutoMate task `asset_id` (source "automate", shape "automate", geometry_id = id);
    SrsaError when its hole opening is over hole_opening_limit()."""
    return check_hole_opening(build_automate_task(asset_id, root).task)


def _pack(name: str, pieces) -> dict:
    return {
        f"{name}_vertices": np.concatenate(pieces) if pieces else np.zeros((0, 3)),
        f"{name}_lengths": np.array([len(p) for p in pieces], np.int64),
    }


def _unpack(data, name: str) -> tuple[np.ndarray, ...]:
    vertices, lengths = data[f"{name}_vertices"], data[f"{name}_lengths"]
    ends = np.cumsum(lengths)
    return tuple(vertices[e - n : e].copy() for n, e in zip(lengths, ends, strict=True))


def _load_cached(asset_id, meta_path: Path, npz_path: Path, start: float) -> AutomateBuild | None:
    if not (meta_path.exists() and npz_path.exists()):
        return None
    try:
        meta = json.loads(meta_path.read_text())
        with np.load(npz_path) as data:
            plug = trimesh.Trimesh(data["plug_vertices"], data["plug_faces"], process=False)
            socket = trimesh.Trimesh(data["socket_vertices"], data["socket_faces"], process=False)
            plug_pieces, socket_pieces = (
                _unpack(data, "plug_pieces"),
                _unpack(data, "socket_pieces"),
            )
        build = _from_parts(meta, plug, socket, plug_pieces, socket_pieces, start, True)
    except READ_ERRORS:
        return None  # a damaged (e.g. truncated) entry is rebuilt
    if "slab-fallback" in meta.get("methods", ()):
        print(
            f"srsa: warning: AutoMate task {asset_id} in the cache has slab-fallback pieces (coacd "
            f"failed or was missing when it was built); delete {npz_path} to build it again",
            file=sys.stderr,
            flush=True,
        )
    return build


def _from_parts(meta, plug, socket, plug_pieces, socket_pieces, start, from_cache) -> AutomateBuild:
    fingertip = np.asarray(meta["grasp_pose"])
    task = Task(
        id=meta["asset_id"],
        source="automate",
        shape="automate",
        geometry_id=meta["asset_id"],
        plug_mesh=plug,
        socket_mesh=socket,
        plug_pieces=tuple(plug_pieces),
        socket_pieces=tuple(socket_pieces),
        insertion_depth=float(meta["insertion_depth"]),
        clearance=float(meta["clearance"]),
        friction=float(meta["friction"]),
        plug_mass=float(meta["plug_mass"]),
        grasp_pose=fingertip,
        hole_opening=float(meta["hole_opening"]),
    )
    lo, hi = plug.bounds
    return AutomateBuild(
        task=task,
        raw_overlap=float(meta["raw_overlap"]),
        final_overlap=float(meta["final_overlap"]),
        cuts=int(meta["cuts"]),
        removed_pieces=int(meta["removed_pieces"]),
        max_shrink=float(meta["max_shrink"]),
        methods=tuple(meta["methods"]),
        attempts=tuple(meta["attempts"]),
        fingertip_in_plug_box=bool(np.all(fingertip[:3] >= lo) and np.all(fingertip[:3] <= hi)),
        fingertip_below_top=float(hi[2] - fingertip[2]),
        build_seconds=(
            float(meta["build_seconds"]) if not from_cache else time.perf_counter() - start
        ),
        from_cache=from_cache,
        surface_loss=float(meta.get("surface_loss", 0.0)),
        first_build_seconds=float(meta.get("build_seconds", 0.0)),
    )


def check_overlap(task: Task, n_samples: int = 20) -> float:
    """Worst piece overlap (m) of a built task along its insertion path."""
    return insertion_overlap_details(
        task.plug_pieces, task.socket_pieces, task.insertion_depth, n_samples
    ).worst
