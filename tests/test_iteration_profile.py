"""tools.iteration_profile on the CPU, tiny: every phase of an iteration is timed and written."""

import json

import pytest

from srsa_jax.tools import iteration_profile

TINY = [
    "network.lstm_size=8",
    "network.actor_hidden_sizes=(8,)",
    "network.critic_hidden_sizes=(8,)",
    "sil.capacity=512",
]


@pytest.mark.slow  # ~38 s on 2 cores: a benchmark tool's own run (make bench-iteration)
def test_every_phase_is_timed_and_the_record_written(tmp_path):
    out = tmp_path / "profile.json"
    argv = ["--tasks", "point-mass", "--members", "2", "--envs-per-member", "8"]
    argv += ["--repeats", "1", "--eval-episodes", "4", "--json", str(out)]
    argv += [a for t in TINY for a in ("--set", t)]
    assert iteration_profile.main(argv) == 0
    record = json.loads(out.read_text())
    phases = record["phases"]
    for name in (*iteration_profile.PHASES, "iteration", "evaluation_4_episodes"):
        assert phases[name]["s"] > 0, name
        assert not phases[name].get("derived"), name
    assert record["samples"] == 2 * 8 * record["horizon"]
    assert {"card", "commit", "date", "command"} <= set(record)
    assert "| ppo |" in out.with_suffix(".md").read_text()
