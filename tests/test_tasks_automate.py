"""AutoMate importer, convex decomposition in worker processes, hole opening, bad inputs."""

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import trimesh

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before anything imports jax)
from srsa_jax.errors import SrsaError
from srsa_jax.paths import default_automate_dir
from srsa_jax.tasks import automate, decompose
from srsa_jax.tasks.overlap import insertion_overlap

# Meshes whose cold decomposition is quick on the 2-core CPU (CI's cache is cold): 00437 10 s,
# 00141 8 s (2 plug pieces), 00768 29 s (13 plug pieces, loosened). 00190 (27 s) and 00446
# (17 s) added no case of their own. 00855, the loosened task before 00768, took 149 s.
FAST_IDS = ("00437", "00141", "00768")
LOOSENED_IDS = ("00768",)  # its plug and socket need more carved pieces than the caps


def automate_root():
    root = default_automate_dir()
    if root is None or not (root / "mesh").is_dir():
        pytest.skip("AutoMate directory not found: set SRSA_AUTOMATE_DIR")
    return root


def box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(
        extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2)
    )


def peg_in_walls(clearance: float):
    """A 10 mm square peg (bottom at z = 2 mm) in a 20 mm deep socket of 4 walls and a floor."""
    w, c, t, depth = 0.005, clearance, 0.004, 0.020
    hole = w + c
    peg = box([-w, -w, 0.002], [w, w, 0.045])
    parts = [
        box([-hole - t, -hole - t, 0.0], [hole + t, hole + t, 0.002]),
        box([hole, -hole - t, 0.002], [hole + t, hole + t, depth]),
        box([-hole - t, -hole - t, 0.002], [-hole, hole + t, depth]),
        box([-hole, hole, 0.002], [hole, hole + t, depth]),
        box([-hole, -hole - t, 0.002], [hole, -hole, depth]),
    ]
    return peg, parts


# ---------------------------------------------------------------------------------------------
# Geometry measured from meshes (no AutoMate files needed)


def test_insertion_depth_and_clearance_of_peg_in_walls():
    peg, parts = peg_in_walls(clearance=0.0005)
    socket = trimesh.util.concatenate(parts)
    depth = automate.insertion_depth_from_meshes(peg, socket)
    assert depth == pytest.approx(0.018, abs=3e-4)  # wall top 20 mm - peg bottom 2 mm
    assert automate.estimate_clearance(peg, socket, depth) == pytest.approx(0.0005, abs=5e-5)


def pin_between_plates():
    """A 6 mm square pin through a 3 mm base (0.25 mm clearance) between two 25 mm tall plates
    7 mm from its sides (AutoMate 00133's layout)."""
    h, c = 0.003, 0.00025
    pin = box([-h, -h, 0.0], [h, h, 0.040])
    hole = h + c
    socket = trimesh.util.concatenate(
        [
            box([-0.015, -0.015, 0.0], [-hole, 0.015, 0.003]),
            box([hole, -0.015, 0.0], [0.015, 0.015, 0.003]),
            box([-hole, -0.015, 0.0], [hole, -hole, 0.003]),
            box([-hole, hole, 0.0], [hole, 0.015, 0.003]),
            box([-0.012, -0.008, 0.003], [-0.010, 0.008, 0.025]),
            box([0.010, -0.008, 0.003], [0.012, 0.008, 0.025]),
        ]
    )
    return pin, socket


def cap_over_post():
    """A cap (roof at 20.5 mm, skirt down to 5 mm, 3 mm from the post) over a 20 mm post."""
    post = box([-0.003, -0.003, 0.0], [0.003, 0.003, 0.020])
    cap = trimesh.util.concatenate(
        [
            box([-0.008, -0.008, 0.0205], [0.008, 0.008, 0.023]),
            box([-0.008, -0.008, 0.005], [-0.006, 0.008, 0.0205]),
            box([0.006, -0.008, 0.005], [0.008, 0.008, 0.0205]),
            box([-0.006, -0.008, 0.005], [0.006, -0.006, 0.0205]),
            box([-0.006, 0.006, 0.005], [0.006, 0.008, 0.0205]),
        ]
    )
    return cap, post


@pytest.mark.parametrize(
    ("parts", "within_radius", "expected"),
    [(pin_between_plates, 0.003, 0.025), (cap_over_post, 0.0, 0.015)],
)
def test_insertion_depth_clears_socket_parts_beyond_the_lateral_radius(
    parts, within_radius, expected
):
    # The rule "above all socket material within 2 mm" alone frees the pin once it leaves the
    # base (the plates are 7 mm away) and the cap at once (the post is 3 mm inside the skirt);
    # the plug has left the socket only when no cross-section overlaps the socket's hull.
    plug, socket = parts()
    assert automate._lateral_lift(plug, socket, 2e-3, 2.5e-4) == pytest.approx(
        within_radius, abs=3e-4
    )
    depth = automate.insertion_depth_from_meshes(plug, socket)
    assert depth == pytest.approx(expected, abs=5e-4)


def test_fingertip_is_offset_along_hand_z():
    # Hand turned 180 deg about x (z down), 0.13 m above the plug origin: fingertip 0.1034 below.
    hand = np.array([0.001, -0.002, 0.13, 0.0, 1.0, 0.0, 0.0])
    tip = automate.fingertip_pose_from_hand(hand)
    np.testing.assert_allclose(tip[:3], [0.001, -0.002, 0.13 - 0.1034], atol=1e-12)
    np.testing.assert_allclose(tip[3:], hand[3:])


# ---------------------------------------------------------------------------------------------
# Decomposition pieces and the hole


def test_simplified_hull_is_inside_and_capped():
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(400, 3))
    sphere = 0.01 * sphere / np.linalg.norm(sphere, axis=1, keepdims=True)
    simple = decompose.simplify_hull(sphere, max_vertices=32)
    assert len(simple.vertices) <= 32
    # Every kept vertex is an input point, so the kept hull is inside the input hull.
    assert all(np.any(np.all(np.isclose(v, sphere), axis=1)) for v in simple.vertices)
    assert 0.75 < simple.volume_ratio < 1.0
    # Worst dropped point lies outside the kept hull by a sliver of the 10 mm radius.
    assert 0.0 < simple.max_shrink < 0.0015


def test_open_hole_cuts_only_the_bulge():
    peg, parts = peg_in_walls(clearance=0.0005)
    plug_pieces = [peg.vertices]
    walls = [p.vertices.copy() for p in parts]
    # A hull that bulges 0.4 mm past the peg's side (0.9 mm past the real +x wall face).
    walls[1][walls[1][:, 0] < 0.0056, 0] = 0.0046
    real_surface = trimesh.util.concatenate(parts).sample(20000, seed=0)
    before = insertion_overlap(plug_pieces, walls, 0.018)
    assert before == pytest.approx(0.0004)
    opened = decompose.open_hole(plug_pieces, walls, 0.018, 2e-4, socket_points=real_surface)
    assert opened.overlap_before == pytest.approx(0.0004)
    assert opened.overlap_after <= 1e-9
    assert opened.deepest_cut == pytest.approx(0.0004)
    assert opened.opening == 0.0  # the real wall face stays 0.5 mm away from the cut
    assert opened.cuts == 1 and opened.removed_pieces == 0


def test_open_hole_reports_a_cut_into_real_material():
    peg, parts = peg_in_walls(clearance=-0.0003)  # the real socket interferes by 0.3 mm
    real_surface = trimesh.util.concatenate(parts).sample(20000, seed=0)
    walls = [p.vertices for p in parts]
    opened = decompose.open_hole([peg.vertices], walls, 0.018, 1e-4, socket_points=real_surface)
    assert opened.overlap_after <= 1e-9
    assert opened.opening == pytest.approx(0.0003, abs=2e-5)
    assert opened.cuts >= 4  # the four walls (more when split); the floor is below the peg


def test_clip_piece_keeps_the_half_space():
    cube = box([0, 0, 0], [1, 1, 1]).vertices
    half = decompose.clip_piece(cube, np.array([1.0, 0, 0]), 0.25)
    assert half[:, 0].max() == pytest.approx(0.25)
    assert decompose.piece_volume(half) == pytest.approx(0.25)
    assert decompose.clip_piece(cube, np.array([1.0, 0, 0]), -0.1) is None


# ---------------------------------------------------------------------------------------------
# Worker processes


def abort_on_seed_zero(vertices, faces, settings):
    """A worker body that kills its process on the first attempt (seed 0), like coacd 1.0.14."""
    if settings.seed == 0:
        os.abort()
    return [np.asarray(vertices)]


def always_abort(vertices, faces, settings):
    os.abort()


def test_worker_abort_is_survived_with_a_retry():
    cube = box([0, 0, 0], [0.01, 0.01, 0.01])
    attempts = (decompose.CoacdSettings(seed=0), decompose.CoacdSettings(seed=1))
    result = decompose.decompose(cube, 4, attempts, hull_fn=abort_on_seed_zero, timeout_s=60)
    assert result.method == "coacd" and result.settings["seed"] == 1
    assert len(result.attempts) == 1 and "died" in result.attempts[0]
    assert len(result.pieces) == 1 and len(result.pieces[0]) == 8


def test_all_attempts_crashing_falls_back_to_slabs_and_says_so(capsys):
    ring = trimesh.creation.annulus(r_min=0.004, r_max=0.008, height=0.01)
    attempts = (decompose.CoacdSettings(seed=0),)
    result = decompose.decompose(
        ring, 16, attempts, hull_fn=always_abort, timeout_s=60, label="ring.obj"
    )
    assert result.method == "slab-fallback"
    assert 1 < len(result.pieces) <= 16
    assert all(len(p) <= 32 for p in result.pieces)
    warning = capsys.readouterr().err.strip()
    assert warning.startswith("srsa: warning: every coacd attempt on ring.obj failed")
    assert "died" in warning and warning.endswith("slab fallback") and "\n" not in warning


def test_missing_coacd_is_one_line_not_slab_pieces(monkeypatch):
    found = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "coacd" else found(name, *a)
    )
    cube = box([0, 0, 0], [0.01, 0.01, 0.01])
    with pytest.raises(SrsaError, match=r"^coacd is not installed.*pip install coacd"):
        decompose.decompose(cube, 4, timeout_s=60)


# Calls run_isolated at import, with no `if __name__ == "__main__"` guard: the spawned worker
# imports this script again and dies before it has taken its end of the pipe.
# The mesh is large, as a real one is: multiprocessing would block writing it to the dead worker.
UNGUARDED_SCRIPT = """
import numpy as np
from srsa_jax.tasks import decompose
try:
    decompose.run_isolated(np.sum, np.zeros((200_000, 3)), timeout_s=60)
except decompose.WorkerNotStarted as err:
    print(f"error: {err}")
"""


def test_a_worker_dead_at_start_is_one_line_naming_the_fix(tmp_path):
    script = tmp_path / "unguarded.py"
    script.write_text(UNGUARDED_SCRIPT)
    run = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, timeout=90, cwd=tmp_path
    )
    assert run.stdout.startswith("error: a sum worker process died at start (exit code 1)")
    assert '`if __name__ == "__main__":` guard' in run.stdout


def test_run_isolated_reports_exceptions():
    with pytest.raises(decompose.WorkerCrashed, match="ZeroDivisionError"):
        decompose.run_isolated(divmod, 1, 0, timeout_s=60)
    assert decompose.run_isolated(divmod, 7, 2, timeout_s=60) == (3, 1)


# ---------------------------------------------------------------------------------------------
# Bad inputs


def fake_automate(tmp_path, asset_id="99999", plug=b"", socket=b""):
    folder = tmp_path / "automate" / "mesh" / asset_id
    folder.mkdir(parents=True)
    (folder / "asset_plug.obj").write_bytes(plug)
    (folder / "asset_socket.obj").write_bytes(socket)
    grasp = {f"asset_{asset_id}": [0, 0, 0.13, 0, 1, 0, 0]}
    (tmp_path / "automate" / "plug_grasps.json").write_text(json.dumps(grasp))
    return tmp_path / "automate"


def test_missing_directory_says_how_to_point_at_one(tmp_path):
    with pytest.raises(SrsaError, match="SRSA_AUTOMATE_DIR"):
        automate.list_automate_ids(tmp_path / "nowhere")
    with pytest.raises(SrsaError, match="no mesh/ folder"):
        automate.load_automate_task("00004", tmp_path)


def test_unreadable_obj_names_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv("SRSA_CACHE", str(tmp_path / "cache"))
    root = fake_automate(tmp_path, plug=b"\x89PNG\r\n\x1a\n\xff\xfe garbage", socket=b"v 0 0 0\n")
    with pytest.raises(SrsaError, match=r"asset_plug\.obj.*not text"):
        automate.load_automate_task("99999", root)


def test_garbage_text_obj_names_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv("SRSA_CACHE", str(tmp_path / "cache"))
    root = fake_automate(tmp_path, plug=b"this is not\nan obj file\n", socket=b"")
    with pytest.raises(SrsaError, match=r"asset_plug\.obj"):
        automate.load_automate_task("99999", root)


def test_empty_mesh_names_the_file(tmp_path, monkeypatch):
    monkeypatch.setenv("SRSA_CACHE", str(tmp_path / "cache"))
    cube = trimesh.exchange.obj.export_obj(box([0, 0, 0], [0.01, 0.01, 0.01])).encode()
    root = fake_automate(tmp_path, plug=cube, socket=b"# nothing here\nv 0 0 0\nv 1 0 0\n")
    with pytest.raises(SrsaError, match=r"asset_socket\.obj is empty"):
        automate.load_automate_task("99999", root)


def test_missing_obj_names_the_file(tmp_path):
    root = fake_automate(tmp_path)
    (root / "mesh" / "99999" / "asset_socket.obj").unlink()
    assert automate.list_automate_ids(root) == []
    with pytest.raises(SrsaError, match=r"asset_socket\.obj does not exist"):
        automate.load_automate_task("99999", root)


def test_unknown_asset_id_names_close_ones():
    root = automate_root()
    with pytest.raises(SrsaError, match=r"unknown AutoMate asset id '00438'.*00437"):
        automate.load_automate_task("00438", root)


# ---------------------------------------------------------------------------------------------
# The importer on real assemblies


def test_lists_the_catalogue():
    ids = automate.list_automate_ids(automate_root())
    assert len(ids) == len(set(ids)) >= 5 and ids == sorted(ids)
    assert set(FAST_IDS) <= set(ids)


def pieces_mjcf(task) -> str:
    """A scene of the socket's pieces (fixed) and the plug's pieces (free body)."""
    assets, socket_geoms, plug_geoms = [], [], []
    for kind, pieces, geoms in (
        ("socket", task.socket_pieces, socket_geoms),
        ("plug", task.plug_pieces, plug_geoms),
    ):
        for k, piece in enumerate(pieces):
            name = f"{kind}{k}"
            assets.append(
                f'<mesh name="{name}" vertex="{" ".join(f"{v:.7f}" for v in piece.ravel())}"/>'
            )
            geoms.append(f'<geom type="mesh" mesh="{name}" density="8000"/>')
    return f"""<mujoco><asset>{"".join(assets)}</asset><worldbody>
      <body name="socket">{"".join(socket_geoms)}</body>
      <body name="plug"><freejoint/>{"".join(plug_geoms)}</body>
    </worldbody></mujoco>"""


@pytest.fixture(scope="module")
def fast_builds():
    root = automate_root()
    return {asset_id: automate.build_automate_task(asset_id, root) for asset_id in FAST_IDS}


@pytest.mark.parametrize("asset_id", FAST_IDS)
def test_importer_builds_a_task(fast_builds, asset_id):
    build = fast_builds[asset_id]
    task = build.task
    assert (task.id, task.source, task.shape, task.geometry_id) == (
        asset_id,
        "automate",
        "automate",
        asset_id,
    )
    assert 0.004 < task.insertion_depth < 0.08  # REFERENCES.md: 6-71 mm over the 100
    # Carving may leave more pieces than the merge budgets when no merge keeps the path clear
    # (00190's plug: 12).
    assert 1 <= len(task.plug_pieces) <= automate.HARD_PLUG_PIECES
    assert 1 <= len(task.socket_pieces) <= automate.HARD_SOCKET_PIECES
    assert all(4 <= len(p) <= 32 for p in task.plug_pieces + task.socket_pieces)
    worst = insertion_overlap(task.plug_pieces, task.socket_pieces, task.insertion_depth)
    assert worst <= 2e-4
    if asset_id in LOOSENED_IDS:
        # Carving would need more pieces than the caps: the fit is loosened, and recorded.
        assert 2e-4 < task.hole_opening < 5e-3
    else:
        assert 0.0 <= task.hole_opening <= 2e-4  # carving keeps the fit
    assert task.hole_opening <= build.surface_loss + 1e-12
    assert task.friction == 0.5
    assert task.plug_mass == pytest.approx(8000.0 * task.plug_mesh.volume, rel=1e-6)
    assert np.linalg.norm(task.grasp_pose[3:]) == pytest.approx(1.0)
    # The fingertip centre lands on the plug's upper part: within its bounding box (+2 mm; the
    # sampled grasps put 87 of the 100 inside, the rest up to 1.9 mm outside) and in its upper
    # two thirds.
    lo, hi = task.plug_mesh.bounds
    tip = task.grasp_pose[:3]
    assert np.all(tip >= lo - 2e-3) and np.all(tip <= hi + 2e-3)
    assert tip[2] >= lo[2] + 0.3 * (hi[2] - lo[2])
    # Pieces hug the part: every piece vertex is within the part's bounding box (+0.5 mm).
    for mesh, pieces in (
        (task.plug_mesh, task.plug_pieces),
        (task.socket_mesh, task.socket_pieces),
    ):
        lo, hi = mesh.bounds
        assert all(np.all(p >= lo - 5e-4) and np.all(p <= hi + 5e-4) for p in pieces)


def test_pieces_compile_in_mujoco_and_mjx(fast_builds):
    import mujoco
    from mujoco import mjx

    for build in fast_builds.values():
        model = mujoco.MjModel.from_xml_string(pieces_mjcf(build.task))
        assert model.ngeom == len(build.task.plug_pieces) + len(build.task.socket_pieces)
        mjx.put_model(model)


def test_a_cached_build_with_slab_pieces_is_named_on_load(fast_builds, tmp_path, capsys):
    folder = automate.cache_dir() / "automate"
    meta_path = max(folder.glob(f"{FAST_IDS[0]}-*.json"), key=lambda p: p.stat().st_mtime)
    npz_path = meta_path.with_suffix(".npz")
    meta = json.loads(meta_path.read_text())
    meta["methods"] = ["slab-fallback", "coacd"]
    (tmp_path / meta_path.name).write_text(json.dumps(meta))
    assert automate._load_cached(FAST_IDS[0], tmp_path / meta_path.name, npz_path, 0.0)
    warning = capsys.readouterr().err.strip()
    assert warning.startswith(f"srsa: warning: AutoMate task {FAST_IDS[0]} in the cache has slab")
    assert warning.endswith(f"delete {npz_path} to build it again")
    assert automate._load_cached(FAST_IDS[0], meta_path, npz_path, 0.0)
    assert capsys.readouterr().err == ""


def test_second_load_comes_from_the_cache(fast_builds):
    root = automate_root()
    again = automate.build_automate_task(FAST_IDS[0], root)
    assert again.from_cache and again.build_seconds < 5.0
    first = fast_builds[FAST_IDS[0]].task
    assert again.task.insertion_depth == first.insertion_depth
    for a, b in zip(again.task.socket_pieces, first.socket_pieces, strict=True):
        np.testing.assert_array_equal(a, b)
