"""experiments/nan-call.sh: a time-limited call starts the NaN sweep detached, a later call
finds it running or finished and brings back its log and record; with a carried AutoMate pack,
it and scratch-call.sh started together unpack it once and read the tasks from it."""

import os
import subprocess
import tarfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Stands in for python: its arguments and cache, a line every 2 s, then the record at --out.
FAKE_PYTHON = """#!/bin/sh
echo "args: $* cache: ${SRSA_CACHE:-none}"
for i in 1 2 3 4; do echo "group $i"; sleep 2; done
out=$(echo "$*" | sed 's/.*--out \\([^ ]*\\).*/\\1/')
res=$(echo "$*" | sed -n 's/.*--results \\([^ ]*\\).*/\\1/p')
if [ -n "$res" ]; then echo '{"tasks": {}}' > "$res.json"; echo "# r" > "$res.md"; else
  echo '{"nan_count": 0}' > "$out/nan-sweep.json"; echo "# sweep" > "$out/nan-sweep.md"; fi
"""


def _env(tmp_path, python, limit, pack="no-pack"):
    return {
        **os.environ,
        "NAN_PY": str(python),
        "SCRATCH_PY": str(python),
        "OUT": str(tmp_path / "out"),
        "PACK": str(tmp_path / pack),
        "AP": str(tmp_path / "ap"),
        "LIMIT": str(limit),
    }


def _nan_call(tmp_path, python, limit, pack="no-pack"):
    env = {**_env(tmp_path, python, limit, pack), "WORK": str(tmp_path / "sweep")}
    script = ROOT / "experiments" / "nan-call.sh"
    return subprocess.run(
        [str(script), "--minutes", "5"], env=env, capture_output=True, text=True, timeout=120
    )


def _fake(tmp_path):
    python = tmp_path / "python"
    python.write_text(FAKE_PYTHON)
    python.chmod(0o755)
    return python


def test_a_sweep_outlives_its_call_and_the_next_call_brings_back_its_record(tmp_path):
    python = _fake(tmp_path)
    first = _nan_call(tmp_path, python, limit=35)
    assert first.returncode == 0, first.stderr
    assert "still running" in first.stdout
    assert not (tmp_path / "out" / "nan-sweep.json").exists()
    second = _nan_call(tmp_path, python, limit=120)
    assert second.returncode == 0, second.stderr
    assert "nan-call: done" in second.stdout
    assert (tmp_path / "out" / "nan-sweep.json").read_text().strip() == '{"nan_count": 0}'
    log = (tmp_path / "out" / "nan-sweep.log").read_text()
    assert log.count("args:") == 1, "the second call started the sweep again"
    assert "--tasks all" in log and "--minutes 5" in log and "group 4" in log
    assert "--cached-only" not in log and "cache: none" in log


def test_a_failed_sweep_is_an_error(tmp_path):
    failed = _nan_call(tmp_path, "/bin/false", limit=60)
    assert failed.returncode == 1
    assert "the sweep failed" in failed.stderr


def _tar_xz(path: Path, name: str, text: str) -> None:
    source = path.parent / f"{path.name}.src"
    source.mkdir(parents=True)
    (source / name).parent.mkdir(parents=True, exist_ok=True)
    (source / name).write_text(text)
    with tarfile.open(path, "w:xz") as tar:
        tar.add(source, arcname=".")


def test_both_calls_started_together_share_one_unpacked_pack(tmp_path):
    python = _fake(tmp_path)
    pack = tmp_path / "pack"
    pack.mkdir()
    _tar_xz(pack / "automate.tar.xz", "mesh/00004/asset_plug.obj", "v 0 0 0\n")
    _tar_xz(pack / "pieces.tar.xz", "automate/00004-key.npz", "pieces")
    scratch_env = {**_env(tmp_path, python, 60, "pack"), "WORK": str(tmp_path / "scratch")}
    scratch = subprocess.Popen(
        [str(ROOT / "experiments" / "scratch-call.sh"), "01079"],
        env=scratch_env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sweep = _nan_call(tmp_path, python, limit=60, pack="pack")
    scratch_out, scratch_err = scratch.communicate(timeout=120)
    assert sweep.returncode == 0 and scratch.returncode == 0, sweep.stderr + scratch_err
    assert "nan-call: done" in sweep.stdout and "scratch-call: done" in scratch_out
    ap = tmp_path / "ap"
    assert (ap / "automate" / "mesh" / "00004" / "asset_plug.obj").read_text() == "v 0 0 0\n"
    assert (ap / "cache" / "automate" / "00004-key.npz").read_text() == "pieces"
    log = (tmp_path / "out" / "nan-sweep.log").read_text()
    assert f"--automate-dir {ap}/automate --cache {ap}/cache --cached-only" in log
    assert f"cache: {ap}/cache" in (tmp_path / "out" / "scratch-01079.log").read_text()
