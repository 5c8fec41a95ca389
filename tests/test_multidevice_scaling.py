"""The scaling bench's table and its per-device-count children, on virtual CPU devices at tiny
size (the GPU numbers themselves need a multi-GPU machine)."""

import json

import pytest

from srsa_jax.tools import scaling_bench
from srsa_jax.tools.scaling_bench import Row


def test_table_gives_speedup_and_efficiency_against_one_device():
    rows = [
        Row(4, 3.6e6, 3000.0),
        Row(1, 1.0e6, 1000.0),
        Row(2, 1.9e6, None, error="exit 1: out of memory"),
    ]
    table = scaling_bench.scaling_table(rows).splitlines()
    assert table[2] == "| 1 | 1,000,000 | 1.00 | 100% | 1,000 | 1.00 | 100% |"
    assert table[3] == "| 2 | 1,900,000 | 1.90 | 95% | - | - | - | failed: exit 1: out of memory"
    assert table[4] == "| 4 | 3,600,000 | 3.60 | 90% | 3,000 | 3.00 | 75% |"
    verdict = scaling_bench.meets_target(rows)
    assert verdict == {"env_steps_per_s": True, "pair_episodes_per_s": None}
    assert scaling_bench.meets_target([Row(1, 1.0, 1.0), Row(2, 1.7, 2.0)]) == {
        "env_steps_per_s": False,
        "pair_episodes_per_s": True,
    }


def test_children_see_the_requested_devices(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--some_flag=1")
    env = scaling_bench.child_environment(4, virtual_cpu=True)
    assert env["XLA_FLAGS"] == "--some_flag=1 --xla_force_host_platform_device_count=4"
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5,6")
    assert scaling_bench.child_environment(2, virtual_cpu=False)["CUDA_VISIBLE_DEVICES"] == "3,5"
    assert scaling_bench.visible_gpu_count() == 3


@pytest.mark.slow  # two bench processes, each compiling learner and matrix: 74-86 s
def test_tiny_run_on_one_and_two_virtual_devices_writes_the_report(tmp_path, capsys):
    md, js = tmp_path / "scaling.md", tmp_path / "scaling.json"
    argv = ["--virtual-cpu", "--tiny", "--point-mass", "--devices", "1", "2"]
    assert scaling_bench.main(argv + ["--markdown", str(md), "--json", str(js)]) == 0
    rows = json.loads(js.read_text())["rows"]
    assert [r["devices"] for r in rows] == [1, 2]
    for r in rows:
        assert r["error"] is None and r["device_kind"] == "cpu"
        assert r["env_steps_per_s"] > 0 and r["pair_episodes_per_s"] > 0
    text = md.read_text()
    assert "(virtual CPU devices), point mass" in text
    assert text.count("\n| 1 | ") == 1 and text.count("\n| 2 | ") == 1
    assert "training:" in text and "matrix:" in text
