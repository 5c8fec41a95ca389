"""Every `python -m` entry point turns bad input into one line on stderr and exit status 2."""

import runpy
import sys

import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

# runpy warns that the module was imported before; running it again as __main__ is the point.
pytestmark = pytest.mark.filterwarnings("ignore:.*found in sys.modules:RuntimeWarning")

BAD_INPUT = [
    ("srsa_jax.tools.env_bench", ["--tasks", "no-such-task"], "unknown task"),
    ("envs.scripted", ["--tasks", "no-such-task"], "unknown task"),
    ("srsa_jax.tools.diagnose", ["--tasks", "no-such-task"], "unknown task"),
    ("srsa_jax.tools.pair_count", ["--tasks", "no-such-task"], "unknown task"),
    ("srsa_jax.tools.profile", ["/no/such/trace/dir"], "no such directory"),
    ("srsa_jax.tools.transfer_bench", ["--task-set", "no-such-task"], "unknown task"),
    ("srsa_jax.tools.transfer_bench", ["--task-set", "smoke", "--targets", "999"], "--targets 999"),
    ("srsa_jax.tools.train_bench", ["--task", "no-such-task"], "unknown task"),
    ("srsa_jax.features.bench", ["--pools", "/no/such/pools.npz"], "--pools /no/such/pools.npz"),
    (
        "srsa_jax.tasks.report",
        ["--source", "automate", "--automate-dir", "/no/such/dir"],
        "/no/such/dir does not exist",
    ),
]


@pytest.mark.parametrize(("module", "argv", "expected"), BAD_INPUT)
def test_bad_input_is_one_line(module, argv, expected, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", [module, *argv])
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_module(module, run_name="__main__", alter_sys=False)
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2
    assert err.startswith(f"python -m {module}: error: ")
    assert expected in err
    assert len(err.splitlines()) == 1, err


@pytest.mark.parametrize("flag", ["--out", "--cache"])
def test_experiment_output_that_is_a_file_fails_before_any_work(
    flag, tmp_path, monkeypatch, capsys
):
    taken = tmp_path / "results.txt"
    taken.write_text("not a directory")
    module = "experiments.retrieval"
    argv = [module, "--preset", "test", "--out", str(tmp_path / "out"), flag, str(taken)]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as exit_info:
        runpy.run_module(module, run_name="__main__", alter_sys=False)
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2
    assert (
        err == f"python -m {module}: error: {flag} {taken} is a file: give a directory "
        "(it is created if missing)"
    )
    assert taken.read_text() == "not a directory"


def test_json_on_stdout_is_only_json(tmp_path):
    # mujoco.mjx prints a notice to stdout when its optional warp backend is absent; a command's
    # own output must stay parseable (`srsa library list --json | jq`).
    import json
    import subprocess

    library = tmp_path / "lib"
    library.mkdir()
    argv = ["srsa_jax", "library", "list", "--json", "--library", str(library)]
    out = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == {"library": str(library), "entries": [], "problems": []}
    assert "Failed to import" not in out.stderr
    # Any import of mjx after srsa_jax, also outside the CLI, prints nothing.
    code = "import srsa_jax; from mujoco import mjx; print('done')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout == "done\n", out


def test_the_command_line_is_built_without_jax():
    # Every `srsa` command builds the whole parser first; were a subcommand's register to import
    # jax (or mjx through it), `srsa tasks list` and `srsa --help` would pay seconds for it.
    import subprocess

    code = "import sys, srsa_jax.cli; srsa_jax.cli.build_parser(); print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout == "False\n", out


def test_retrieve_names_every_retrieval_method():
    from srsa_jax import retrieval
    from srsa_jax.cli import retrieve

    assert tuple(retrieve.SCORE_MEANING) == retrieval.METHODS


def test_override_options_keep_every_value_in_order():
    import argparse

    from ml_collections import ConfigDict

    from srsa_jax.config import add_override_option, apply_overrides

    parser = argparse.ArgumentParser()
    add_override_option(parser, "--set", "learner config", "ppo.lr=3e-4")
    add_override_option(parser, "--env-set", "env config")
    args = parser.parse_args(["--set", "a.b=1", "--env-set", "c=2", "--set", "d=x"])
    assert args.set == ["a.b=1", "d=x"] and args.env_set == ["c=2"]
    assert parser.parse_args([]).set == []
    assert "learner config override, e.g. --set ppo.lr=3e-4 (repeatable)" in " ".join(
        parser.format_help().split()
    )
    config = apply_overrides(ConfigDict({"a": {"b": 0}, "d": "y"}), args.set)
    assert (config.a.b, config.d) == (1, "x")
