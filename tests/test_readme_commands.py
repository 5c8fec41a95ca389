"""The README's CPU quickstart, as written: `make train ... PRESET=cpu-smoke`, then `make eval` of
that run, from a fresh directory (relative run paths, nothing trained before). Minutes on a CPU."""

import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def readme_command(prefix: str, must_have: str) -> list[str]:
    for line in (REPO / "README.md").read_text().splitlines():
        command = line.split("#", 1)[0].strip()
        if command.startswith(prefix) and must_have in command:
            return shlex.split(command)
    raise AssertionError(f"README has no `{prefix} ... {must_have}` line")


@pytest.mark.slow
def test_readme_cpu_smoke_train_then_eval(tmp_path):
    venv = Path(sys.prefix)  # the Makefile's VENV: bin/srsa and bin/python of this interpreter
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    train = readme_command("make train", "PRESET=cpu-smoke")
    evaluate = readme_command("make eval", "POLICY=runs/")
    outputs = []
    for argv in (train, evaluate):
        done = subprocess.run(
            [*argv, "-f", str(REPO / "Makefile"), f"VENV={venv}"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=3600,
        )
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        assert "Traceback" not in done.stderr and "Event loop is closed" not in done.stderr
        outputs.append(done.stdout)
    task = dict(arg.split("=", 1) for arg in train[2:] if "=" in arg)["TASK"]
    assert (tmp_path / "runs" / task / "summary.json").exists()
    assert "done:" in outputs[0] and "after the first window" in outputs[0]
    assert f"{task}: success" in outputs[1] and "95% CI" in outputs[1]
    assert "episodes," in outputs[1]  # the progress lines
