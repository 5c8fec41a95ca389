"""compile_bench: which kinematics the env traces, and its one-line errors."""

import pytest
from mujoco import mjx

from envs import insertion, kinematics, substep
from srsa_jax.errors import SrsaError
from srsa_jax.tools import compile_bench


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
