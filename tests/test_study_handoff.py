"""make study-export / study-import: a hand-off over 15 MiB leaves in parts that a GPU call can
return (files of at most 16 MiB) and comes back whole; a missing hand-off is a one-line error."""

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def _make(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        ["make", "-s", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=300
    )


def test_a_large_hand_off_travels_in_parts_and_comes_back_whole(tmp_path):
    work = tmp_path / "work"
    (work / "records").mkdir(parents=True)
    (work / "stages").mkdir()
    noise = np.random.default_rng(0).integers(0, 256, 17 * 2**20, dtype=np.uint8)
    (work / "records" / "big.npz").write_bytes(noise.tobytes())  # xz cannot shrink it
    (work / "stages" / "features.json").write_text('{"stage": "features"}')
    (work / "continual" / "SRSA-s0").mkdir(parents=True)
    (work / "continual" / "SRSA-s0" / "state.json").write_text('{"batches_done": 10}')
    (work / "continual" / "SRSA-s0" / "library").mkdir()  # stays: a library does not travel
    out = tmp_path / "out" / "handoff.tar.xz"
    out.parent.mkdir()
    done = _make("study-export", f"WORK={work}", f"STUDY_OUT={tmp_path / 'none'}", f"EXPORT={out}")
    assert done.returncode == 0, done.stderr
    parts = sorted(out.parent.iterdir())
    assert [p.name for p in parts] == ["handoff.tar.xz.part0", "handoff.tar.xz.part1"]
    assert all(p.stat().st_size <= 16 * 2**20 for p in parts)

    back = tmp_path / "back"
    done = _make("study-import", f"WORK={back}", f"IMPORT={out}")
    assert done.returncode == 0, done.stderr
    assert (back / "records" / "big.npz").read_bytes() == noise.tobytes()
    assert (back / "stages" / "features.json").read_text() == '{"stage": "features"}'
    assert (back / "continual" / "SRSA-s0" / "state.json").read_text() == '{"batches_done": 10}'
    assert not (back / "continual" / "SRSA-s0" / "library").exists()

    done = _make("study-import", f"WORK={back}", f"IMPORT={tmp_path / 'nope.tar.xz'}")
    assert done.returncode != 0
    assert "nope.tar.xz" in done.stderr and "study-export" in done.stderr


def test_a_hand_off_carries_the_parts_asked_for_and_the_results_as_results_preset(tmp_path):
    import tarfile

    work, results = tmp_path / "work", tmp_path / "work" / "results"
    (work / "stages").mkdir(parents=True)
    (work / "stages" / "retrieval.json").write_text("{}")
    (work / "records").mkdir()
    (work / "records" / "a.npz").write_bytes(b"record")
    results.mkdir()
    (results / "retrieval.md").write_text("# Retrieval\n")
    out = tmp_path / "handoff.tar.xz"
    done = _make(
        "study-export",
        "PRESET=test",
        f"WORK={work}",
        f"STUDY_OUT={results}",
        f"EXPORT={out}",
        "PARTS=stages",
    )
    assert done.returncode == 0, done.stderr
    with tarfile.open(out) as tar:
        names = tar.getnames()
        assert tar.extractfile("results/test/retrieval.md").read() == b"# Retrieval\n"
    assert "stages/retrieval.json" in names
    assert not any(name.startswith("records") for name in names)  # PARTS=stages only
    assert not any(str(tmp_path).lstrip("/") in name for name in names)


def test_a_file_that_changes_while_it_is_packed_does_not_lose_the_hand_off(tmp_path):
    """tar's status 1 (a file changed as it was read: a stage still writes beside the export)
    keeps the hand-off; a fatal status (2) is an error and leaves no half-written file."""
    work = tmp_path / "work"
    (work / "stages").mkdir(parents=True)
    (work / "stages" / "features.json").write_text("{}")
    real = shutil.which("tar")
    for status, ok in ((1, True), (2, False)):
        bin_dir = tmp_path / f"bin{status}"
        bin_dir.mkdir()
        (bin_dir / "tar").write_text(f'#!/bin/sh\n"{real}" "$@"\nexit {status}\n')
        (bin_dir / "tar").chmod(0o755)
        out = tmp_path / f"out{status}" / "handoff.tar.xz"
        out.parent.mkdir()
        done = subprocess.run(
            ["make", "-s", "-C", str(ROOT), "study-export", f"WORK={work}", f"EXPORT={out}"]
            + ["STUDY_OUT=none"],  # no results: a small hand-off in one file
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}"},
        )
        assert (done.returncode == 0) is ok, done.stderr
        assert out.exists() is ok
        if not ok:
            assert "study-export: tar failed (2)" in done.stderr
