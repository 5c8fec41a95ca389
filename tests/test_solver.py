"""envs.solver: the line search names. The exact search's physics is tested on contact states in
test_env.py, which has them (its pushed-down plugs) compiled already."""

import jax
import pytest
from mujoco import mjx

from envs import solver
from srsa_jax.errors import SrsaError


def test_constraint_solver_names_the_choices():
    assert solver.constraint_solver("zoom") is mjx.solve
    assert solver.constraint_solver("exact") is solver.exact_newton_solve
    on_gpu = jax.default_backend() == "gpu"
    auto = solver.exact_newton_solve if on_gpu else mjx.solve
    assert solver.constraint_solver("auto") is auto
    assert solver.constraint_solver("auto", "newton", "elliptic") is mjx.solve
    assert solver.constraint_solver("auto", "cg", "pyramidal") is mjx.solve
    unknown = "physics.line_search='wolfe'; use one of auto, zoom, exact"
    with pytest.raises(SrsaError, match=unknown):
        solver.constraint_solver("wolfe")
