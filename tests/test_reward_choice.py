"""`--reward dense|sparse|automate` reaches the env config wherever a run chooses its reward; a bad
value, or dense with automate in one population, is a one-line error."""

import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)
from envs import insertion, rewards
from srsa_jax.errors import SrsaError
from srsa_jax.tasks import EASY_TASK_ID


class _Built(Exception):
    """Raised by the patched make_env: the config it was given is the test's answer."""


@pytest.fixture
def captured(monkeypatch):
    seen = {}

    def make_env(task_ids, config=None):
        seen["config"] = config
        raise _Built

    import envs

    monkeypatch.setattr(envs, "make_env", make_env)
    return seen


@pytest.mark.parametrize(
    ("reward", "mode", "curriculum"),
    [("dense", "keypoint", False), ("sparse", "sparse", False), ("automate", "automate", True)],
)
def test_reward_config_sets_the_mode_and_automates_curriculum(reward, mode, curriculum):
    cfg = insertion.reward_config(reward)
    assert rewards.canonical_mode(cfg.reward_mode) == mode
    assert cfg.curriculum.enabled == curriculum
    off = insertion.reward_config(reward, ["curriculum.enabled=False"])  # overrides win
    assert not off.curriculum.enabled


def test_unknown_reward_is_one_line():
    with pytest.raises(SrsaError, match="unknown reward 'shaped'; use one of: dense") as err:
        insertion.reward_config("shaped")
    assert "\n" not in str(err.value)


def test_train_cli_passes_automate_to_the_env(captured):
    from srsa_jax.cli import main

    with pytest.raises(_Built):
        main(["train", "--task", EASY_TASK_ID, "--preset", "cpu-smoke", "--reward", "automate"])
    assert captured["config"].reward_mode == "automate"
    assert captured["config"].curriculum.enabled


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--task", EASY_TASK_ID, "--reward", "shaped"],
        ["eval", "--task", EASY_TASK_ID, "--policy", "x", "--reward", "shaped"],
        ["adapt", "--targets", EASY_TASK_ID, "--methods", "automate", "--rewards", "shaped"],
        ["adapt", "--targets", EASY_TASK_ID, "--rewards", "dense,automate"],
    ],
)
def test_cli_reward_errors_are_one_line(argv, capsys, monkeypatch):
    from srsa_jax.agents import checkpoint
    from srsa_jax.cli import main

    monkeypatch.setattr(checkpoint, "load_policy_params", lambda path: None)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("srsa: error: ") and len(err.splitlines()) == 1, err
    assert "reward" in err


def test_adapt_run_and_grid_choose_the_env_reward():
    from srsa_jax import adapt
    from srsa_jax.adapt_grid import env_reward, grid_cells
    from srsa_jax.cli import adapt as cli
    from srsa_jax.cli import build_parser

    args = build_parser().parse_args(["adapt", "--target", "x", "--reward", "automate"])
    cfg = adapt.env_config(cli.config_from_args(args))
    assert cfg.reward_mode == "automate" and cfg.curriculum.enabled
    assert env_reward(["automate", "sparse"]) == "automate"
    assert env_reward(["dense", "sparse"]) == "dense"
    cells = grid_cells(["t"], [0], ["automate"], ["automate", "sparse"])
    assert [c.reward for c in cells] == ["automate", "sparse"]
    with pytest.raises(SrsaError, match="one env reward"):
        grid_cells(["t"], [0], ["automate"], ["dense", "automate"])
