"""envs.solver's line-search names and srsa_jax.tools.newton_iterations' summary, by hand. The exact
search's physics is tested on contact states in test_env.py, which has them (its pushed-down
plugs) compiled already."""

import jax
import numpy as np
import pytest
from mujoco import mjx

from envs import solver
from srsa_jax.errors import SrsaError
from srsa_jax.tools import newton_iterations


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


def test_constraint_solver_compacts_the_newton_loop_with_pyramidal_cones_only():
    compact = solver.constraint_solver("zoom", compact_after=3, compact_fraction=0.25)
    assert compact.func is solver.newton_solve
    assert compact.keywords == {
        "line_search": solver._mjx_solver._linesearch,
        "compact_after": 3,
        "compact_fraction": 0.25,
    }
    assert solver.constraint_solver("zoom", "cg", compact_after=3) is mjx.solve
    assert solver.constraint_solver("auto", "newton", "elliptic", compact_after=3) is mjx.solve
    with pytest.raises(SrsaError, match=r"compact_fraction=1.5; use one in \(0, 1\]"):
        solver.constraint_solver("exact", compact_after=3, compact_fraction=1.5)


def test_newton_iteration_summary_by_hand():
    # 3 policy steps of 4 envs: the batch pays each step's slowest env.
    counts = np.array([[1, 2, 2, 5], [2, 2, 2, 2], [1, 1, 8, 2]])
    got = newton_iterations.summary(counts)
    assert got["per_env"] == {1: 3, 2: 7, 5: 1, 8: 1}
    assert got["batch_max"] == {2: 1, 5: 1, 8: 1}
    assert got["per_env_mean"] == 2.5 and got["batch_max_mean"] == 5.0
