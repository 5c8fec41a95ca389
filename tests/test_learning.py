"""The learner learns: point-mass reaching from ~15% to >= 80% deterministic success on CPU, with
and without SIL; and one iteration on the insertion env once it exists."""

import json

import jax
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import checkpoint, evaluate, networks, point_mass, train
from srsa_jax.agents.config import default_config
from srsa_jax.config import apply_overrides
from srsa_jax.errors import SrsaError

SMALL = [
    *point_mass.SMALL_LEARNER,
    "eval.interval=0",
    "eval.episodes=128",
    "checkpoint.interval=0",
    "log_interval=10",
]
EPISODES = 256
THRESHOLD = 0.8


@pytest.fixture(scope="module")
def evaluator():
    return evaluate.make_evaluator(point_mass.PointMass(), EPISODES, 32)


@pytest.mark.parametrize("sil_enabled", [True, False], ids=["sil", "no-sil"])
def test_point_mass_crosses_success_threshold(tmp_path, evaluator, sil_enabled):
    config = apply_overrides(
        default_config(), SMALL + ["total_env_steps=30720", f"sil.enabled={sil_enabled}"]
    )
    env = point_mass.PointMass()
    trainer = train.Trainer(env, config)
    initial = trainer.init_state(config.seed)
    before = evaluator(
        networks.policy_params_from(train.member(initial.params), train.member(initial.normalizer)),
        seed=123,
    )
    summary = train.train(env, config, tmp_path, trainer=trainer, print_fn=lambda *_: None)
    after = evaluator(checkpoint.load_policy_params(tmp_path), seed=123)
    print(
        f"SIL={sil_enabled}: deterministic success {before.success_rate:.3f} -> "
        f"{after.success_rate:.3f} [{after.ci_low:.3f}, {after.ci_high:.3f}] "
        f"after {summary.env_steps} env steps, {summary.wall_time_s:.1f} s"
    )
    assert before.success_rate < 0.4
    assert after.success_rate >= THRESHOLD
    # the host loop wrote its products
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["env_steps"] == summary.env_steps == 30 * 64 * 16
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    assert any(p.name.startswith("events") for p in (tmp_path / "tb").iterdir())
    assert summary.eval_success_rate is not None and summary.eval_success_rate >= THRESHOLD
    if sil_enabled:  # SIL trained; once the policy beats its replay it may rest an iteration
        assert summary.history[-1]["sil_replay_size"] > 0
        assert sum(h["sil_active"] for h in summary.history) >= len(summary.history) // 2


@pytest.mark.slow  # the MJX env's first compile takes minutes on 2 CPU cores
def test_one_iteration_on_the_insertion_env():
    envs = pytest.importorskip("envs")
    if not hasattr(envs, "make_env"):
        pytest.skip("envs.make_env does not exist yet")
    from srsa_jax.tasks.registry import list_task_ids

    task_id = list_task_ids("procedural")[0]
    env_config = envs.default_config()
    env = envs.make_env([task_id], env_config)
    config = apply_overrides(
        default_config(),
        [
            "num_envs=8",
            "ppo.minibatch_size=128",
            "ppo.num_epochs=1",
            "sil.batch_size=64",
            "sil.capacity=2048",
            "network.lstm_size=32",
            "network.actor_hidden_sizes=(32,)",
            "network.critic_hidden_sizes=(32,)",
        ],
    )
    trainer = train.Trainer(env, config)
    state = trainer.init_state(0)
    state, metrics = trainer.iteration(state)
    metrics = jax.device_get(metrics)
    assert int(state.iteration[0, 0]) == 1
    for name in ("policy_loss", "value_loss", "grad_norm", "reward_mean"):
        assert np.isfinite(metrics[name]).all(), name
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(jax.device_get(state.params)))


def test_train_cli_flags_map_onto_the_learner_config():
    from srsa_jax.cli import build_parser
    from srsa_jax.cli.train import learner_config

    parser = build_parser()
    args = parser.parse_args(
        [
            "train",
            "--task",
            "t",
            "--preset",
            "cpu-smoke",
            "--envs",
            "4",
            "--steps",
            "999",
            "--seed",
            "3",
            "--no-sil",
            "--set",
            "ppo.learning_rate=3e-4",
            "--set",
            "ppo.horizon=8",
        ]
    )
    config = learner_config(args)
    assert (config.num_envs, config.total_env_steps, config.seed) == (4, 999, 3)
    assert config.sil.enabled is False and config.ppo.learning_rate == 3e-4
    assert config.ppo.minibatch_size == 4 * 8  # clipped to one minibatch of the whole rollout
    gpu = learner_config(parser.parse_args(["train", "--task", "t"]))
    assert gpu.num_envs == 4096 and gpu.ppo.minibatch_size == 8192 and gpu.sil.enabled
    with pytest.raises(SrsaError, match="unknown preset"):
        learner_config(parser.parse_args(["train", "--task", "t", "--preset", "tpu"]))
