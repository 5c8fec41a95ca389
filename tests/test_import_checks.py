"""The AutoMate importer refuses or warns, never passes silently: a folder missing a mesh, a mesh
with holes, a decomposition that opens the hole past the limit. Meshes are written here."""

import dataclasses
import json

import numpy as np
import pytest
import trimesh

from srsa_jax.cli import main
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import automate, meshio, procedural, registry


def obj(mesh: trimesh.Trimesh) -> bytes:
    return trimesh.exchange.obj.export_obj(mesh).encode()


def cube(size=0.01) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(size, size, size))


def write_folder(root, asset_id, plug: bytes | None, socket: bytes | None):
    folder = root / "mesh" / asset_id
    folder.mkdir(parents=True)
    for name, data in (("asset_plug.obj", plug), ("asset_socket.obj", socket)):
        if data is not None:
            (folder / name).write_bytes(data)
    grasps = root / "plug_grasps.json"
    known = json.loads(grasps.read_text()) if grasps.exists() else {}
    known[f"asset_{asset_id}"] = [0, 0, 0.013, 0, 1, 0, 0]
    grasps.write_text(json.dumps(known))


@pytest.fixture
def root(tmp_path, monkeypatch):
    monkeypatch.setenv("SRSA_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv(automate.MAX_HOLE_OPENING_ENV, raising=False)
    registry._automate_ids.cache_clear()
    registry._get_task.cache_clear()
    yield tmp_path / "automate"
    registry._automate_ids.cache_clear()
    registry._get_task.cache_clear()


def test_a_folder_missing_its_socket_is_named_in_the_listing_and_on_show(root, capsys):
    write_folder(root, "90001", obj(cube()), obj(cube(0.02)))
    write_folder(root, "90002", obj(cube()), None)
    assert main(["tasks", "list", "--source", "automate", "--automate-dir", str(root)]) == 0
    out, err = capsys.readouterr()
    assert "90001" in out and "90002" not in out and "1 tasks" in out
    missing = root / "mesh" / "90002" / "asset_socket.obj"
    assert f"AutoMate task 90002 left out: {missing} does not exist" in err
    assert main(["tasks", "show", "90002", "--automate-dir", str(root)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{missing} does not exist" in err


def test_a_plug_mesh_with_a_hole_is_repaired_and_the_repair_named(root, capsys):
    holed = cube()
    holed.update_faces(np.arange(len(holed.faces)) != 0)  # one triangle gone: a hole
    assert automate.open_edge_count(holed) == 3 and automate.open_edge_count(cube()) == 0
    said = []
    closed, how = automate.closed_mesh(holed, "plug.obj", say=said.append)
    assert automate.open_edge_count(closed) == 0 and closed.is_watertight
    assert closed.volume == pytest.approx(cube().volume, rel=1e-9)  # the cap fills the face
    assert said == [f"mesh file plug.obj is not closed: {how}"]
    assert how == "3 open triangle edges: filled 1 holes with a fan of triangles to each centre"
    # in the importer, before anything is built from it (cached_only: nothing is built here)
    write_folder(root, "90003", obj(holed), obj(cube(0.02)))
    with pytest.raises(SrsaError, match="not in the cache"):
        automate.build_automate_task("90003", root, cached_only=True)
    plug = root / "mesh" / "90003" / "asset_plug.obj"
    assert (
        f"mesh file {plug} is not closed: 3 open triangle edges: filled 1"
        in capsys.readouterr().err
    )


def test_duplicate_vertices_are_merged_and_seams_left_are_measured():
    box = cube()
    corners = box.vertices[box.faces].reshape(-1, 3)
    split = trimesh.Trimesh(corners, np.arange(36).reshape(12, 3), process=False)
    assert automate.open_edge_count(split) == 36  # every triangle on its own vertices
    closed, how = automate.closed_mesh(split, "x.obj", say=lambda _: None)
    assert automate.open_edge_count(closed) == 0 and how.endswith("merged 28 duplicate vertices")
    slit = trimesh.Trimesh(  # two triangles meeting along a T-junction: a seam, no loop
        [[0, 0, 0], [2, 0, 0], [1, 1e-3, 0], [1, -1, 0], [1, 0, 0]],
        [[0, 1, 2], [0, 4, 3]],
        process=False,
    )
    _, repair = meshio.close_holes(slit)
    assert repair.filled_holes == 0 and repair.left_edges == 6
    assert 0 < repair.left_width < 1.5


def loose_task(opening: float, clearance: float = 3e-4):
    task = procedural.build_task(procedural.catalogue()[procedural.EASY_TASK_ID])
    return dataclasses.replace(
        task, id="90004", source="automate", hole_opening=opening, clearance=clearance
    )


def test_a_hole_opened_past_the_limit_is_refused_unless_the_flag_allows_it(root, monkeypatch):
    task = loose_task(3.6e-3)  # the pieces 3.6 mm apart around a 0.3 mm clearance
    build = automate.AutomateBuild(task, 0, 0, 0, 0, 0, ("", ""), (), True, 0, 0, True)
    monkeypatch.setattr(automate, "build_automate_task", lambda *a, **k: build)
    with pytest.raises(SrsaError, match=r"90004: .* open the hole by 3\.60 mm \(limit 0\.30 mm: "):
        automate.load_automate_task("90004", root)
    # within the larger of 0.2 mm and the clearance: kept
    assert automate.check_hole_opening(loose_task(1.5e-4, clearance=1e-4)).id == "90004"
    assert automate.check_hole_opening(loose_task(6.8e-4, clearance=1.25e-3)).id == "90004"
    with pytest.raises(SrsaError, match=r"limit 0\.20 mm"):
        automate.check_hole_opening(loose_task(2.5e-4, clearance=1e-4))
    monkeypatch.setenv(automate.MAX_HOLE_OPENING_ENV, "4")
    assert automate.load_automate_task("90004", root) is task
    monkeypatch.setenv(automate.MAX_HOLE_OPENING_ENV, "1")
    with pytest.raises(SrsaError, match=r"limit 1\.00 mm\), .* --max-hole-opening 3\.60"):
        automate.load_automate_task("90004", root)
    monkeypatch.setenv(automate.MAX_HOLE_OPENING_ENV, "lots")
    with pytest.raises(SrsaError, match="give a limit in mm"):
        automate.load_automate_task("90004", root)


def test_the_cli_flag_sets_the_limit(root, monkeypatch, capsys):
    monkeypatch.setattr(automate, "build_automate_task", lambda *a, **k: None)
    monkeypatch.setenv(automate.MAX_HOLE_OPENING_ENV, "0.2")  # restored after the test
    assert main(["--max-hole-opening", "inf", "tasks", "list", "--source", "procedural"]) == 0
    capsys.readouterr()
    assert automate.max_hole_opening() == float("inf")
