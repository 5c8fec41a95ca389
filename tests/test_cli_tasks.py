"""`srsa tasks list/show/export` through srsa_jax.cli.main (CPU, a few seconds)."""

import json

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax import cli
from srsa_jax.cli.tasks import BARE_LIFT, export_bare_scene
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS, get_task, list_task_ids


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_list_procedural(capsys):
    code, out, _ = _run(capsys, "tasks", "list", "--source", "procedural")
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0].split() == ["id", "source", "shape", "depth_mm", "clearance_mm", "friction"]
    rows = [line.split() for line in lines[1:-1]]
    assert len(rows) == len(list_task_ids("procedural")) >= 100
    assert lines[-1] == f"{len(rows)} tasks"
    by_id = {row[0]: row for row in rows}
    assert by_id[EASY_TASK_ID] == [EASY_TASK_ID, "procedural", "round", "15", "0.50", "0.5"]
    assert {row[1] for row in rows} == {"procedural"}


def test_list_automate_when_available(capsys, tmp_path):
    pytest.importorskip("srsa_jax.tasks.automate")
    from srsa_jax.paths import default_automate_dir

    if default_automate_dir() is None:
        pytest.skip("no AutoMate directory (set SRSA_AUTOMATE_DIR or ../shared/automate)")
    code, out, _ = _run(capsys, "tasks", "list", "--source", "automate")
    assert code == 0
    rows = out.strip().splitlines()[1:-1]
    assert len(rows) >= 100 and all(" automate " in row for row in rows)


def test_list_automate_bad_dir_is_one_line_error(capsys, tmp_path):
    code, out, err = _run(capsys, "tasks", "list", "--source", "automate", "--automate-dir",
                          str(tmp_path / "missing"))  # fmt: skip
    assert code == 2 and out == ""
    assert err.startswith("srsa: error: ") and len(err.strip().splitlines()) == 1


def test_show_prints_aligned_summary(capsys):
    code, out, _ = _run(capsys, "tasks", "show", "square-w8-d8-c0.50-f0.5")
    assert code == 0
    lines = out.strip().splitlines()
    keys = list(get_task("square-w8-d8-c0.50-f0.5").summary())
    assert [line.split(":")[0].strip() for line in lines] == keys
    assert len({line.index(" : ") for line in lines}) == 1  # one column of colons
    values = {line.split(" : ")[0].strip(): line.split(" : ")[1] for line in lines}
    assert values["insertion_depth_mm"] == "8.0"
    assert values["clearance_mm"] == "0.5"
    assert values["plug_extent_mm"] == "8 8 33"
    assert values["socket_pieces"] == "5"


def test_unknown_id_is_one_line_error_with_close_ids(capsys, tmp_path):
    for argv in (["show", "hex-w9-d8-c0.5-f0.5"], ["export", "hex-w9-d8-c0.5-f0.5", str(tmp_path)]):
        code, out, err = _run(capsys, "tasks", *argv)
        assert code == 2 and out == ""
        assert len(err.strip().splitlines()) == 1
        assert "unknown task id" in err and "hex-w9-d8-c0.50-f0.5" in err


@pytest.mark.parametrize(
    "task_id", SMOKE_TASK_IDS + ["plus-w16-d15-c1.00-f0.5", "stepsq60-w16-d20-c0.50-f10"]
)
def test_bare_export_loads_and_plug_drops_into_the_hole(task_id, tmp_path):
    """The bare scene compiles; a plug let go 3 mm above its assembled pose settles into it."""
    mujoco = pytest.importorskip("mujoco")
    task = get_task(task_id)
    path = export_bare_scene(task, tmp_path)
    model = mujoco.MjModel.from_xml_path(str(path))
    plug = model.body("plug").id
    assert model.body_mass[plug] == pytest.approx(task.plug_mass, rel=1e-6)
    data = mujoco.MjData(model)
    assert data.qpos[2] == pytest.approx(BARE_LIFT)
    data.qpos[2] = 0.003
    for _ in range(400):
        mujoco.mj_step(model, data)
    vertices = np.asarray(task.plug_mesh.vertices)
    moved = vertices @ data.xmat[plug].reshape(3, 3).T + data.xpos[plug]
    bottom = vertices[:, 2] < vertices[:, 2].min() + 1e-9
    # Resting on the floor (within the soft contact's give), bottom within the clearance.
    assert np.abs(moved[bottom, 2] - vertices[bottom, 2]).max() < 0.3e-3
    assert np.abs(moved[bottom, :2] - vertices[bottom, :2]).max() < task.clearance + 0.1e-3


def test_export_command_writes_a_scene_mujoco_opens(capsys, tmp_path):
    mujoco = pytest.importorskip("mujoco")
    for extra in (["--bare"], []):
        code, out, _ = _run(capsys, "tasks", "export", EASY_TASK_ID, str(tmp_path), *extra)
        assert code == 0
        path = out.split("wrote ", 1)[1].split(";", 1)[0]
        model = mujoco.MjModel.from_xml_path(path)
        assert model.nbody >= 3  # world, socket, plug (and the robot in the full scene)


def test_automate_listing_numbers_come_from_cache_records(monkeypatch, tmp_path):
    from srsa_jax.cli.tasks import _automate_cached_numbers

    monkeypatch.setenv("SRSA_CACHE", str(tmp_path))
    folder = tmp_path / "automate"
    folder.mkdir()
    record = {"insertion_depth": 0.0304, "clearance": 0.0005, "friction": 0.5}
    (folder / "01029-abc.json").write_text(json.dumps(record))
    (folder / "01036-abc.json").write_text("{not json")
    numbers = _automate_cached_numbers(["01029", "01036", "01041"])
    assert numbers == {"01029": record}


def test_two_tasks_exported_to_one_folder_keep_their_own_meshes(tmp_path):
    mujoco = pytest.importorskip("mujoco")
    from envs.scene import export_scene

    def mesh_vertices(path):
        return mujoco.MjModel.from_xml_path(str(path)).mesh_vert.copy()

    first = export_scene(get_task(EASY_TASK_ID), tmp_path)
    before = mesh_vertices(first)
    second = export_scene(get_task("hex-w9-d8-c0.50-f0.5"), tmp_path)
    np.testing.assert_array_equal(mesh_vertices(first), before)
    assert mesh_vertices(second).shape != before.shape or not np.allclose(
        mesh_vertices(second), before
    )
