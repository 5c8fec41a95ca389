"""experiments/study-call.sh: one time-limited call of the staged study starts the stages in the
background, waits for them and leaves the hand-off and the log next to EXPORT."""

import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def test_a_call_runs_a_stage_and_brings_back_its_marker_and_log(tmp_path):
    work, out = tmp_path / "work", tmp_path / "out"
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path),
        "PRESET": "test",
        "STUDY_PY": sys.executable,
        "LIMIT": "300",
        "WAIT": "5",
        "EXPORT": str(out / "handoff.tar.xz"),
        "SRSA_CACHE": str(tmp_path / "cache"),
    }
    done = subprocess.run(
        [str(ROOT / "experiments" / "study-call.sh"), str(work), "features"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    assert "every lane has ended" in done.stdout
    with tarfile.open(out / "handoff.tar.xz") as tar:
        assert "stages/features.json" in tar.getnames()
    assert "features: done" in (out / "study.log").read_text()
