"""Checked reads (a truncated JSON or .npz file is one SrsaError naming it) and the heartbeat
that breaks long silences."""

import numpy as np
import pytest

from srsa_jax import io
from srsa_jax.errors import SrsaError


def truncate(path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def test_checked_json_and_npz_readers(tmp_path):
    good = tmp_path / "a.json"
    io.atomic_write_json(good, {"x": [1, 2, 3]})
    assert io.read_json(good) == {"x": [1, 2, 3]}
    truncate(good)
    with pytest.raises(SrsaError, match=rf"library entry {good} is corrupt or incomplete"):
        io.read_json(good, "library entry")
    with pytest.raises(SrsaError, match=r"is missing"):
        io.read_json(tmp_path / "none.json")
    matrix = tmp_path / "m.npz"
    io.atomic_save_npz(matrix, success=np.arange(4000.0), count=np.ones(3))
    assert set(io.load_npz(matrix, required=("success",))) == {"success", "count"}
    with pytest.raises(SrsaError, match=r"no other array"):
        io.load_npz(matrix, "transfer matrix", required=("other",))
    truncate(matrix)
    with pytest.raises(SrsaError, match=rf"transfer matrix {matrix} is corrupt or incomplete"):
        io.load_npz(matrix, "transfer matrix")


def test_heartbeat_speaks_only_in_silences():
    import io as text_io
    import time

    from srsa_jax.progress import Heartbeat

    stream = text_io.StringIO()
    with Heartbeat("compiling", every_s=0.1, stream=stream) as beat:
        time.sleep(0.35)
        beat.set("training")
        for _ in range(5):
            beat.say("a line")
            time.sleep(0.02)
    lines = stream.getvalue().splitlines()
    assert lines and all(line.startswith("  ... compiling: 0:00:00 so far") for line in lines)


def test_chunk_progress_says_a_line_every_fifth_of_a_loop_with_its_loss():
    from srsa_jax.progress import ChunkProgress

    lines = []
    progress = ChunkProgress("encoders: ", lines.append, parts=5)
    for chunk in range(10):
        progress("geometry", chunk, 10, np.array([0.5, 0.25]))
    for chunk in range(3):
        progress("dynamics", chunk, 3, 2.0)
    assert len(lines) == 5 + 3
    assert lines[0].startswith("encoders: geometry 2/10 chunks, loss 0.375, 0:00:00 so far")
    assert lines[4].startswith("encoders: geometry 10/10 chunks") and "~0:00:00 left" in lines[4]
    assert lines[-1].startswith("encoders: dynamics 3/3 chunks, loss 2,")
