"""`make bench-learner` on the CPU, tiny: one point-mass run writes learner.json and .md."""

import json

import pytest

from srsa_jax import provenance
from srsa_jax.errors import SrsaError
from srsa_jax.tools import learner_bench

TINY = [
    "network.lstm_size=8",
    "network.actor_hidden_sizes=(8,)",
    "network.critic_hidden_sizes=(8,)",
]


@pytest.mark.slow  # ~22 s on 2 cores: a benchmark tool's own run (make bench-learner)
def test_one_tiny_point_mass_run_writes_the_record(tmp_path):
    argv = ["--out", str(tmp_path), "--only", "point-mass", "--cpu-smoke", "--solo-envs", "8"]
    argv += ["--members", "", "--dtypes", "bfloat16"] + [a for t in TINY for a in ("--set", t)]
    # a run of an earlier call of this commit and card is kept beside the new one
    earlier = {"name": "solo-8-float32", "label": "solo-8", "stage": "point-mass"}
    earlier.update(dtype="float32", members=1, envs_per_member=8)
    earlier.update(env_steps_per_s=5.0, first_iteration_s=1.0)
    stamp = {"card": provenance.card(), "commit": provenance.commit(), "runs": [earlier]}
    (tmp_path / "learner.json").write_text(json.dumps(stamp))
    learner_bench.main(argv)
    record = json.loads((tmp_path / "learner.json").read_text())
    assert record["learner_samples_per_s"]["solo-8"]["float32"] == 5.0
    assert {"card", "commit", "date", "command"} <= set(record)
    assert record["learner_samples_per_s"]["solo-8"]["bfloat16"] > 0
    assert record["first_iteration_s"] > 0 and record["first_iteration_run"] == "solo-8-bfloat16"
    assert "solo-8-bfloat16" in (tmp_path / "learner.md").read_text()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--only", "point-mass,physics"], "unknown stage 'physics'"),
        (["--dtypes", "float16"], "network.compute_dtype='float16' is not one of"),
        (["--solo-envs", "4k"], "'4k' is not a comma-separated list of integers"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, argv, message):
    with pytest.raises(SrsaError, match=message):
        learner_bench.main(["--out", str(tmp_path), "--cpu-smoke", *argv])
