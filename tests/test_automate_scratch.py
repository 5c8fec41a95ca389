"""tools.automate_scratch end to end, tiny: a paused population exits 0 without a record, the same
command continues it to the end, evaluates every seed and writes the JSON and markdown record."""

import json

import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)
from srsa_jax.agents import point_mass
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS
from srsa_jax.tools import automate_scratch

TINY = [
    "--preset",
    "cpu-smoke",
    "--envs",
    "4",
    "--epochs",
    "0.05",  # 410 samples: 4 iterations of 4 envs x 32 steps
    "--set",
    "network.lstm_size=8",
    "--set",
    "network.actor_hidden_sizes=(8,)",
    "--set",
    "network.critic_hidden_sizes=(8,)",
    "--set",
    "checkpoint.interval=0",
]


def _point_mass(task_ids, env_config):
    """The stand-in env: a point mass with one task an id (the insertion env compiles for
    minutes on a CPU; tests/test_curriculum.py covers the curriculum)."""
    assert env_config.reward_mode == "automate" and env_config.curriculum.enabled
    cfg = point_mass.default_config()
    cfg.num_tasks = len(task_ids)
    return point_mass.PointMass(cfg)


def _argv(tmp_path, tasks, *extra):
    out, results = tmp_path / "run", tmp_path / "results" / "scratch"
    return [*TINY, "--tasks", tasks, "--seeds", "2", "--out", str(out)] + [
        "--results",
        str(results),
        *extra,
    ]


def test_pause_then_resume_writes_the_record(tmp_path, capsys):
    tasks = f"{EASY_TASK_ID},{SMOKE_TASK_IDS[0]}"
    paused = automate_scratch.parse_args(_argv(tmp_path, tasks, "--pause-after", "0"))
    assert automate_scratch.run(paused, make_env=_point_mass) == 0
    assert "the same command continues it" in capsys.readouterr().out
    assert not (tmp_path / "results").exists()
    assert (tmp_path / "run" / "population" / "1").is_dir()

    resumed = automate_scratch.parse_args(_argv(tmp_path, tasks))
    assert automate_scratch.run(resumed, make_env=_point_mass) == 0
    assert "resumed the population at iteration 1" in capsys.readouterr().out
    record = json.loads((tmp_path / "results" / "scratch.json").read_text())
    assert record["reward"] == "automate" and record["curriculum"] and not record["sil"]
    assert record["envs_per_run"] == 4 and record["members"] == 4
    assert record["eval_episodes"] >= 100 and record["eval_deterministic"]
    assert record["epochs"] == pytest.approx(4 * 4 * 32 / 8192)
    assert {"card", "commit", "date", "command"} <= set(record)
    assert list(record["tasks"]) == tasks.split(",")
    for row in record["tasks"].values():
        assert row["seeds"] == [0, 1] and len(row["success"]) == 2
        assert 0.0 <= row["mean"] <= 100.0 and row["paper_automate"] is None
    markdown = (tmp_path / "results" / "scratch.md").read_text()
    assert EASY_TASK_ID in markdown and "AutoMate (paper)" in markdown


def test_paper_tasks_are_the_default_and_few_episodes_are_refused():
    args = automate_scratch.parse_args([])
    assert args.tasks == "01029,01036,01079" and args.seeds == 5 and args.epochs == 1000
    config = automate_scratch.scratch_config(args)
    assert config.num_envs == 256 and config.eval.episodes >= 100 and not config.sil.enabled
    assert config.total_env_steps == 1000 * 8192
    members = automate_scratch.scratch_members(["01029", "01036", "01079"], 5)
    assert len(members) == 15 and members[5].name == "01036.s0"
    assert members[5].init.task_index == 1 and not members[5].init.sil
    with pytest.raises(Exception, match="at least 100"):
        automate_scratch.scratch_config(automate_scratch.parse_args(["--episodes", "10"]))


@pytest.mark.slow
def test_procedural_stand_in_with_the_insertion_env(tmp_path):
    """The real env (AutoMate's reward and curriculum on a procedural task): compiles twice."""
    argv = _argv(tmp_path, EASY_TASK_ID, "--pause-after", "0")
    assert automate_scratch.main(argv) == 0
    assert automate_scratch.main(_argv(tmp_path, EASY_TASK_ID)) == 0
    record = json.loads((tmp_path / "results" / "scratch.json").read_text())
    assert len(record["tasks"][EASY_TASK_ID]["success"]) == 2


def test_tasks_run_apart_join_one_record_of_the_same_settings(tmp_path):
    first, second = EASY_TASK_ID, SMOKE_TASK_IDS[0]
    for task in (first, second):
        args = automate_scratch.parse_args(_argv(tmp_path / task, task))
        args.results = tmp_path / "results" / "scratch"
        assert automate_scratch.run(args, make_env=_point_mass) == 0
    record = json.loads((tmp_path / "results" / "scratch.json").read_text())
    assert list(record["tasks"]) == [first, second]
    for row in record["tasks"].values():
        assert {"card", "commit", "date", "command"} <= set(row) and len(row["success"]) == 2
    assert f"--tasks {first}" in record["tasks"][first]["command"]
    markdown = (tmp_path / "results" / "scratch.md").read_text()
    assert first in markdown and second in markdown and "measured on" in markdown
    # another epoch budget is another experiment: its record replaces the table
    other = automate_scratch.merge_records(record, {**record, "epochs": 2.0, "tasks": {}})
    assert other["tasks"] == {}
    same = automate_scratch.merge_records(record, {**record, "tasks": {}})
    assert list(same["tasks"]) == [first, second]


def test_another_population_in_the_same_folder_is_refused(tmp_path):
    """A checkpoint resumes only the members that saved it: other tasks in its folder would
    continue its weights under their names."""
    paused = automate_scratch.parse_args(_argv(tmp_path, EASY_TASK_ID, "--pause-after", "0"))
    assert automate_scratch.run(paused, make_env=_point_mass) == 0
    other = automate_scratch.parse_args(_argv(tmp_path, SMOKE_TASK_IDS[0]))
    with pytest.raises(SrsaError, match="holds the checkpoint of another population"):
        automate_scratch.run(other, make_env=_point_mass)
    assert (tmp_path / "run" / "population" / "1").is_dir()  # left as it was
