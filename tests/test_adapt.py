"""Adaptation: the retrieved skill carries over through the learner's init path (the first
evaluation of a fine-tuning run is at the source's success, a random init at about zero), curve
bookkeeping by hand, retrieval errors, resumable summaries, the CLI's flags."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # experiments/ is not installed
from experiments import point_mass_world, presets, reports
from srsa_jax import adapt
from srsa_jax.errors import SrsaError
from srsa_jax.library import SkillLibrary

TEST = presets.preset_config("test")


def _config(**changes):
    cfg = adapt.default_config()
    cfg.preset = TEST.learner_preset
    cfg.learner_overrides = tuple(TEST.learner_overrides)
    cfg.eval_episodes = 128
    cfg.update(changes)
    return cfg


@pytest.fixture(scope="module")
def skill(tmp_path_factory, test_artefacts):
    """The test world's specialists (point mass, trained from scratch), shared by the session."""
    _, art = test_artefacts
    root = tmp_path_factory.mktemp("adapt")
    return root, art.library, art.matrix


def test_fine_tuning_starts_at_the_retrieved_skill(skill):
    root, library, matrix = skill
    assert matrix.entry("pm-rot000", "pm-rot000") >= 0.8, "the source skill must solve its task"
    target_env = point_mass_world.point_mass_env(["pm-rot020"])
    cfg = _config(retrieval="geometry", epochs=1, eval_interval=1, zero_shot_episodes=128)
    features = point_mass_world.PointMassFeatures(list(point_mass_world.point_mass_angles()))
    retriever = adapt.space_retriever("geometry", features)
    tuned = adapt.adapt(
        "pm-rot020",
        library,
        cfg,
        root / "tuned",
        retriever=retriever,
        env=target_env,
        print_fn=reports.quiet,
    )
    scratch_cfg = _config(retrieval="none", epochs=1, eval_interval=1)
    scratch = adapt.adapt(
        "pm-rot020", library, scratch_cfg, root / "scratch", env=target_env, print_fn=reports.quiet
    )
    assert tuned.source_id == "pm-rot000" and tuned.variant == "SRSA-geom"
    assert scratch.source_id is None and scratch.variant == "SRSA-noRetr"
    first_tuned = tuned.curve[0]["eval_success"]
    first_scratch = scratch.curve[0]["eval_success"]
    print(
        f"zero-shot {tuned.zero_shot_success:.3f}, after 1 epoch: init {first_tuned:.3f}, "
        f"random {first_scratch:.3f}"
    )
    # A 20 degree rotation keeps most of the skill: the zero-shot success is high, and one
    # epoch of fine-tuning starts there (within binomial noise of 128 episodes) ...
    assert tuned.zero_shot_success >= 0.6
    assert abs(first_tuned - tuned.zero_shot_success) <= 0.2
    # ... while a random policy starts near zero.
    assert first_scratch <= 0.35
    assert first_tuned - first_scratch >= 0.4
    saved = json.loads((root / "tuned" / adapt.SUMMARY_FILE).read_text())
    assert saved["retrieval"]["source_id"] == "pm-rot000"
    assert saved["curve"][0]["epoch"] == 1
    # A finished run is returned as it is, without training again.
    again = adapt.adapt(
        "pm-rot020",
        library,
        cfg,
        root / "tuned",
        retriever=retriever,
        env=target_env,
        print_fn=reports.quiet,
    )
    assert again.wall_time_s == tuned.wall_time_s


def test_epochs_to_reach_by_hand():
    curve = [
        {"epoch": 4, "train_success": 0.3},
        {"epoch": 8, "train_success": 0.55},
        {"epoch": 12, "train_success": 0.75},
        {"epoch": 16, "train_success": 0.7},
    ]
    got = adapt.epochs_to_reach(curve, (0.5, 0.6, 0.7, 0.8))
    assert got == {"0.5": 8, "0.6": 12, "0.7": 12, "0.8": None}
    assert adapt.epochs_to_reach(curve, (0.5,), zero_shot=0.5) == {"0.5": 0}
    assert adapt.success_at(curve, 13) == pytest.approx(0.75)
    assert adapt.success_at(curve, 16, window=2) == pytest.approx(0.725)
    assert np.isnan(adapt.success_at(curve, 3))


def test_learning_curve_from_history():
    history = [
        {"iteration": 1, "env_steps": 10},
        {"iteration": 2, "env_steps": 20, "train_success_rate": 0.25, "train_return": 1.0},
        {"iteration": 3, "env_steps": 30, "eval_success_rate": 0.5},
    ]
    curve = adapt.learning_curve(history)
    assert [p["epoch"] for p in curve] == [1, 2, 3]
    assert adapt.success_series(curve) == ([2], [0.25])
    assert adapt.success_series(curve, "eval_success") == ([3], [0.5])


def test_variant_names():
    assert adapt.variant_name(_config()) == "SRSA"
    assert adapt.variant_name(_config(sil=False)) == "SRSA-noSIL"
    assert adapt.variant_name(_config(retrieval="geometry")) == "SRSA-geom"
    assert adapt.variant_name(_config(retrieval="none")) == "SRSA-noRetr"
    assert adapt.variant_name(_config(from_scratch=True, sil=False)) == "AutoMate"


def test_learner_config_epochs_and_sil():
    lcfg = adapt.learner_config(_config(epochs=7, sil=False, seed=3))
    assert lcfg.total_env_steps == 7 * lcfg.num_envs * lcfg.ppo.horizon
    assert not lcfg.sil.enabled and lcfg.seed == 3 and lcfg.log_interval == 1
    with pytest.raises(SrsaError, match="preset"):
        adapt.learner_config(_config(preset="nope"))


def test_retrieval_needs_other_skills(tmp_path):
    empty = SkillLibrary(tmp_path / "empty")
    with pytest.raises(SrsaError, match="no skill other than"):
        adapt.retrieve_source(empty, "pm-rot020", "geometry", lambda t, s: [])
    with pytest.raises(SrsaError, match="needs task features"):
        adapt.retrieve_source(empty, "pm-rot020", "geometry", None)
    none = adapt.retrieve_source(empty, "pm-rot020", "none", None)
    assert none.source_id is None
    with pytest.raises(SrsaError, match="unknown retrieval method"):
        adapt.feature_retriever("nearest", lambda ids: {})


def test_cli_flags_map_to_the_config():
    from srsa_jax.cli import adapt as cli
    from srsa_jax.cli import build_parser

    args = build_parser().parse_args(
        [
            "adapt",
            "--target",
            "x",
            "--library",
            "lib",
            "--from-scratch",
            "--no-sil",
            "--reward",
            "sparse",
            "--seed",
            "4",
            "--preset",
            "cpu-smoke",
        ]
    )
    cfg = cli.config_from_args(args)
    assert adapt.variant_name(cfg) == "AutoMate"
    assert cfg.reward_mode == "sparse" and cfg.seed == 4 and cfg.preset == "cpu-smoke"
