"""experiments/scratch-call.sh: a time-limited call starts the scratch run detached, a later call
finds it running or finished and brings back its log and record; a failed run is an error."""

import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Stands in for python: a line every 2 s, then the record at --results (the real run's outputs).
FAKE_PYTHON = """#!/bin/sh
echo "args: $*"
for i in 1 2 3 4; do echo "it $i"; sleep 2; done
stem=$(echo "$*" | sed 's/.*--results \\([^ ]*\\).*/\\1/')
echo '{"tasks": {}}' > "$stem.json"; echo "# record" > "$stem.md"
"""


def _call(tmp_path, python, limit):
    env = {
        **os.environ,
        "SCRATCH_PY": str(python),
        "OUT": str(tmp_path / "out"),
        "WORK": str(tmp_path / "work"),
        "PACK": str(tmp_path / "no-pack"),
        "LIMIT": str(limit),
    }
    script = ROOT / "experiments" / "scratch-call.sh"
    return subprocess.run(
        [str(script), "01036", "--epochs", "2"],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_a_run_outlives_its_call_and_the_next_call_brings_back_its_record(tmp_path):
    python = tmp_path / "python"
    python.write_text(FAKE_PYTHON)
    python.chmod(0o755)
    first = _call(tmp_path, python, limit=47)
    assert first.returncode == 0, first.stderr
    assert "still running" in first.stdout
    assert not (tmp_path / "out" / "scratch.json").exists()
    second = _call(tmp_path, python, limit=120)
    assert second.returncode == 0, second.stderr
    assert "scratch-call: done" in second.stdout
    assert (tmp_path / "out" / "scratch.json").read_text().strip() == '{"tasks": {}}'
    log = (tmp_path / "out" / "scratch-01036.log").read_text()
    assert log.count("args:") == 1, "the second call started the run again"
    assert "--tasks 01036" in log and "--epochs 2" in log and "it 4" in log


def test_a_failed_run_is_an_error(tmp_path):
    failed = _call(tmp_path, "/bin/false", limit=60)
    assert failed.returncode == 1
    assert "the run failed" in failed.stderr
