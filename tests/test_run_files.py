"""Run folders through relative paths (orbax needs absolute ones), and broken files: a truncated
checkpoint, metadata, JSON or .npz is one SrsaError naming it, with nothing on disk touched."""

import os
from pathlib import Path

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import io
from srsa_jax.agents import checkpoint, evaluate, point_mass, train
from srsa_jax.agents.config import default_config
from srsa_jax.config import apply_overrides
from srsa_jax.errors import SrsaError

SMALL = [
    "num_envs=16",
    "ppo.horizon=16",
    "ppo.minibatch_size=128",
    "ppo.num_epochs=1",
    "sil.batch_size=64",
    "sil.capacity=512",
    "network.lstm_size=16",
    "network.actor_hidden_sizes=(32,)",
    "network.critic_hidden_sizes=(32,)",
    "eval.episodes=8",
    "checkpoint.interval=1",
]


def config_for(iterations: int, *extra: str):
    return apply_overrides(
        default_config(), [*SMALL, f"total_env_steps={iterations * 256}", *extra]
    )


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def env():
    return point_mass.PointMass()


@pytest.fixture(scope="module")
def trainer(env):
    return train.Trainer(env, config_for(2))


@pytest.fixture(scope="module")
def relative_run(tmp_path_factory, env, trainer):
    """A 2-iteration run trained into the relative folder runs/pm of a fresh directory."""
    here = tmp_path_factory.mktemp("cwd")
    old = Path.cwd()
    os.chdir(here)
    try:
        summary = train.train(env, config_for(2), "runs/pm", trainer=trainer, print_fn=quiet)
    finally:
        os.chdir(old)
    return here, summary


def snapshot(folder: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


def test_train_resume_and_evaluate_through_relative_paths(relative_run, env, trainer, monkeypatch):
    here, summary = relative_run
    monkeypatch.chdir(here)
    assert Path(summary.best_checkpoint).is_absolute()
    assert (here / "runs/pm/checkpoints/2/policy").is_dir() and (here / "runs/pm/best").is_dir()
    params = checkpoint.load_policy_params("runs/pm")  # relative, as `srsa eval --policy` gets it
    result = evaluate.evaluate_policy(env, params, 8, seed=0)
    assert 0 <= result.successes <= 8
    resumed = train.train(
        env, config_for(3), "runs/pm", resume=True, trainer=trainer, print_fn=quiet
    )
    assert resumed.iterations == 3 and (here / "runs/pm/checkpoints/3").is_dir()


def truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def largest(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def copy_run(relative_run, tmp_path) -> Path:
    import shutil

    here, _ = relative_run
    shutil.copytree(here / "runs/pm", tmp_path / "run", ignore=shutil.ignore_patterns("3"))
    shutil.rmtree(tmp_path / "run" / "checkpoints" / "3", ignore_errors=True)
    return tmp_path / "run"


def test_a_truncated_policy_is_one_line_naming_it_and_nothing_is_touched(
    relative_run, tmp_path, capfd
):
    run = copy_run(relative_run, tmp_path)
    step = Path(checkpoint.resolve_policy_dir(run))
    truncate(largest(step / "policy" / "d"))
    before = snapshot(run)
    capfd.readouterr()
    with pytest.raises(SrsaError) as err:
        checkpoint.load_policy_params(run)
    message = str(err.value)
    assert "\n" not in message and f"checkpoint {step} is corrupt or incomplete" in message
    assert snapshot(run) == before
    printed = capfd.readouterr()
    assert "Event loop is closed" not in printed.err + printed.out
    assert "Traceback" not in printed.err


def test_resume_from_a_truncated_state_says_corrupt_not_config(
    relative_run, tmp_path, env, trainer
):
    run = copy_run(relative_run, tmp_path)
    truncate(largest(run / "checkpoints" / "2" / "state"))
    before = snapshot(run)
    with pytest.raises(SrsaError, match=r"checkpoints/2 is corrupt or incomplete") as err:
        train.train(env, config_for(3), run, resume=True, trainer=trainer, print_fn=quiet)
    assert "config" not in str(err.value)
    assert snapshot(run) == before


def test_resume_with_another_network_names_the_differing_array(relative_run, tmp_path, env):
    run = copy_run(relative_run, tmp_path)
    other = train.Trainer(env, config_for(3, "network.lstm_size=8"))
    store = checkpoint.CheckpointStore(run)
    with pytest.raises(SrsaError, match=r"does not match this run: array params\.\S+ has shape"):
        store.restore_training(other, 0)


def test_truncated_checkpoint_metadata_is_named(relative_run, tmp_path):
    run = copy_run(relative_run, tmp_path)
    meta = Path(checkpoint.resolve_policy_dir(run)) / "meta" / "metadata"
    truncate(meta)
    with pytest.raises(SrsaError, match=rf"checkpoint metadata {meta} is corrupt or incomplete"):
        checkpoint.load_policy_params(run)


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


def test_chunked_evaluation_equals_one_call_and_reports_progress(relative_run, env):
    here, _ = relative_run
    params = checkpoint.load_policy_params(here / "runs/pm")
    whole = evaluate.evaluate_policy(env, params, 10, seed=3)
    calls = []
    chunked = evaluate.evaluate_policy(
        env, params, 10, seed=3, chunk=4, progress=lambda *a: calls.append(a)
    )
    assert chunked == whole
    assert [c[:2] for c in calls] == [(4, 10), (8, 10), (10, 10)]
    assert calls[-1][2] == whole.successes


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
