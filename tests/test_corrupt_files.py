"""A truncated library entry, library index or transfer-matrix file is one SrsaError line naming
the file and saying it is corrupt or incomplete, and nothing else on disk is touched."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from srsa_jax import transfer
from srsa_jax.cli import main as srsa_main
from srsa_jax.errors import SrsaError
from srsa_jax.features import data
from srsa_jax.io import atomic_write_json
from srsa_jax.library import LIBRARY_FILE, SKILL_FILE, PolicyIO, SkillLibrary
from srsa_jax.transfer.plan import ChunkLayout

FINGERPRINT = "0123456789abcdef"


def truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def snapshot(folder: Path) -> dict:
    """Every file and folder under `folder`: its size and mtime (ns)."""
    found = {}
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            path = Path(root) / name
            stat = path.stat()
            found[str(path.relative_to(folder))] = (stat.st_size, stat.st_mtime_ns)
    return found


def assert_one_corrupt_line(message: str, path: Path) -> None:
    assert "\n" not in message.strip(), message
    assert str(path) in message, message
    assert "corrupt" in message or "incomplete" in message, message
    assert "Traceback" not in message, message


def make_library(folder: Path, task_ids=("toy-a", "toy-b")) -> SkillLibrary:
    """A library laid out as SkillLibrary.add writes one (entries are not loaded by readers)."""
    atomic_write_json(
        folder / LIBRARY_FILE, {"format_version": 1, "network_fingerprint": FINGERPRINT}
    )
    for task_id in task_ids:
        (folder / task_id / "checkpoint").mkdir(parents=True)
        (folder / task_id / "checkpoint" / "policy").write_bytes(b"weights")
        atomic_write_json(
            folder / task_id / SKILL_FILE,
            {
                "task_id": task_id,
                "uid": f"uid-{task_id}",
                "network_fingerprint": FINGERPRINT,
                "success": {"rate": 0.5, "episodes": 8},
            },
        )
    return SkillLibrary(folder, PolicyIO(load=lambda path: {}))


def test_truncated_library_entry_is_one_line_and_touches_nothing(tmp_path, capsys):
    library = make_library(tmp_path / "lib")
    skill = tmp_path / "lib" / "toy-b" / SKILL_FILE
    truncate(skill)
    before = snapshot(tmp_path / "lib")

    assert [entry.task_id for entry in library.list()] == ["toy-a"]
    (problem,) = library.problems
    assert problem.task_id == "toy-b"
    assert_one_corrupt_line(problem.reason, skill)
    assert problem.reason.startswith(f"library entry {skill} is corrupt or incomplete")
    for ask in (library.get, library.load_policy_params):
        with pytest.raises(SrsaError) as err:
            ask("toy-b")
        assert_one_corrupt_line(str(err.value), skill)
    assert "toy-b" not in library

    argv = ["--library", str(tmp_path / "lib")]
    assert srsa_main(["library", "show", "toy-b", *argv]) == 2
    captured = capsys.readouterr()
    assert not captured.out
    assert_one_corrupt_line(captured.err, skill)
    # The listing goes on with the good entries and names the bad one in one line.
    assert srsa_main(["library", "list", *argv]) == 0
    out = capsys.readouterr().out
    bad = [line for line in out.splitlines() if "toy-b" in line]
    assert len(bad) == 1 and bad[0].startswith("bad entry toy-b: library entry"), out
    assert_one_corrupt_line(bad[0], skill)
    assert srsa_main(["library", "list", "--json", *argv]) == 0
    (listed,) = json.loads(capsys.readouterr().out)["problems"]
    assert_one_corrupt_line(listed["reason"], skill)
    assert snapshot(tmp_path / "lib") == before


def test_entry_that_is_not_a_json_object_is_corrupt(tmp_path):
    library = make_library(tmp_path / "lib", ("toy-a",))
    skill = tmp_path / "lib" / "toy-a" / SKILL_FILE
    skill.write_text("[1, 2]\n")
    with pytest.raises(SrsaError, match="not a JSON object") as err:
        library.get("toy-a")
    assert_one_corrupt_line(str(err.value), skill)


def test_truncated_library_index_stops_readers_and_writers(tmp_path, capsys):
    library = make_library(tmp_path / "lib")
    index = tmp_path / "lib" / LIBRARY_FILE
    truncate(index)
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "policy").write_bytes(b"weights")
    before = snapshot(tmp_path / "lib")

    calls = (
        library.list,
        library.reference_fingerprint,
        library.rebuild_index,
        lambda: library.get("toy-a"),
        lambda: library.add("toy-c", tmp_path / "new"),
        lambda: library.remove("toy-a"),
    )
    for call in calls:
        with pytest.raises(SrsaError) as err:
            call()
        assert_one_corrupt_line(str(err.value), index)
        assert str(err.value).startswith(f"library index {index} is corrupt or incomplete")
    argv = ["--library", str(tmp_path / "lib")]
    for command in (["list"], ["show", "toy-a"], ["index"], ["remove", "toy-a"]):
        assert srsa_main(["library", *command, *argv]) == 2, command
        captured = capsys.readouterr()
        assert not captured.out, command
        assert_one_corrupt_line(captured.err, index)
    assert snapshot(tmp_path / "lib") == before


def save_matrix(path: Path, sources=("a", "b"), targets=("a", "b", "c")) -> dict:
    identity = {
        "source_ids": list(sources),
        "source_uids": ["" for _ in sources],
        "target_ids": list(targets),
        "seed": 0,
        "episode_length": 5,
        "env_config": None,
    }
    shape = (len(sources), len(targets))
    counts = np.full(shape, 4, np.int64)
    transfer.save_partial(
        path,
        identity,
        4,
        np.arange(np.prod(shape), dtype=np.int64).reshape(shape) % 5,
        counts,
        np.linspace(0.0, 1.0, np.prod(shape)).reshape(shape),
        ChunkLayout(1, 2),
    )
    return identity


def test_truncated_transfer_matrix_is_one_line_and_touches_nothing(tmp_path, capsys):
    path = tmp_path / "run" / transfer.MATRIX_FILE
    identity = save_matrix(path)
    assert transfer.load_partial(path)["identity"] == identity
    assert data.load_transfer_matrix(path).source_ids == ("a", "b")
    truncate(path)
    before = snapshot(tmp_path)

    for load in (transfer.load_partial, data.load_transfer_matrix):
        with pytest.raises(SrsaError) as err:
            load(path)
        assert_one_corrupt_line(str(err.value), path)
        assert str(err.value).startswith(f"transfer matrix {path} is corrupt or incomplete")
    # The CLI that reads matrix files (merging shards) says it in one line and writes nothing.
    assert srsa_main(["cluster", "merge-transfer", str(path.parent), "--out", str(tmp_path / "m")])
    captured = capsys.readouterr()
    assert not captured.out
    assert_one_corrupt_line(captured.err, path)
    assert snapshot(tmp_path) == before and not (tmp_path / "m").exists()


def test_matrix_without_an_array_or_with_a_bad_identity_is_corrupt(tmp_path):
    path = tmp_path / transfer.MATRIX_FILE
    save_matrix(path)
    with np.load(path) as saved:
        arrays = {name: saved[name] for name in saved.files}
    np.savez(path, **{k: v for k, v in arrays.items() if k != "counts"})
    with pytest.raises(SrsaError, match="no counts array") as err:
        transfer.load_partial(path)
    assert_one_corrupt_line(str(err.value), path)
    np.savez(path, **{**arrays, "identity": np.array('{"source_ids": ["a"')})
    with pytest.raises(SrsaError, match="identity") as err:
        transfer.load_partial(path)
    assert_one_corrupt_line(str(err.value), path)
    assert transfer.load_partial(tmp_path / "absent.npz") is None
