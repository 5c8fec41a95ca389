"""The time-budgeted benchmark suite: steps in their own processes, skipped when they cannot fit."""

import json
import sys

import pytest

from srsa_jax.tools import bench_suite
from srsa_jax.tools.bench_suite import BenchStep

# runpy warns that the module was imported before; running it again as __main__ is the point.
pytestmark = pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")

RECORD = {"bench": "transfer_matrix", "pair_episodes_per_s": 12.5, "mean_success": 0.75}


def python_step(name, need_s, code):
    return BenchStep(name, need_s, ("-c", code))


def test_steps_run_fail_time_out_or_skip_and_suite_json_keeps_each(tmp_path):
    steps = [
        python_step("prints", 0, f"print('warming up'); print({json.dumps(RECORD)!r})"),
        python_step("crashes", 0, "import sys; print('{not json'); sys.exit(3)"),
        python_step("hangs", 0, "import time; print('started', flush=True); time.sleep(60)"),
        python_step("too-long", 1e6, "print('never')"),
    ]
    lines = []
    # The budget leaves the hanging step a few seconds after the margin, then ends the suite.
    suite = bench_suite.run_suite(
        steps, tmp_path, budget_s=bench_suite.MARGIN_S + 8, print_fn=lines.append, commit="abc"
    )
    by_name = {s["name"]: s for s in suite["steps"]}
    assert [s["name"] for s in suite["steps"]] == ["prints", "crashes", "hangs", "too-long"]
    assert by_name["prints"]["status"] == "ok" and by_name["prints"]["records"] == [RECORD]
    assert by_name["crashes"]["status"] == "failed"
    assert by_name["crashes"]["detail"] == "exit status 3" and by_name["crashes"]["records"] == []
    assert by_name["hangs"]["status"] == "timed out" and by_name["hangs"]["seconds"] < 15
    skipped = by_name["too-long"]
    assert skipped["status"] == "skipped" and skipped["detail"].startswith("needs 1000000 s")
    assert (tmp_path / "hangs.log").read_text() == "started\n"  # output up to the stop is kept
    assert not (tmp_path / "too-long.log").exists()
    assert json.loads((tmp_path / "suite.json").read_text()) == json.loads(json.dumps(suite))
    assert suite["commit"] == "abc" and suite["card"] == bench_suite.card_name()
    assert "prints: ok" in lines[1] and "12.5 pair-episodes/s (success 0.75)" in lines[1]
    table = bench_suite.summary_table(suite)
    assert "| crashes | failed (exit status 3) |" in table
    assert bench_suite.unfinished(suite) == ["hangs", "too-long"]
    assert table.endswith("left for another call: --only hangs,too-long")


def test_headlines_of_each_bench_record():
    env = {"rows": [{"batch": 8192, "physics_steps_per_s": 303486.2}]}
    assert bench_suite.headline(env) == "303,486 physics steps/s at 8192"
    train = {"num_envs": 4096, "env_steps_per_s": 51234.6}
    assert bench_suite.headline(train) == "51,235 env steps/s at 4096 envs"
    assert bench_suite.headline({"bench": "env-breakdown"}) == ""


def test_every_plan_step_names_a_module_of_the_project():
    import importlib.util

    for plan in bench_suite.PLANS.values():
        for step in plan:
            assert step.argv[0] == "-m"
            assert importlib.util.find_spec(step.argv[1]) is not None, step


def test_unknown_only_step_is_one_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["bench_suite", "--plan", "cpu", "--only", "env-64,nope"])
    with pytest.raises(SystemExit) as exit_info:
        import runpy

        runpy.run_module("srsa_jax.tools.bench_suite", run_name="__main__", alter_sys=False)
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2
    assert err == (
        "python -m srsa_jax.tools.bench_suite: error: --only nope: not a step of the cpu plan; its "
        "steps are env-64, matrix-2x2-scripted, train-point-mass"
    )


def test_a_steps_xla_flags_are_added_to_its_own_environment_only(tmp_path, monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_base=1")
    code = "import os; print(repr(os.environ.get('XLA_FLAGS')))"
    steps = [
        BenchStep("plain", 0, ("-c", code)),
        BenchStep("flagged", 0, ("-c", code), xla_flags=bench_suite.NO_COMMAND_BUFFERS),
    ]
    bench_suite.run_suite(steps, tmp_path, budget_s=60, print_fn=lambda _: None, commit="abc")
    assert (tmp_path / "plain.log").read_text() == "'--xla_base=1'\n"
    flagged = (tmp_path / "flagged.log").read_text()
    assert flagged == "'--xla_base=1 --xla_gpu_enable_command_buffer='\n"
    profiled = [s for s in bench_suite.PLANS["gpu"] if "--profile" in s.argv]
    assert profiled and all(s.xla_flags == bench_suite.NO_COMMAND_BUFFERS for s in profiled)


def test_srsa_commit_names_the_code_in_every_record(monkeypatch):
    from srsa_jax import library

    library.code_version.cache_clear()
    monkeypatch.setenv("SRSA_COMMIT", "7428956")
    try:
        assert library.code_version() == f"{library.srsa_jax.__version__}+7428956"
    finally:
        library.code_version.cache_clear()
