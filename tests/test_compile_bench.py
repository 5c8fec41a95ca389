"""compile_bench: which kinematics the env traces, and its one-line errors."""

import pytest
from mujoco import mjx

from envs import insertion, kinematics, substep
from srsa_jax.errors import SrsaError
from srsa_jax.tools import compile_bench

TINY_NETWORK = ["network.lstm_size=8", "network.actor_hidden_sizes=(8,)"]
TINY_NETWORK += ["network.critic_hidden_sizes=(8,)"]


def test_each_variant_points_both_call_sites_at_its_function():
    try:
        compile_bench._use_kinematics("mjx")
        assert insertion.kinematics is mjx.kinematics and substep.kinematics is mjx.kinematics
    finally:
        compile_bench._use_kinematics("ours")
    assert insertion.kinematics is kinematics.kinematics
    assert substep.kinematics is kinematics.kinematics


@pytest.mark.parametrize(
    "argv, says",
    [(["--kinematics", "ours,brax"], "--kinematics"), (["--members", "500"], "--members 500")],
)
def test_bad_arguments_name_themselves(argv, says, tmp_path):
    with pytest.raises(SrsaError, match=says):
        compile_bench.main([*argv, "--out", str(tmp_path)])
    assert not list(tmp_path.iterdir())


def test_phases_split_the_first_iteration_and_the_compiled_program_trains():
    """The three phases add up to the first iteration, and the iterations after it run the
    compiled program: the state advances and the parameters change."""
    import jax
    import numpy as np

    from srsa_jax.agents import point_mass
    from srsa_jax.agents.config import preset_config
    from srsa_jax.agents.trainer import MemberInit
    from srsa_jax.tools.timing import time_trainer

    small = ["num_envs=8", "ppo.horizon=8", "ppo.minibatch_size=64", "ppo.num_epochs=1"]
    config = preset_config("cpu-smoke", [*small, "sil.enabled=False", *TINY_NETWORK])
    env = point_mass.PointMass()
    record, trainer, state = time_trainer(env, config, [MemberInit(seed=0)], 2, phases=True)
    parts = [record[k] for k in compile_bench.PHASE_KEYS]
    assert all(p >= 0 for p in parts) and parts[1] > 0
    assert abs(sum(parts) - record["first_iteration_s"]) < 0.05 + 0.01 * sum(parts)
    assert int(np.asarray(state.iteration).max()) == 3
    fresh = trainer.init_population([MemberInit(seed=0)])
    moved = jax.tree.map(
        lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()), state.params, fresh.params
    )
    assert max(jax.tree.leaves(moved)) > 0
    assert "trace and lower" in compile_bench.markdown(
        {
            "card": "cpu",
            "commit": "x",
            "date": "d",
            "command": "c",
            "runs": [{"kinematics": "ours", **record}],
        }
    )
