"""Convex pieces nearer the insertion path than the clearance: measured, and eroded in MJX.

A square plug widened past its hole's clearance is a press fit by a known amount; the env must
measure each socket piece's distance to the path and make MJX's plug-socket contacts start
pushing only where the task's clearance is used up.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs import collision, scene
from envs.insertion import default_config, make_env
from srsa_jax.tasks import get_task

SQUARE = "square-w12-d12-c0.40-f0.8"  # 6 mm half-width plug, 0.4 mm clearance per side
OVERLAP = 0.00015  # m the widened plug overlaps each wall of the hole


def _widened(task, overlap: float):
    half = max(float(np.abs(p[:, :2]).max()) for p in task.plug_pieces)
    scale = np.array([1.0, 1.0, 1.0])
    scale[:2] = (half + task.clearance + overlap) / half
    return dataclasses.replace(task, plug_pieces=tuple(p * scale for p in task.plug_pieces))


@pytest.fixture(scope="module")
def press_fit():
    return _widened(get_task(SQUARE), OVERLAP)


def test_path_interference_is_the_overlap_of_the_pieces(press_fit):
    config = default_config()
    square = get_task(SQUARE)
    assert scene.path_interference(scene.build_scene(square, config), square) == 0.0
    measured = scene.path_interference(scene.build_scene(press_fit, config), press_fit)
    assert measured == pytest.approx(OVERLAP, abs=1e-5)


def test_piece_clearances_are_the_walls_distances_to_the_path(press_fit):
    config = default_config()
    square = get_task(SQUARE)
    # The square's 4 wall pieces stand the clearance off its path; its floor is under the
    # path's start (one clearance up), so at the clearance too.
    clear = scene.piece_clearances(scene.build_scene(square, config), square)
    np.testing.assert_allclose(clear, square.clearance, atol=1e-5)
    assert not np.any(scene.clearance_erosion(scene.build_scene(square, config), square, 6))
    # Widened: the 4 walls overlap its path by OVERLAP, so each is eroded by clearance + OVERLAP.
    tight = scene.piece_clearances(scene.build_scene(press_fit, config), press_fit)
    walls = tight < square.clearance - 1e-5
    assert walls.sum() == 4
    np.testing.assert_allclose(tight[walls], -OVERLAP, atol=1e-5)
    erosion = scene.clearance_erosion(scene.build_scene(press_fit, config), press_fit, 6)
    np.testing.assert_allclose(erosion[: len(tight)][walls], square.clearance + OVERLAP, atol=1e-5)
    assert not np.any(erosion[: len(tight)][~walls]) and not np.any(erosion[len(tight) :])


def test_env_contacts_push_only_where_the_clearance_is_used_up(press_fit):
    env = make_env([press_fit])
    depths = env.socket_erosion[0]
    margin = np.asarray(env.bank.base.geom_margin)
    np.testing.assert_allclose(margin[list(env.index.socket_geoms)], -depths, atol=1e-7)
    assert np.all(margin[list(env.index.plug_geoms)] == 0.0)

    off = default_config()
    off.physics.restore_clearance = False
    assert not np.any(make_env([press_fit], off).socket_erosion)

    # The plug halfway down its path: every wall overlaps it by OVERLAP. Eroded, no wall
    # pushes until the plug has moved the clearance toward it (here 0.1 mm beyond).
    plain = mjx.put_model(env.mj_model)
    mocap = env.index.socket_mocap
    lift = 0.5 * float(press_fit.insertion_depth)
    beyond = 0.0001

    def plug_at(model, dx):
        data = mjx.make_data(model)
        pos = np.asarray(data.mocap_pos[mocap]) + [dx, 0.0, lift]
        qpos = np.concatenate([pos, np.asarray(data.mocap_quat[mocap])])
        i = env.index.plug_qpos
        return data.replace(qpos=data.qpos.at[i : i + 7].set(qpos))

    def contact_violation(model, data):
        """dist - includemargin of the plug-socket contacts (what the constraint pushes on)."""
        c = collision.batched_collision(model, mjx.kinematics(model, data))._impl.contact
        socket = jnp.asarray(np.isin(np.arange(model.ngeom), env.index.socket_geoms))
        return c.dist - c.includemargin, socket[c.geom[:, 0]] | socket[c.geom[:, 1]]

    cases = (
        (plain, 0.0, -OVERLAP),
        (env.bank.base, 0.0, None),  # nothing within reach of pushing
        (env.bank.base, press_fit.clearance + beyond, -beyond),
    )
    for model, dx, want in cases:
        run = jax.jit(lambda d, model=model: contact_violation(model, d))
        violation, plug_socket = jax.tree.map(np.asarray, run(plug_at(model, dx)))
        if want is None:
            assert violation[plug_socket].min() > 0.0
        else:
            assert violation[plug_socket].min() == pytest.approx(want, abs=1e-5)
