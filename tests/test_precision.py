"""network.compute_dtype and lstm_unroll: bf16 matmuls keep f32 parameters, carries and outputs,
the unrolled scan gives the same numbers, and a bf16 learner still learns the point mass as in
f32 (test_learning's threshold at its step budget)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax.agents import evaluate, networks, point_mass, train
from srsa_jax.agents.config import default_config
from srsa_jax.config import apply_overrides
from srsa_jax.errors import SrsaError
from tests.test_learning import SMALL, THRESHOLD

# test_learning's 30 iterations of 64 envs x 16 steps: on the 2-core CPU, seeds 0-2 reached
# 0.93-1.0 deterministic success in bf16 and 0.96-1.0 in f32 (256 episodes).
ITERATIONS = 30


def test_bf16_keeps_the_parameter_tree_and_f32_outputs():
    params = networks.init_agent_params(jax.random.PRNGKey(0), 6, 10, 2, lstm_size=32)
    carry = networks.init_policy_carry(4, 32)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, 6))
    norm = networks.sub_normalizer(networks.init_normalizer(6, 10), networks.ACTOR_OBS_KEY)
    start = jnp.zeros((4,), bool)
    out = {
        name: networks.actor_step(params.actor, norm, carry, obs, start, dtype)
        for name, dtype in networks.COMPUTE_DTYPES.items()
    }
    (c32, m32, _), (c16, m16, _) = out["float32"], out["bfloat16"]
    assert c16.cell.dtype == c16.hidden.dtype == m16.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(c16.hidden), np.asarray(c32.hidden), atol=3e-2)
    np.testing.assert_allclose(np.asarray(m16), np.asarray(m32), atol=3e-2)
    priv = jax.random.normal(jax.random.PRNGKey(2), (4, 10))
    cnorm = networks.sub_normalizer(networks.init_normalizer(6, 10), networks.CRITIC_OBS_KEY)
    value = networks.critic_value(params.critic, cnorm, priv, jnp.bfloat16)
    assert value.dtype == jnp.float32 and value.shape == (4,)
    with pytest.raises(SrsaError, match="network.compute_dtype='float16' is not one of"):
        networks.compute_dtype_of("float16")


def test_bf16_learner_crosses_the_f32_success_threshold():
    config = apply_overrides(default_config(), SMALL + ["network.compute_dtype='bfloat16'"])
    trainer = train.Trainer(point_mass.PointMass(), config)
    assert trainer.compute_dtype == jnp.bfloat16
    state = trainer.init_state(config.seed)
    for _ in range(ITERATIONS):
        state, metrics = trainer.iteration(state)
    assert state.params.actor["params"]["lstm"]["hi"]["kernel"].dtype == jnp.float32
    policy = networks.policy_params_from(train.member(state.params), train.member(state.normalizer))
    result = evaluate.make_evaluator(point_mass.PointMass(), 256, 32)(policy, seed=123)
    print(f"bf16: deterministic success {result.success_rate:.3f} after {ITERATIONS} iterations")
    assert result.success_rate >= THRESHOLD


def test_unrolled_lstm_scan_gives_the_same_means():
    params = networks.init_agent_params(jax.random.PRNGKey(0), 6, 10, 2, lstm_size=16)
    norm = networks.sub_normalizer(networks.init_normalizer(6, 10), networks.ACTOR_OBS_KEY)
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, 3, 6))
    start = jnp.zeros((8, 3)).at[5, 1].set(1.0)
    carry = networks.init_policy_carry(3, 16)
    means = [
        networks.unroll_actor_sequence(params.actor, norm, carry, obs, start, unroll=u)[0]
        for u in (1, 4)
    ]
    np.testing.assert_allclose(np.asarray(means[1]), np.asarray(means[0]), rtol=1e-5, atol=1e-6)


def test_sil_microbatches_give_the_update_of_the_whole_batch():
    """sil.microbatches slices one SIL update's batch for memory: the same parameters."""

    def run(slices: int):
        config = apply_overrides(default_config(), SMALL + [f"sil.microbatches={slices}"])
        trainer = train.Trainer(point_mass.PointMass(), config)
        state, active = trainer.init_state(config.seed), 0.0
        for _ in range(6):
            state, metrics = trainer.iteration(state)
            active += float(np.asarray(metrics["sil_active"]).mean())
        return state.params, active

    whole, active = run(1)
    sliced, active_sliced = run(4)
    assert active > 0 and active_sliced == active, "SIL updated in some of the iterations"
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(sliced), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5, rtol=1e-4)
    with pytest.raises(SrsaError, match="sil.microbatches=3 does not divide the SIL batch of 256"):
        train.Trainer(
            point_mass.PointMass(),
            apply_overrides(default_config(), SMALL + ["sil.microbatches=3"]),
        )
