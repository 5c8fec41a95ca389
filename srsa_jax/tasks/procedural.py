"""The procedural task family: plug and socket pairs built from 2-D cross-sections, offline.

Every plug is a stack of prisms (and, for chamfered tips, one lofted frustum) of a cross-section
polygon; every socket is a square block with a blind hole of the plug's cross-section offset
outwards by the clearance. Meshes and convex pieces are both built directly from the polygons:

- Each cross-section is star-shaped about a known centre, so caps are fans from that centre.
- The region between the hole and the block's square outline is split by rays from the centre
  through every hole vertex into convex cells, one per hole edge; neighbouring cells are merged
  while their union stays convex (this happens across the hole's reflex corners). The same cells
  triangulate the block's top face.
- The plug's convex pieces are a hand-made convex partition of the cross-section, so the pieces'
  volumes add up to the mesh volume.

Lengths are metres. The task frame is z up, socket base at z = 0, plug at its assembled pose with
its bottom resting on the hole floor; the cross-section's area centroid is at x = y = 0.
"""

import dataclasses
import functools
import math

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from srsa_jax.tasks.base import Task

MM = 1e-3
PLUG_DENSITY = 8000.0  # kg/m^3, steel, as in AutoMate
FLOOR_THICKNESS = 4 * MM
PLUG_PROTRUSION = 25 * MM  # plug top above the socket top, room for the fingers
GRASP_BELOW_TOP = 8 * MM
MIN_WALL = 4 * MM
WALL_FRACTION = 0.25  # socket wall thickness as a fraction of the plug width, at least MIN_WALL
MAX_PIECE_VERTICES = 32
# Fingertip frame z axis pointing down (rotation by pi about x): approach from +z.
GRASP_QUAT = (0.0, 1.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- 2-D geometry


def polygon_area(poly: np.ndarray) -> float:
    """Signed area of a polygon (N, 2); positive when counter-clockwise."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def polygon_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid (2,) of a simple polygon (N, 2)."""
    x, y = poly[:, 0], poly[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = 0.5 * cross.sum()
    cx = np.sum((x + np.roll(x, -1)) * cross) / (6 * area)
    cy = np.sum((y + np.roll(y, -1)) * cross) / (6 * area)
    return np.array([cx, cy])


def offset_polygon(poly: np.ndarray, distance: float) -> np.ndarray:
    """Every edge of a CCW polygon (N, 2) moved outwards by `distance` (inwards if negative).

    Vertices are the intersections of neighbouring shifted edge lines (mitred corners), so every
    edge of the result is exactly `distance` from the matching edge of the input.
    """
    edges = np.roll(poly, -1, axis=0) - poly
    edges /= np.linalg.norm(edges, axis=1, keepdims=True)
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)  # outward for CCW
    n_in = np.roll(normals, 1, axis=0)  # normal of the edge arriving at each vertex
    n_out = normals
    miter = (n_in + n_out) / (1.0 + np.sum(n_in * n_out, axis=1, keepdims=True))
    return poly + distance * miter


def is_convex(poly: np.ndarray, tol: float = 1e-12) -> bool:
    """Whether a CCW polygon (N, 2) is convex (collinear vertices allowed)."""
    a = np.roll(poly, 1, axis=0) - poly
    b = np.roll(poly, -1, axis=0) - poly
    cross = b[:, 0] * a[:, 1] - b[:, 1] * a[:, 0]
    return bool(np.all(cross >= -tol))


def hull_vertices_2d(poly: np.ndarray) -> np.ndarray:
    """The extreme points of a convex polygon, collinear points dropped, CCW (M, 2)."""
    hull = ConvexHull(poly)
    return poly[hull.vertices]


@dataclasses.dataclass(frozen=True)
class Section:
    """A plug cross-section: outline, convex partition and a centre it is star-shaped about."""

    outline: np.ndarray  # (N, 2) CCW
    parts: tuple[np.ndarray, ...]  # convex CCW polygons whose union is the outline
    center: np.ndarray  # (2,) strictly inside the outline's kernel

    def translated(self, shift: np.ndarray) -> "Section":
        return Section(
            self.outline + shift, tuple(p + shift for p in self.parts), self.center + shift
        )

    def scaled(self, factor: float) -> "Section":
        """Scaled about the centre (a homothetic copy: vertices correspond one to one)."""
        c = self.center
        return Section(
            c + factor * (self.outline - c), tuple(c + factor * (p - c) for p in self.parts), c
        )


def ngon(n: int, radius: float, phase: float = 0.0) -> np.ndarray:
    angles = phase + 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def box2d(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _convex_section(outline: np.ndarray) -> Section:
    return Section(outline, (outline,), np.zeros(2))


def section_round(width: float, n: int) -> Section:
    return _convex_section(ngon(n, width / 2, np.pi / n))


def section_square(width: float) -> Section:
    return _convex_section(box2d(-width / 2, -width / 2, width / 2, width / 2))


def section_rectangle(width: float, aspect: float) -> Section:
    h = aspect * width
    return _convex_section(box2d(-width / 2, -h / 2, width / 2, h / 2))


def section_hexagon(width: float) -> Section:
    return _convex_section(ngon(6, width / 2))


def section_triangle(width: float) -> Section:
    """Equilateral, side `width`, circumcentre (= centroid) at the origin."""
    return _convex_section(ngon(3, width / math.sqrt(3), np.pi / 2))


def section_plus(width: float, arm: float) -> Section:
    """A plus of overall size `width`, arms `arm` * width thick: three boxes."""
    big, a = width / 2, arm * width / 2
    outline = np.array(
        [
            [a, -big], [a, -a], [big, -a], [big, a], [a, a], [a, big],
            [-a, big], [-a, a], [-big, a], [-big, -a], [-a, -a], [-a, -big],
        ]
    )  # fmt: skip
    parts = (box2d(-big, -a, big, a), box2d(-a, a, a, big), box2d(-a, -big, a, -a))
    return Section(outline, parts, np.zeros(2))


def section_star(width: float, points: int, inner_ratio: float) -> Section:
    """A star with tips at radius width/2: one convex kite (centre, inner, tip, inner) per tip."""
    tip_r, inner_r = width / 2, inner_ratio * width / 2
    tips = ngon(points, tip_r)
    inners = ngon(points, inner_r, np.pi / points)
    outline = np.empty((2 * points, 2))
    outline[0::2], outline[1::2] = tips, inners
    parts = tuple(np.stack([np.zeros(2), inners[i - 1], tips[i], inners[i]]) for i in range(points))
    return Section(outline, parts, np.zeros(2))


def section_keyed(width: float, key_width: float, key_depth: float) -> Section:
    """An octagon (flat sides facing the axes) with a rectangular key on its +x side.

    `width` is the octagon's circumdiameter; the key is `key_width` of the flat side wide and
    sticks out `key_depth` of the circumradius.
    """
    r = width / 2
    octagon = ngon(8, r, np.pi / 8)  # vertices at 22.5, 67.5, ..., 337.5 deg: +x side is 7 -> 0
    flat = r * math.cos(np.pi / 8)
    k, p = key_width * r * math.sin(np.pi / 8), key_depth * r
    key = np.array([[flat, -k], [flat + p, -k], [flat + p, k], [flat, k]])
    outline = np.concatenate([octagon, key], axis=0)
    parts = (octagon, box2d(flat, -k, flat + p, k))
    return Section(outline, parts, np.zeros(2))


def section_d(width: float, flat_at: float, arc_segments: int = 10) -> Section:
    """A circle of diameter `width` with a flat chord at x = flat_at * radius."""
    r = width / 2
    theta0 = math.acos(flat_at)
    angles = np.linspace(theta0, 2 * np.pi - theta0, arc_segments + 1)
    outline = r * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return _convex_section(outline)


def section_l(width: float, thickness: float) -> Section:
    """An L of two arms `width` long and `thickness` * width thick; star-shaped about its corner."""
    t = thickness * width
    outline = np.array([[0, 0], [width, 0], [width, t], [t, t], [t, width], [0, width]], float)
    parts = (box2d(0, 0, width, t), box2d(0, t, t, width))
    return Section(outline, parts, np.array([t / 2, t / 2]))


def centered(section: Section) -> Section:
    """The section moved so that its area centroid is at the origin."""
    return section.translated(-polygon_centroid(section.outline))


# ----------------------------------------------------------------------------- the socket ring


def _ray_exit_square(origin: np.ndarray, through: np.ndarray, half: float) -> np.ndarray:
    """Where the ray from `origin` through `through` leaves the square [-half, half]^2."""
    d = through - origin
    ts = []
    for k in range(2):
        if d[k] > 1e-15:
            ts.append((half - origin[k]) / d[k])
        elif d[k] < -1e-15:
            ts.append((-half - origin[k]) / d[k])
    return origin + min(ts) * d


def _angle_from(origin: np.ndarray, point: np.ndarray) -> float:
    return math.atan2(point[1] - origin[1], point[0] - origin[0])


@dataclasses.dataclass(frozen=True)
class Ring:
    """The region between a hole polygon and the square outline, cut into convex cells."""

    hole: np.ndarray  # (N, 2) CCW
    outer_chains: tuple[np.ndarray, ...]  # per hole vertex i: ray point R_i then corners to R_i+1
    cells: tuple[np.ndarray, ...]  # per hole edge i: CCW polygon v_i+1, v_i, R_i, corners, R_i+1

    @property
    def outline(self) -> np.ndarray:
        """The square outline with every ray point on it, CCW (M, 2)."""
        return np.concatenate(self.outer_chains, axis=0)


def ring_cells(hole: np.ndarray, center: np.ndarray, half: float) -> Ring:
    """Rays from `center` through each hole vertex cut (square - hole) into convex cells."""
    n = len(hole)
    rays = [_ray_exit_square(center, v, half) for v in hole]
    corners = np.array([[half, -half], [half, half], [-half, half], [-half, -half]])
    corner_angles = np.array([_angle_from(center, c) for c in corners])
    chains = []
    for i in range(n):
        a0 = _angle_from(center, rays[i])
        span = (_angle_from(center, rays[(i + 1) % n]) - a0) % (2 * np.pi)
        offsets = (corner_angles - a0) % (2 * np.pi)
        inside = [(o, c) for o, c in zip(offsets, corners, strict=True) if 1e-9 < o < span - 1e-9]
        chain = [rays[i]] + [c for _, c in sorted(inside, key=lambda oc: oc[0])]
        chains.append(np.array(chain))
    cells = []
    for i in range(n):
        j = (i + 1) % n
        cell = np.concatenate([hole[[j, i]], chains[i], rays[j][None]], axis=0)
        cells.append(cell)
    return Ring(hole, tuple(chains), tuple(cells))


def merged_ring_pieces(ring: Ring, max_vertices_2d: int) -> list[np.ndarray]:
    """Neighbouring cells joined while the union stays convex; CCW polygons without repeats.

    A merged piece over edges i..j is v_j+1, v_j, ..., v_i, then the outer chains of i..j, then
    R_j+1. The walk starts at a convex hole corner so that merges never wrap around it.
    """
    hole, n = ring.hole, len(ring.hole)
    start = 0
    for i in range(n):  # a vertex where the hole is convex: cells on both sides never merge
        a, b = hole[i - 1] - hole[i], hole[(i + 1) % n] - hole[i]
        if b[0] * a[1] - b[1] * a[0] > 1e-15:
            start = i
            break
    rays = [chain[0] for chain in ring.outer_chains]

    def piece(first: int, last: int) -> np.ndarray:
        idx = [(first + k) % n for k in range(last - first + 2)]
        hole_part = hole[idx[::-1]]
        outer = np.concatenate(
            [ring.outer_chains[(first + k) % n] for k in range(last - first + 1)]
        )
        return np.concatenate([hole_part, outer, rays[idx[-1]][None]], axis=0)

    pieces = []
    first = start
    while first < start + n:
        last = first
        while last + 1 < start + n:
            candidate = piece(first, last + 1)
            clean = hull_vertices_2d(candidate)
            if not is_convex(candidate) or len(clean) > max_vertices_2d:
                break
            last += 1
        pieces.append(hull_vertices_2d(piece(first, last)))
        first = last + 1
    return pieces


# ----------------------------------------------------------------------------- meshes


class _MeshBuilder:
    """Collects triangles by coordinates; vertices with identical coordinates are merged."""

    def __init__(self):
        self.triangles: list[np.ndarray] = []

    def tri(self, a, b, c):
        self.triangles.append(np.array([a, b, c], dtype=np.float64))

    def fan(self, center2, poly2, z, up: bool):
        c = (*center2, z)
        for k in range(len(poly2)):
            p = (*poly2[k], z)
            q = (*poly2[(k + 1) % len(poly2)], z)
            self.tri(c, p, q) if up else self.tri(c, q, p)

    def band(self, lower2, z_lower, upper2, z_upper, outward: bool):
        """Quads between two rings with corresponding vertices (lower CCW)."""
        n = len(lower2)
        for k in range(n):
            a0, b0 = (*lower2[k], z_lower), (*lower2[(k + 1) % n], z_lower)
            a1, b1 = (*upper2[k], z_upper), (*upper2[(k + 1) % n], z_upper)
            if outward:
                self.tri(a0, b0, b1)
                self.tri(a0, b1, a1)
            else:
                self.tri(a0, b1, b0)
                self.tri(a0, a1, b1)

    def convex_cap(self, poly2, z, up: bool):
        """Fan from the first vertex of a convex CCW polygon."""
        for k in range(1, len(poly2) - 1):
            a, b, c = (*poly2[0], z), (*poly2[k], z), (*poly2[k + 1], z)
            self.tri(a, b, c) if up else self.tri(a, c, b)

    def mesh(self) -> trimesh.Trimesh:
        tris = np.stack(self.triangles)
        vertices, inverse = np.unique(tris.reshape(-1, 3), axis=0, return_inverse=True)
        faces = inverse.reshape(-1, 3)
        mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
        if not mesh.is_volume:
            raise AssertionError("procedural mesh is not a closed, consistently wound volume")
        return mesh


@dataclasses.dataclass(frozen=True)
class PlugRing:
    """One cross-section of the plug at height z; consecutive rings are joined by bands."""

    outline: np.ndarray  # (N, 2), all rings of a plug have the same N
    z: float


def plug_mesh(rings: list[PlugRing], center: np.ndarray) -> trimesh.Trimesh:
    builder = _MeshBuilder()
    builder.fan(center, rings[0].outline, rings[0].z, up=False)
    for lo, hi in zip(rings[:-1], rings[1:], strict=True):
        builder.band(lo.outline, lo.z, hi.outline, hi.z, outward=True)
    builder.fan(center, rings[-1].outline, rings[-1].z, up=True)
    return builder.mesh()


@dataclasses.dataclass(frozen=True)
class HoleLayer:
    """A straight stretch of the hole: its polygon between z_lo and z_hi."""

    polygon: np.ndarray  # (N, 2) CCW; layers of one hole have the same N, corresponding
    z_lo: float
    z_hi: float


def socket_mesh(layers: list[HoleLayer], center: np.ndarray, half: float) -> trimesh.Trimesh:
    """A block [-half, half]^2 x [0, top] with the (stepped) blind hole `layers`, top first."""
    top = layers[0].z_hi
    ring = ring_cells(layers[0].polygon, center, half)
    outline = ring.outline
    builder = _MeshBuilder()
    builder.fan(center, outline, 0.0, up=False)
    builder.band(outline, 0.0, outline, top, outward=True)
    for cell in ring.cells:
        builder.convex_cap(cell, top, up=True)
    for k, layer in enumerate(layers):
        builder.band(layer.polygon, layer.z_lo, layer.polygon, layer.z_hi, outward=False)
        if k + 1 < len(layers):  # the ledge between this layer and the narrower one below
            below = layers[k + 1].polygon
            builder.band(below, layer.z_lo, layer.polygon, layer.z_lo, outward=False)
    builder.fan(center, layers[-1].polygon, layers[-1].z_lo, up=True)
    return builder.mesh()


def prism_piece(poly2: np.ndarray, z_lo: float, z_hi: float) -> np.ndarray:
    """Vertices (2N, 3) of a convex prism."""
    n = len(poly2)
    bottom = np.concatenate([poly2, np.full((n, 1), z_lo)], axis=1)
    top = np.concatenate([poly2, np.full((n, 1), z_hi)], axis=1)
    return np.concatenate([bottom, top], axis=0)


def loft_piece(lower2: np.ndarray, z_lo: float, upper2: np.ndarray, z_hi: float) -> np.ndarray:
    lower = np.concatenate([lower2, np.full((len(lower2), 1), z_lo)], axis=1)
    upper = np.concatenate([upper2, np.full((len(upper2), 1), z_hi)], axis=1)
    return np.concatenate([lower, upper], axis=0)


# ----------------------------------------------------------------------------- the catalogue


@dataclasses.dataclass(frozen=True)
class GeometrySpec:
    """One plug/socket geometry before clearance is applied."""

    geometry_id: str
    shape: str  # family name shown by `srsa tasks list`
    section: str  # which section builder: round, square, rectangle, ...
    width: float  # m, the size parameter of the section (see the section builders)
    depth: float  # m, hole depth = insertion depth
    params: tuple = ()  # extra section parameters
    step_ratio: float = 0.0  # stepped plugs: narrow part scale; 0 = not stepped
    step_length: float = 0.0  # stepped plugs: fraction of the depth that is narrow
    chamfer: float = 0.0  # m, 45 degree chamfer at the plug tip; 0 = none


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    task_id: str
    geometry: GeometrySpec
    clearance: float  # m per side
    friction: float


_SECTION_BUILDERS = {
    "round": lambda w, p: section_round(w, *p),
    "square": lambda w, p: section_square(w),
    "rectangle": lambda w, p: section_rectangle(w, *p),
    "hexagon": lambda w, p: section_hexagon(w),
    "triangle": lambda w, p: section_triangle(w),
    "plus": lambda w, p: section_plus(w, *p),
    "star": lambda w, p: section_star(w, *p),
    "keyed": lambda w, p: section_keyed(w, *p),
    "d": lambda w, p: section_d(w, *p),
    "l": lambda w, p: section_l(w, *p),
}


def build_section(geometry: GeometrySpec) -> Section:
    return centered(_SECTION_BUILDERS[geometry.section](geometry.width, geometry.params))


def _geometry(token, shape, section, width_mm, depth_mm, params=(), **kw) -> GeometrySpec:
    geometry_id = f"{token}-w{width_mm:g}-d{depth_mm:g}"
    return GeometrySpec(
        geometry_id, shape, section, width_mm * MM, depth_mm * MM, tuple(params), **kw
    )


def _geometries() -> list[GeometrySpec]:
    g = _geometry
    return [
        g("round8", "round", "round", 12, 15, (8,)),
        g("round8", "round", "round", 8, 10, (8,)),
        g("round8", "round", "round", 20, 25, (8,)),
        g("round8", "round", "round", 25, 40, (8,)),
        g("round10", "round", "round", 16, 20, (10,)),
        g("round10", "round", "round", 6, 5, (10,)),
        g("square", "square", "square", 12, 12),
        g("square", "square", "square", 8, 8),
        g("square", "square", "square", 20, 30),
        g("rect50", "rectangle", "rectangle", 16, 15, (0.5,)),
        g("rect60", "rectangle", "rectangle", 24, 20, (0.6,)),
        g("rect60", "rectangle", "rectangle", 10, 10, (0.6,)),
        g("hex", "hexagon", "hexagon", 14, 15),
        g("hex", "hexagon", "hexagon", 22, 30),
        g("hex", "hexagon", "hexagon", 9, 8),
        g("tri", "triangle", "triangle", 15, 12),
        g("tri", "triangle", "triangle", 22, 25),
        g("tri", "triangle", "triangle", 10, 10),
        g("plus", "plus", "plus", 16, 15, (0.36,)),
        g("plus", "plus", "plus", 24, 25, (0.3,)),
        g("plus", "plus", "plus", 12, 10, (0.4,)),
        g("star4", "star", "star", 18, 15, (4, 0.5)),
        g("star4", "star", "star", 24, 20, (4, 0.55)),
        g("star4", "star", "star", 14, 12, (4, 0.6)),
        g("keyed", "keyed_round", "keyed", 14, 15, (0.5, 0.3)),
        g("keyed", "keyed_round", "keyed", 20, 25, (0.4, 0.25)),
        g("keyed", "keyed_round", "keyed", 12, 10, (0.6, 0.3)),
        g("dshape", "d", "d", 12, 12, (0.5,)),
        g("dshape", "d", "d", 18, 20, (0.6,)),
        g("dshape", "d", "d", 25, 35, (0.4,)),
        g("lshape", "l", "l", 16, 15, (0.45,)),
        g("lshape", "l", "l", 22, 25, (0.4,)),
        g("lshape", "l", "l", 12, 10, (0.5,)),
        g("stepsq60", "stepped", "square", 16, 20, step_ratio=0.6, step_length=0.4),
        g("stepsq50", "stepped", "square", 22, 30, step_ratio=0.5, step_length=0.5),
        g("steprect60", "stepped", "rectangle", 18, 25, (0.6,), step_ratio=0.6, step_length=0.4),
        g("chamround8", "chamfered", "round", 14, 15, (8,), chamfer=1.5 * MM),
        g("chamsquare", "chamfered", "square", 12, 12, chamfer=1.2 * MM),
        g("chamhex", "chamfered", "hexagon", 18, 20, chamfer=1.5 * MM),
    ]


# Variants per geometry: (clearance mm, friction). Geometry g takes its base pair from these
# cycles and two more tasks that change only the friction or only the clearance.
_CLEARANCES_MM = (0.5, 0.3, 0.75, 0.2, 1.0, 0.1, 0.4)
_FRICTIONS = (0.5, 1.0, 0.3, 2.0, 5.0, 10.0, 0.8)


def task_id_for(geometry_id: str, clearance: float, friction: float) -> str:
    return f"{geometry_id}-c{clearance / MM:.2f}-f{friction:g}"


def _variants(index: int) -> list[tuple[float, float]]:
    n = len(_CLEARANCES_MM)
    base_c, base_f = _CLEARANCES_MM[index % n], _FRICTIONS[index % n]
    other_f = _FRICTIONS[(index + 3) % n]
    other_c = _CLEARANCES_MM[(index + 2) % n]
    return [(base_c, base_f), (base_c, other_f), (other_c, base_f)]


def catalogue() -> dict[str, TaskSpec]:
    """Every procedural task spec by id, in a stable order. Cheap: builds no meshes."""
    return dict(_catalogue())


@functools.cache
def _catalogue() -> dict[str, TaskSpec]:
    specs = {}
    for index, geometry in enumerate(_geometries()):
        for clearance_mm, friction in _variants(index):
            clearance = clearance_mm * MM
            task_id = task_id_for(geometry.geometry_id, clearance, friction)
            specs[task_id] = TaskSpec(task_id, geometry, clearance, friction)
    return specs


EASY_TASK_ID = "round8-w12-d15-c0.50-f0.5"
SMOKE_TASK_IDS = [
    "square-w8-d8-c0.50-f0.5",
    "round8-w8-d10-c0.30-f1",
    "tri-w15-d12-c0.30-f1",
    "hex-w9-d8-c0.50-f0.5",
]


# ----------------------------------------------------------------------------- building a task


def _socket_half_width(hole_polygons: list[np.ndarray], width: float) -> float:
    extent = max(float(np.abs(p).max()) for p in hole_polygons)
    return extent + max(MIN_WALL, WALL_FRACTION * width)


def build_task(spec: TaskSpec) -> Task:
    """Meshes, convex pieces, mass and grasp of one procedural task."""
    geometry = spec.geometry
    section = build_section(geometry)
    floor = FLOOR_THICKNESS
    top = floor + geometry.depth
    plug_top = top + PLUG_PROTRUSION
    center = section.center

    # Plug: (section, z_lo, z_hi) layers from the bottom; the lowest may start chamfered.
    if geometry.step_ratio:
        narrow = section.scaled(geometry.step_ratio)
        z_step = floor + geometry.step_length * geometry.depth
        plug_layers = [(narrow, floor, z_step), (section, z_step, plug_top)]
    else:
        plug_layers = [(section, floor, plug_top)]

    rings: list[PlugRing] = []
    plug_pieces: list[np.ndarray] = []
    for k, (sec, z_lo, z_hi) in enumerate(plug_layers):
        if k == 0 and geometry.chamfer:
            tip = offset_polygon(sec.outline, -geometry.chamfer)
            z_full = z_lo + geometry.chamfer
            rings += [PlugRing(tip, z_lo), PlugRing(sec.outline, z_full)]
            (part,) = sec.parts  # chamfers are for convex sections only
            if 3 * len(part) <= MAX_PIECE_VERTICES:
                top_ring = np.concatenate([part, np.full((len(part), 1), z_hi)], axis=1)
                plug_pieces.append(np.concatenate([loft_piece(tip, z_lo, part, z_full), top_ring]))
            else:
                plug_pieces.append(loft_piece(tip, z_lo, part, z_full))
                plug_pieces.append(prism_piece(part, z_full, z_hi))
        else:
            rings.append(PlugRing(sec.outline, z_lo))
            plug_pieces += [prism_piece(part, z_lo, z_hi) for part in sec.parts]
        if k + 1 == len(plug_layers):
            rings.append(PlugRing(sec.outline, z_hi))
        else:
            rings.append(PlugRing(sec.outline, plug_layers[k + 1][1]))
    plug = plug_mesh(rings, center)

    # Socket: hole layers from the top, each plug layer's section offset by the clearance.
    hole_layers = []
    for k, (sec, z_lo, _) in reversed(list(enumerate(plug_layers))):
        z_hi = top if k + 1 == len(plug_layers) else plug_layers[k + 1][1]
        hole_layers.append(HoleLayer(offset_polygon(sec.outline, spec.clearance), z_lo, z_hi))
    half = _socket_half_width([h.polygon for h in hole_layers], geometry.width)
    socket = socket_mesh(hole_layers, center, half)
    socket_pieces = [prism_piece(box2d(-half, -half, half, half), 0.0, floor)]
    max_2d = MAX_PIECE_VERTICES // 2
    for layer in hole_layers:
        ring = ring_cells(layer.polygon, center, half)
        for poly in merged_ring_pieces(ring, max_2d):
            socket_pieces.append(prism_piece(poly, layer.z_lo, layer.z_hi))

    grasp = np.array([0.0, 0.0, plug_top - GRASP_BELOW_TOP, *GRASP_QUAT])
    return Task(
        id=spec.task_id,
        source="procedural",
        shape=geometry.shape,
        geometry_id=geometry.geometry_id,
        plug_mesh=plug,
        socket_mesh=socket,
        plug_pieces=tuple(np.ascontiguousarray(p, dtype=np.float64) for p in plug_pieces),
        socket_pieces=tuple(np.ascontiguousarray(p, dtype=np.float64) for p in socket_pieces),
        insertion_depth=geometry.depth,
        clearance=spec.clearance,
        friction=spec.friction,
        plug_mass=float(plug.volume) * PLUG_DENSITY,
        grasp_pose=grasp,
    )
