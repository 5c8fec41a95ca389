"""Checkpoints: a killed-and-resumed run continues exactly; --init; load_policy needs no trainer."""

import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import checkpoint, evaluate, networks, point_mass, train
from srsa_jax.agents.config import default_config
from srsa_jax.config import apply_overrides
from srsa_jax.errors import SrsaError

STEPS_PER_ITERATION = 16 * 16
BASE = [
    "num_envs=16",
    "ppo.horizon=16",
    "ppo.minibatch_size=128",
    "ppo.num_epochs=2",
    "sil.batch_size=64",
    "sil.capacity=512",
    "network.lstm_size=16",
    "network.actor_hidden_sizes=(32,)",
    "network.critic_hidden_sizes=(32,)",
    "eval.episodes=16",
    "checkpoint.interval=1",
    "checkpoint.keep=5",
]


def config_for(iterations: int, *extra: str):
    return apply_overrides(
        default_config(), BASE + [f"total_env_steps={iterations * STEPS_PER_ITERATION}", *extra]
    )


def quiet(*_):
    pass


@pytest.fixture(scope="module")
def env():
    return point_mass.PointMass()


@pytest.fixture(scope="module")
def trainer(env):
    return train.Trainer(env, config_for(3))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory, env, trainer):
    """A 3-iteration run, trained into the relative folder runs/pm (orbax itself refuses
    relative paths); returned as the absolute path."""
    here = tmp_path_factory.mktemp("uninterrupted")
    old = Path.cwd()
    os.chdir(here)
    try:
        train.train(env, config_for(3), "runs/pm", trainer=trainer, print_fn=quiet)
    finally:
        os.chdir(old)
    return here / "runs" / "pm"


def saved_state(run_dir, step):
    return ocp.StandardCheckpointer().restore(run_dir / "checkpoints" / str(step) / "state")


def test_killed_run_resumes_to_the_same_next_iteration(
    tmp_path, env, trainer, uninterrupted, monkeypatch
):
    monkeypatch.chdir(tmp_path)  # through a relative run folder, as `srsa train --out run`
    train.train(env, config_for(2), "run", trainer=trainer, print_fn=quiet)
    # "kill": nothing of that run survives but its directory; the resumed run restores iteration
    # 2 (parameters, optimisers, normaliser, env states, carries, episode ring, replay, RNG) and
    # does iteration 3.
    summary = train.train(env, config_for(3), "run", resume=True, trainer=trainer, print_fn=quiet)
    assert summary.iterations == 3
    resumed, straight = saved_state(tmp_path / "run", 3), saved_state(uninterrupted, 3)
    leaves_r = jax.tree_util.tree_leaves_with_path(resumed)
    leaves_s = dict(jax.tree_util.tree_leaves_with_path(straight))
    assert len(leaves_r) == len(leaves_s) > 20
    for path, value in leaves_r:
        np.testing.assert_array_equal(value, leaves_s[path], err_msg=jax.tree_util.keystr(path))
    assert int(np.asarray(resumed["iteration"])[0, 0]) == 3
    assert np.asarray(resumed["replay"]["valid"]).any()  # the replay came back too
    # the history of the resumed run continues the interrupted one
    assert [r["iteration"] for r in summary.history] == [1, 2, 3]


def test_best_and_latest_checkpoints_are_kept(uninterrupted):
    steps = sorted(
        int(p.name) for p in (uninterrupted / "checkpoints").iterdir() if p.name.isdigit()
    )
    assert steps == [1, 2, 3]
    best = list((uninterrupted / "best").iterdir())
    assert len([p for p in best if p.name.isdigit()]) == 1
    assert checkpoint.resolve_policy_dir(uninterrupted).parent.name == "best"
    meta = checkpoint.read_meta(checkpoint.resolve_policy_dir(uninterrupted))
    assert (
        meta["actor_obs_size"] == 6
        and meta["action_size"] == 2
        and "success_rate" in meta["metrics"]
    )


def test_load_policy_runs_without_the_trainer_and_matches_evaluation(env, uninterrupted):
    infer, meta = checkpoint.load_policy(uninterrupted / "checkpoints" / "3")
    episodes, seed = 16, 5
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    state = jax.vmap(env.reset)(keys)
    carry = networks.init_policy_carry(episodes, meta["lstm_size"])
    start = jnp.ones((episodes,), bool)
    for _ in range(env.episode_length):
        carry, action = infer(carry, state.obs["state"], start)
        assert action.shape == (episodes, 2) and float(jnp.abs(action).max()) <= 1.0
        state = jax.vmap(env.step)(state, action)
        start = jnp.zeros_like(start)
    params = checkpoint.load_policy_params(uninterrupted / "checkpoints" / "3")
    result = evaluate.evaluate_policy(env, params, episodes, seed)
    assert result.successes == int(np.sum(np.asarray(state.metrics["success"]) > 0.5))
    assert 0.0 <= result.ci_low <= result.success_rate <= result.ci_high <= 1.0


def test_init_from_checkpoint_loads_actor_critic_and_normaliser(env, trainer, uninterrupted):
    bundle = checkpoint.load_agent_bundle(uninterrupted / "checkpoints" / "3")
    state = trainer.init_state(0, bundle.params, bundle.normalizer)
    for got, want in zip(
        jax.tree.leaves(train.member(state.params)),
        jax.tree.leaves(bundle.params),
        strict=True,
    ):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(
        train.member(state.normalizer).mean["state"], bundle.normalizer.mean["state"]
    )
    assert float(np.abs(bundle.normalizer.mean["state"]).sum()) > 0  # a trained normaliser


def test_init_with_mismatched_shapes_names_the_parameter(tmp_path, env, uninterrupted):
    wider = config_for(1, "network.lstm_size=24")
    with pytest.raises(SrsaError, match=r"parameter .*hidden_0.*\(16, 32\).*needs \(24, 32\)"):
        train.train(env, wider, tmp_path, init_path=uninterrupted, print_fn=quiet)


def test_resume_with_a_reseeded_env_and_no_saved_replay(tmp_path, env, trainer):
    extra = ("checkpoint.save_env_state=False", "checkpoint.save_replay=False")
    train.train(env, config_for(2, *extra), tmp_path, trainer=trainer, print_fn=quiet)
    assert not (tmp_path / "checkpoints" / "2" / "state" / "env_state").exists()
    store = checkpoint.CheckpointStore(tmp_path, save_env_state=False, save_replay=False)
    state, history, _ = store.restore_training(trainer, seed=0)
    assert int(np.asarray(state.iteration)[0, 0]) == 2 and len(history) == 2
    assert not np.asarray(state.replay.valid).any()  # replay not saved: restarts empty
    assert not np.asarray(state.ring.valid).any()
    assert np.asarray(state.episode_start).all()  # fresh episodes from a re-seeded reset
    saved = saved_state(tmp_path, 2)
    for got, want in zip(
        jax.tree.leaves(jax.device_get(state.params)), jax.tree.leaves(saved["params"]), strict=True
    ):
        np.testing.assert_array_equal(got, want)
    state, _ = trainer.iteration(state)
    assert int(np.asarray(state.iteration)[0, 0]) == 3


def test_policy_step_vmaps_over_stacked_policies(uninterrupted):
    a = checkpoint.load_policy_params(uninterrupted / "checkpoints" / "1")
    b = checkpoint.load_policy_params(uninterrupted / "checkpoints" / "3")
    stacked = jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)
    obs = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 6))
    carry = jax.tree.map(lambda x: jnp.stack([x, x]), networks.init_policy_carry(5, 16))
    start = jnp.ones((2, 5), bool)
    _, actions = jax.vmap(networks.policy_step)(stacked, carry, obs, start)
    for i, params in enumerate((a, b)):
        _, single = networks.policy_step(
            params, networks.init_policy_carry(5, 16), obs[i], start[i]
        )
        np.testing.assert_allclose(actions[i], single, atol=1e-6)
    assert not np.allclose(actions[0], actions[1])


def test_time_limit_stops_early_with_an_evaluated_checkpoint(tmp_path, env, trainer):
    lines = []
    summary = train.train(
        env, config_for(3, "time_limit_s=1e-6"), tmp_path, trainer=trainer, print_fn=lines.append
    )
    assert summary.iterations == 1
    assert summary.env_steps == STEPS_PER_ITERATION
    assert summary.steady_env_steps_per_s is None  # one window: only the one with the compile
    assert summary.eval_success_rate is not None
    assert checkpoint.CheckpointStore(tmp_path).latest_step() == 1
    assert any("time limit" in line for line in lines)


def test_progress_gives_a_rate_and_time_left_only_after_the_window_with_the_compile(
    tmp_path, env, trainer
):
    lines = []
    summary = train.train(
        env, config_for(3, "log_interval=1"), tmp_path, trainer=trainer, print_fn=lines.append
    )
    first, *rest = summary.history
    assert "env_steps_per_s" not in first and first["first_window_s"] > 0
    assert all(record["env_steps_per_s"] > 0 and "first_window_s" not in record for record in rest)
    assert summary.env_steps_per_s > 0 and summary.steady_env_steps_per_s > 0
    # the summary's rate is the printed windows' together (evaluations and saves left out)
    rates = [record["env_steps_per_s"] for record in rest]
    assert min(rates) * 0.999 <= summary.steady_env_steps_per_s <= max(rates) * 1.001
    progress = [line for line in lines if line.startswith("it ")]
    assert [line.split()[1] for line in progress] == ["1/3", "2/3", "3/3"]
    assert "incl. any compile" in progress[0] and "left" not in progress[0]
    for line in progress[1:]:
        assert "steps/s" in line and "left" in line and "compile" not in line


# ----- relative paths and broken files


def test_evaluate_through_a_relative_policy_path(env, uninterrupted, monkeypatch):
    monkeypatch.chdir(uninterrupted.parent.parent)
    params = checkpoint.load_policy_params("runs/pm")  # as `srsa eval --policy runs/pm` gets it
    assert 0 <= evaluate.evaluate_policy(env, params, 8, seed=0).successes <= 8


def test_chunked_evaluation_equals_one_call_and_reports_progress(env, uninterrupted):
    params = checkpoint.load_policy_params(uninterrupted)
    whole = evaluate.evaluate_policy(env, params, 10, seed=3)
    calls = []
    chunked = evaluate.evaluate_policy(
        env, params, 10, seed=3, chunk=4, progress=lambda *a: calls.append(a)
    )
    assert chunked == whole
    assert [c[:2] for c in calls] == [(4, 10), (8, 10), (10, 10)]
    assert calls[-1][2] == whole.successes


def snapshot(folder: Path) -> dict:
    return {p: (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}


def truncate(path: Path) -> None:
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size // 2)


def largest(folder: Path) -> Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def test_a_truncated_policy_is_one_line_naming_it_and_nothing_is_touched(
    uninterrupted, tmp_path, capfd
):
    run = Path(shutil.copytree(uninterrupted, tmp_path / "run"))
    step = checkpoint.resolve_policy_dir(run)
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
    uninterrupted, tmp_path, env, trainer
):
    run = Path(shutil.copytree(uninterrupted, tmp_path / "run"))
    truncate(largest(run / "checkpoints" / "3" / "state"))
    before = snapshot(run)
    with pytest.raises(SrsaError, match=r"checkpoints/3 is corrupt or incomplete") as err:
        train.train(env, config_for(4), run, resume=True, trainer=trainer, print_fn=quiet)
    assert "config" not in str(err.value)
    assert snapshot(run) == before


def test_resume_with_another_network_names_the_differing_array(uninterrupted, env):
    other = train.Trainer(env, config_for(3, "network.lstm_size=8"))
    with pytest.raises(SrsaError, match=r"does not match this run: array params\.\S+ has shape"):
        checkpoint.CheckpointStore(uninterrupted).restore_training(other, 0)


def test_truncated_checkpoint_metadata_is_named(uninterrupted, tmp_path):
    run = Path(shutil.copytree(uninterrupted, tmp_path / "run"))
    meta = checkpoint.resolve_policy_dir(run) / "meta" / "metadata"
    truncate(meta)
    with pytest.raises(SrsaError, match=rf"checkpoint metadata {meta} is corrupt or incomplete"):
        checkpoint.load_policy_params(run)


SAVE_ON_ANOTHER_DEVICE = """
import sys
from pathlib import Path
import jax, numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from srsa_jax.agents import checkpoint
bundle = checkpoint.load_agent_bundle(sys.argv[1])
tree = {"actor": bundle.params.actor, "critic": bundle.params.critic,
        "normalizer": checkpoint.normalizer_to_dict(bundle.normalizer)}
mesh = Mesh(np.array(jax.devices()[-1:]), ("d",))
tree = jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))
checkpoint.write_policy(Path(sys.argv[2]), tree, bundle.meta)
"""


def test_a_policy_saved_from_devices_this_process_lacks_loads(uninterrupted, tmp_path):
    """A GPU's checkpoint read on a CPU: the saved arrays' sharding names device 3 of 4."""
    import subprocess
    import sys

    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    env["JAX_PLATFORMS"] = "cpu"
    folder = tmp_path / "from-device-3"
    subprocess.run(
        [sys.executable, "-c", SAVE_ON_ANOTHER_DEVICE, str(uninterrupted), str(folder)],
        check=True,
        env=env,
        timeout=300,
    )
    assert jax.device_count() == 1
    with pytest.raises(ValueError, match="Topology mismatch"):
        ocp.StandardCheckpointer().restore(folder / "policy")
    loaded = checkpoint.load_policy_params(folder)
    expected = checkpoint.load_policy_params(uninterrupted)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(expected), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
