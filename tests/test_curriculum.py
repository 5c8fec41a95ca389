"""AutoMate's start-height curriculum driven per population member: a member's band moves with its
own training success only, its envs reset in it, a reset without a band is the full task, and a
population checkpoint without the env states keeps every member's band."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from envs import rewards
from srsa_jax.agents import point_mass, wrappers
from srsa_jax.agents.config import default_config
from srsa_jax.agents.trainer import MemberInit, Trainer
from srsa_jax.config import apply_overrides

SMALL = [
    "num_envs=4",
    "ppo.horizon=4",
    "ppo.minibatch_size=16",
    "ppo.num_epochs=1",
    "sil.enabled=False",
    "network.lstm_size=8",
    "network.actor_hidden_sizes=(8,)",
    "network.critic_hidden_sizes=(8,)",
]


class _CurriculumPointMass(point_mass.PointMass):
    """A point mass with a curriculum whose task 0 always succeeds and task 1 never; info
    "start_band" keeps the band its episode was reset in."""

    def __init__(self):
        cfg = point_mass.default_config()
        cfg.num_tasks, cfg.episode_length = 2, 4
        super().__init__(cfg)
        curriculum = rewards.default_curriculum_config()
        curriculum.enabled, curriculum.band = True, (0.3, 1.0)
        self.curriculum = rewards.Curriculum(curriculum)

    def reset_task(self, rng, task_index, curriculum_band=None):
        state = super().reset_task(rng, task_index)
        band = jnp.full(2, -1.0) if curriculum_band is None else jnp.asarray(curriculum_band)
        return state.replace(info={"curriculum_band": band, "start_band": band})

    def step(self, state, action):
        out = super().step(state, action)
        success = (state.pipeline_state.task == 0).astype(jnp.float32)
        return out.replace(metrics=dict(out.metrics, success=success))


def _bands(other_task: int, iterations: int = 2):
    env = _CurriculumPointMass()
    trainer = Trainer(env, apply_overrides(default_config(), SMALL), members=2)
    state = trainer.init_population([MemberInit(0, 0), MemberInit(1, other_task)])
    for _ in range(iterations):
        state, metrics = trainer.iteration(state)
    info = jax.device_get(state.env_state.info)
    return info["curriculum_band"][0], info["start_band"][0], jax.device_get(metrics)


def test_each_members_band_moves_with_its_own_success_only():
    band, start, metrics = _bands(other_task=1)
    # 10 steps: +0.1 a success-1 iteration, -0.05 a success-0 one, from 0.3
    np.testing.assert_allclose(band[0, :, 0], 0.5, atol=1e-6)
    np.testing.assert_allclose(band[1, :, 0], 0.2, atol=1e-6)
    np.testing.assert_allclose(band[..., 1], 1.0)
    np.testing.assert_allclose(metrics["curriculum_low"][0], [0.5, 0.2], atol=1e-6)
    # the last reset (end of iteration 2) drew its starts in the band after iteration 1
    np.testing.assert_allclose(start[0, :, 0], 0.4, atol=1e-6)
    np.testing.assert_allclose(start[1, :, 0], 0.25, atol=1e-6)
    # the other member succeeding as well leaves member 0's band where it was
    band_again, _, _ = _bands(other_task=0)
    np.testing.assert_allclose(band_again[0], band[0], atol=1e-6)
    np.testing.assert_allclose(band_again[1, :, 0], 0.5, atol=1e-6)


def test_evaluation_reset_has_no_band_and_training_resets_keep_theirs():
    env = _CurriculumPointMass()
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    evaluation = wrappers.wrap_for_eval(env, 4).reset(keys, jnp.zeros(3, jnp.int32))
    np.testing.assert_array_equal(evaluation.info["start_band"], -1.0)
    training = wrappers.wrap_for_training(env, 4)
    bands = jnp.array([[0.1, 1.0], [0.5, 1.0], [0.9, 1.0]])
    state = training.reset(keys, jnp.zeros(3, jnp.int32), bands)
    step = jax.jit(training.step)
    for _ in range(4):
        state = step(state, jnp.zeros((3, 2)))
    assert np.asarray(state.done).all()
    np.testing.assert_array_equal(state.info["curriculum_band"], bands)
    np.testing.assert_array_equal(state.info["start_band"], bands)


@pytest.mark.parametrize("enabled", [False, True])
def test_insertion_config_offers_the_curriculum_only_when_enabled(enabled):
    from envs.insertion import InsertionEnv

    cfg = rewards.default_curriculum_config()
    cfg.enabled = enabled
    holder = type("Holder", (), {"_config": type("C", (), {"curriculum": cfg})()})()
    curriculum = InsertionEnv.curriculum.fget(holder)
    assert (curriculum is not None) == enabled
    if enabled:
        assert curriculum.initial_band == (0.0, 1.0)


def test_compact_population_checkpoint_keeps_each_members_band(tmp_path):
    """A population saved without its env states (checkpoint.save_env_state=False) comes back
    re-seeded with each member's own curriculum band, not the initial one."""
    from srsa_jax.agents.population import PopulationStore

    env = _CurriculumPointMass()
    trainer = Trainer(env, apply_overrides(default_config(), SMALL), members=2)
    state = trainer.init_population([MemberInit(0, 0), MemberInit(1, 1)])
    for _ in range(2):
        state, _ = trainer.iteration(state)
    store = PopulationStore(tmp_path, keep=1, save_env_state=False)
    store.save(state, 2, history=[])
    assert not (tmp_path / "population" / "2" / "state" / "env_state").exists()
    fresh = trainer.init_population([MemberInit(0, 0), MemberInit(1, 1)])
    restored, _ = store.restore(fresh, trainer, seeds=[0, 1])
    band = jax.device_get(restored.env_state.info["curriculum_band"])[0]
    np.testing.assert_allclose(band[0, :, 0], 0.5, atol=1e-6)
    np.testing.assert_allclose(band[1, :, 0], 0.2, atol=1e-6)
    start = jax.device_get(restored.env_state.info["start_band"])[0]
    np.testing.assert_allclose(start[..., 0], band[..., 0], atol=1e-6)  # envs reset in it
    assert int(np.asarray(restored.iteration)[0, 0]) == 2
    for got, want in zip(
        jax.tree.leaves(restored.params), jax.tree.leaves(state.params), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_checkpoint_that_cannot_fit_the_disk_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    import shutil
    from collections import namedtuple

    from srsa_jax.agents.population import PopulationStore
    from srsa_jax.errors import SrsaError

    env = _CurriculumPointMass()
    trainer = Trainer(env, apply_overrides(default_config(), SMALL), members=2)
    state = trainer.init_population([MemberInit(0, 0), MemberInit(1, 1)])
    store = PopulationStore(tmp_path, keep=1)
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda _: usage(1 << 30, 1 << 30, 1 << 20))
    with pytest.raises(SrsaError, match=r"population checkpoint .* GB free"):
        store.save(state, 1, history=[])
    assert store.latest_step() is None and not list((tmp_path / "population").iterdir())
