"""The procedural catalogue, the registry and point clouds (CPU, 30-45 s on 2 cores)."""

import collections
import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import (
    EASY_TASK_ID,
    SMOKE_TASK_IDS,
    get_task,
    list_task_ids,
    procedural,
    sample_point_clouds,
    task_set,
)
from srsa_jax.tasks.overlap import insertion_overlap, pair_penetration

MM = 1e-3
EXPECTED_SHAPES = {
    "round", "square", "rectangle", "hexagon", "triangle", "plus", "star", "keyed_round", "d",
    "l", "stepped", "chamfered",
}  # fmt: skip


@pytest.fixture(scope="module")
def tasks():
    return [get_task(task_id) for task_id in list_task_ids("procedural")]


def _socket_top(task) -> float:
    return procedural.FLOOR_THICKNESS + task.insertion_depth


# ------------------------------------------------------------------ geometry helpers (test-own)


def winding_number(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Generalised winding number of a closed mesh at points (N, 3): ~1 inside, ~0 outside.

    Sum of the signed solid angles of the triangles (F, 3, 3) (Van Oosterom and Strackee).
    """
    a = triangles[None, :, 0] - points[:, None]
    b = triangles[None, :, 1] - points[:, None]
    c = triangles[None, :, 2] - points[:, None]
    la, lb, lc = (np.linalg.norm(v, axis=-1) for v in (a, b, c))
    det = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
    dots = (
        la * lb * lc
        + np.einsum("nfi,nfi->nf", a, b) * lc
        + np.einsum("nfi,nfi->nf", b, c) * la
        + np.einsum("nfi,nfi->nf", c, a) * lb
    )
    return 2 * np.arctan2(det, dots).sum(axis=1) / (4 * np.pi)


def inside_any_piece(points: np.ndarray, pieces) -> np.ndarray:
    inside = np.zeros(len(points), bool)
    for piece in pieces:
        eq = ConvexHull(piece).equations
        inside |= np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-12, axis=1)
    return inside


def triangles_of(mesh) -> np.ndarray:
    return np.asarray(mesh.vertices)[np.asarray(mesh.faces)]


def distance_to_triangle_planes_within(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Per point, the smallest distance to the plane of a triangle whose face contains the point's
    projection (barycentric coordinates in [0, 1] up to 1e-6): 0 for points on the surface."""
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    normal = np.cross(e1, e2)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    rel = points[:, None] - v0[None]  # (N, F, 3)
    height = np.einsum("nfi,fi->nf", rel, normal)
    proj = rel - height[..., None] * normal[None]
    d00, d01, d11 = (e1 * e1).sum(1), (e1 * e2).sum(1), (e2 * e2).sum(1)
    d20, d21 = np.einsum("nfi,fi->nf", proj, e1), np.einsum("nfi,fi->nf", proj, e2)
    denom = d00 * d11 - d01**2
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    inside = (v >= -1e-6) & (w >= -1e-6) & (v + w <= 1 + 1e-6)
    return np.where(inside, np.abs(height), np.inf).min(axis=1)


# ------------------------------------------------------------------ the catalogue


def test_catalogue_size_ids_and_shapes(tasks):
    ids = [t.id for t in tasks]
    assert len(ids) >= 100
    assert len(set(ids)) == len(ids)
    assert all(not task_id.isdigit() for task_id in ids)
    shapes = collections.Counter(t.shape for t in tasks)
    assert set(shapes) == EXPECTED_SHAPES
    assert all(t.source == "procedural" for t in tasks)


def test_constants_name_real_tasks():
    easy = get_task(EASY_TASK_ID)
    assert easy.shape in ("round", "square")
    assert easy.clearance >= 0.5 * MM - 1e-12 and easy.friction <= 1.0
    assert 10 * MM <= easy.insertion_depth <= 15 * MM
    smoke = [get_task(task_id) for task_id in SMOKE_TASK_IDS]
    assert len({t.shape for t in smoke}) == len(smoke) >= 3


def test_parameter_ranges(tasks):
    for t in tasks:
        assert 5 * MM - 1e-12 <= t.insertion_depth <= 40 * MM + 1e-12, t.id
        assert 0.1 * MM - 1e-12 <= t.clearance <= 1.0 * MM + 1e-12, t.id
        assert 0.3 <= t.friction <= 10.0, t.id
        width = max(t.plug_mesh.extents[:2])
        assert 6 * MM - 1e-9 <= width <= 25 * MM + 1e-9, (t.id, width)
        assert 0.0 < t.plug_mass < 0.5, t.id


def test_tasks_share_geometry_and_differ_in_friction_or_clearance(tasks):
    groups = collections.defaultdict(list)
    for t in tasks:
        groups[t.geometry_id].append(t)
    shared = [g for g in groups.values() if len(g) > 1]
    assert len(shared) >= 20
    saw_friction_only = saw_clearance_only = False
    for group in shared:
        for a in group:
            for b in group:
                if a is b:
                    continue
                np.testing.assert_allclose(a.plug_mesh.vertices, b.plug_mesh.vertices)
                assert (a.friction, a.clearance) != (b.friction, b.clearance)
                if a.clearance == b.clearance:
                    saw_friction_only = True
                    for pa, pb in zip(a.socket_pieces, b.socket_pieces, strict=True):
                        np.testing.assert_array_equal(pa, pb)
                if a.friction == b.friction:
                    saw_clearance_only = True
    assert saw_friction_only and saw_clearance_only


def test_build_is_deterministic():
    spec = procedural.catalogue()["plus-w16-d15-c1.00-f5"]
    a, b = procedural.build_task(spec), procedural.build_task(spec)
    np.testing.assert_array_equal(a.socket_mesh.vertices, b.socket_mesh.vertices)
    for pa, pb in zip(
        a.plug_pieces + a.socket_pieces, b.plug_pieces + b.socket_pieces, strict=True
    ):
        np.testing.assert_array_equal(pa, pb)


def test_square_task_numbers_by_hand():
    """square-w8-d8-c0.50: plug 8 x 8 x (8 + 25) mm; block 17 x 17 x 12 mm, hole 9 x 9 x 8 mm."""
    t = get_task("square-w8-d8-c0.50-f0.5")
    assert t.plug_mesh.volume == pytest.approx(8 * 8 * 33 * 1e-9, rel=1e-9)
    assert t.plug_mass == pytest.approx(8 * 8 * 33 * 1e-9 * 8000, rel=1e-9)
    assert t.socket_mesh.volume == pytest.approx((17 * 17 * 12 - 9 * 9 * 8) * 1e-9, rel=1e-9)
    np.testing.assert_allclose(t.plug_mesh.bounds, [[-4e-3, -4e-3, 4e-3], [4e-3, 4e-3, 37e-3]])
    np.testing.assert_allclose(
        t.socket_mesh.bounds, [[-8.5e-3, -8.5e-3, 0], [8.5e-3, 8.5e-3, 12e-3]]
    )
    assert len(t.plug_pieces) == 1 and len(t.socket_pieces) == 5
    np.testing.assert_allclose(t.grasp_pose, [0, 0, 29e-3, 0, 1, 0, 0], atol=1e-12)


def test_octagon_area_by_hand():
    """round8-w12: a regular octagon of circumradius 6 mm has area 2 sqrt(2) r^2."""
    t = get_task(EASY_TASK_ID)
    length = t.insertion_depth + procedural.PLUG_PROTRUSION
    assert t.plug_mesh.volume == pytest.approx(2 * np.sqrt(2) * 6e-3**2 * length, rel=1e-9)


def test_meshes_watertight_and_pieces_fill_them(tasks):
    rng = np.random.default_rng(0)
    for t in tasks:
        for mesh, pieces in ((t.plug_mesh, t.plug_pieces), (t.socket_mesh, t.socket_pieces)):
            assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, t.id
            assert all(len(p) <= 32 for p in pieces), t.id
            piece_volume = sum(ConvexHull(p).volume for p in pieces)
            assert piece_volume == pytest.approx(mesh.volume, rel=0.02), t.id
            # Same solid point by point: inside the mesh exactly where inside some piece.
            lo, hi = mesh.bounds
            probes = lo + rng.random((300, 3)) * (hi - lo)
            in_mesh = winding_number(probes, triangles_of(mesh)) > 0.5
            in_pieces = inside_any_piece(probes, pieces)
            assert np.mean(in_mesh != in_pieces) <= 0.01, t.id
        assert len(t.plug_pieces) <= 4 and len(t.socket_pieces) <= 12, t.id


def test_assembled_pose_plug_rests_on_floor_and_sticks_out(tasks):
    for t in tasks:
        plug_lo, plug_hi = t.plug_mesh.bounds
        assert plug_lo[2] == pytest.approx(procedural.FLOOR_THICKNESS, abs=1e-12), t.id
        assert t.socket_mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)
        assert t.socket_mesh.bounds[1, 2] == pytest.approx(_socket_top(t), abs=1e-12)
        assert 20 * MM <= plug_hi[2] - _socket_top(t) <= 30 * MM, t.id
        position, quat = t.grasp_pose[:3], t.grasp_pose[3:]
        assert np.linalg.norm(quat) == pytest.approx(1.0)
        w, x, y, z = quat
        z_axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        np.testing.assert_allclose(z_axis, [0, 0, -1], atol=1e-12)  # fingertip z points down
        assert plug_hi[2] - position[2] == pytest.approx(8 * MM)
        assert winding_number(position[None], triangles_of(t.plug_mesh))[0] > 0.5, t.id


def test_plug_walls_are_clearance_from_hole_walls(tasks):
    """Points on the plug's vertical faces inside the hole: moving them sideways by 0.9 x the
    clearance never enters the socket; moving by 1.15 x along some direction does (except near a
    reflex corner of the section, where the nearest hole wall is a corner further away)."""
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    dirs = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
    for t in tasks[::2]:
        points, faces = trimesh.sample.sample_surface(t.plug_mesh, 600, seed=1)
        vertical = np.abs(t.plug_mesh.face_normals[faces, 2]) < 1e-9
        zone = (points[:, 2] > procedural.FLOOR_THICKNESS + 0.5 * MM) & (
            points[:, 2] < _socket_top(t) - 0.5 * MM
        )
        wall_points = points[vertical & zone][:40]
        assert len(wall_points) >= 10, t.id
        socket = triangles_of(t.socket_mesh)
        near = (wall_points[:, None] + 0.9 * t.clearance * dirs[None]).reshape(-1, 3)
        assert np.all(winding_number(near, socket) < 0.5), t.id
        far = (wall_points[:, None] + 1.15 * t.clearance * dirs[None]).reshape(-1, 3)
        touches = (winding_number(far, socket) > 0.5).reshape(len(wall_points), len(dirs))
        assert np.mean(touches.any(axis=1)) >= 0.75, t.id


def test_hole_stays_open_along_insertion(tasks):
    """The pieces overlap by at most 0.2 mm on the insertion path (here: exactly touch the floor
    at the assembled pose), and lifted off the floor the closest wall is `clearance` away."""
    for t in tasks:
        worst = insertion_overlap(t.plug_pieces, t.socket_pieces, t.insertion_depth, 20)
        assert worst <= 0.2 * MM, t.id
        assert worst == pytest.approx(0.0, abs=1e-9), t.id  # resting on the floor, no overlap
        # Every pair through the full SAT (insertion_overlap skips pairs whose boxes are apart).
        for lift in (1.2 * MM, 0.5 * t.insertion_depth):
            gaps = [
                -pair_penetration(p + np.array([0, 0, lift]), s)
                for p in t.plug_pieces
                for s in t.socket_pieces
            ]
            assert min(gaps) == pytest.approx(t.clearance, abs=1e-7), (t.id, lift)


def _pieces_mjcf(tasks) -> str:
    """Socket pieces fixed and plug pieces on a free body, for each task; meshes inline."""
    assets, bodies = [], []
    for n, t in enumerate(tasks):
        socket_geoms, plug_geoms = [], []
        for part, pieces, geoms in (
            ("s", t.socket_pieces, socket_geoms),
            ("p", t.plug_pieces, plug_geoms),
        ):
            for k, piece in enumerate(pieces):
                coords = " ".join(f"{v:.9g}" for v in piece.ravel())
                assets.append(f'<mesh name="t{n}{part}{k}" vertex="{coords}"/>')
                geoms.append(f'<geom type="mesh" mesh="t{n}{part}{k}" friction="{t.friction:g}"/>')
        bodies.append(f'<body name="t{n}socket">{"".join(socket_geoms)}</body>')
        bodies.append(f'<body name="t{n}plug"><freejoint/>{"".join(plug_geoms)}</body>')
    return f"""<mujoco><asset>{"".join(assets)}</asset>
      <worldbody>{"".join(bodies)}</worldbody></mujoco>"""


def test_every_task_compiles_in_mujoco_and_mjx(tasks):
    mujoco = pytest.importorskip("mujoco")
    from mujoco import mjx

    distinct = {}
    for t in tasks:  # friction-only variants have identical pieces
        distinct.setdefault((t.geometry_id, t.clearance), t)
    distinct = list(distinct.values())
    assert len(distinct) >= 70
    for t in distinct:
        model = mujoco.MjModel.from_xml_string(_pieces_mjcf([t]))
        assert model.ngeom == len(t.plug_pieces) + len(t.socket_pieces), t.id
        assert model.nmesh == model.ngeom and model.njnt == 1, t.id
    # MJX in batches of tasks (put_model has a fixed cost per call).
    batch = 20
    for start in range(0, len(distinct), batch):
        chunk = distinct[start : start + batch]
        model = mujoco.MjModel.from_xml_string(_pieces_mjcf(chunk))
        mx = mjx.put_model(model)
        assert mx.ngeom == sum(len(t.plug_pieces) + len(t.socket_pieces) for t in chunk)


# ------------------------------------------------------------------ registry


def test_unknown_id_names_close_matches():
    with pytest.raises(SrsaError, match=r"closest: .*round8-w12-d15-c0\.50-f0\.5"):
        get_task("round8-w12-d15-c0.5-f0.5")


def test_task_sets():
    assert task_set("procedural") == list_task_ids("procedural")
    easy = task_set("procedural-easy")
    assert EASY_TASK_ID in easy and len(easy) >= 20
    assert all(procedural.catalogue()[i].clearance >= 0.5 * MM - 1e-12 for i in easy)
    assert len(easy) < len(task_set("procedural"))
    assert task_set("smoke") == list(SMOKE_TASK_IDS)
    pair = f"{EASY_TASK_ID},{SMOKE_TASK_IDS[0]}"
    assert task_set(pair) == [EASY_TASK_ID, SMOKE_TASK_IDS[0]]
    with pytest.raises(SrsaError, match="procedural-easy"):
        task_set("no-such-set")
    with pytest.raises(SrsaError, match="closest"):
        task_set(f"{EASY_TASK_ID},round8-w12-d15-c0.5-f0.5")
    with pytest.raises(SrsaError, match="source"):
        list_task_ids("nonsense")


def test_get_task_is_cached():
    assert get_task(EASY_TASK_ID) is get_task(EASY_TASK_ID)


# ------------------------------------------------------------------ point clouds


def test_point_clouds_shape_determinism_and_surface():
    t = get_task("star4-w18-d15-c0.50-f0.5")
    clouds = sample_point_clouds(t, n=500, seed=3)
    assert set(clouds) == {"plug", "socket", "assembled"}
    for cloud in clouds.values():
        assert cloud.shape == (500, 3) and cloud.dtype == np.float32
    again = sample_point_clouds(t, n=500, seed=3)
    for key in clouds:
        np.testing.assert_array_equal(clouds[key], again[key])
    other = sample_point_clouds(t, n=500, seed=4)
    assert not np.allclose(clouds["plug"], other["plug"])

    plug_tris, socket_tris = triangles_of(t.plug_mesh), triangles_of(t.socket_mesh)
    on_plug = distance_to_triangle_planes_within(clouds["plug"].astype(float), plug_tris)
    on_socket = distance_to_triangle_planes_within(clouds["socket"].astype(float), socket_tris)
    assert on_plug.max() < 1e-6 and on_socket.max() < 1e-6  # float32 rounding only
    assembled = clouds["assembled"].astype(float)
    d_plug = distance_to_triangle_planes_within(assembled, plug_tris)
    d_socket = distance_to_triangle_planes_within(assembled, socket_tris)
    assert np.minimum(d_plug, d_socket).max() < 1e-6
    plug_share = np.mean(d_plug < 1e-6)
    expected = t.plug_mesh.area / (t.plug_mesh.area + t.socket_mesh.area)
    assert plug_share == pytest.approx(expected, abs=0.07)  # area-weighted over both parts


def test_registry_wires_in_the_automate_family(monkeypatch, tmp_path):
    """With an importer and a directory, ids of both families list and load; names resolve."""
    import sys
    import types

    import srsa_jax.tasks as tasks_package
    from srsa_jax.tasks import registry

    (tmp_path / "mesh").mkdir()
    base = get_task(SMOKE_TASK_IDS[0])
    loaded = []

    def load_automate_task(asset_id, root):
        loaded.append((asset_id, root))
        return dataclasses.replace(base, id=asset_id, source="automate", shape="automate")

    fake = types.ModuleType("srsa_jax.tasks.automate")
    fake.list_automate_ids = lambda root: ["01029", "01036"]
    fake.load_automate_task = load_automate_task
    monkeypatch.setitem(sys.modules, "srsa_jax.tasks.automate", fake)
    monkeypatch.setattr(tasks_package, "automate", fake, raising=False)
    registry._automate_ids.cache_clear()
    try:
        both = list_task_ids(automate_dir=tmp_path)
        assert both[-2:] == ["01029", "01036"] and len(both) == len(procedural.catalogue()) + 2
        assert list_task_ids("automate", tmp_path) == ["01029", "01036"]
        assert task_set("automate", tmp_path) == ["01029", "01036"]
        task = get_task("01029", automate_dir=tmp_path)
        assert task.source == "automate" and loaded == [("01029", tmp_path)]
        assert get_task("01029", automate_dir=tmp_path) is task  # cached
        with pytest.raises(SrsaError, match="01029"):
            get_task("01028", automate_dir=tmp_path)
        with pytest.raises(SrsaError, match="mesh"):
            list_task_ids("automate", tmp_path / "missing")
    finally:
        registry._automate_ids.cache_clear()
        registry._get_task.cache_clear()
