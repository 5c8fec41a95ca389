"""Convex pieces that overlap along the insertion path: measured, and allowed for in MJX contacts.

A square plug widened past its hole's clearance is a press fit by a known amount; the env must
measure that amount and make MJX's plug-socket contacts start pushing only beyond it.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs import scene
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


def test_env_contacts_push_only_beyond_the_interference(press_fit):
    env = make_env([press_fit])
    depth = float(env.path_interference[0])
    assert depth == pytest.approx(OVERLAP, abs=1e-5)
    margin = np.asarray(env.bank.base.geom_margin)
    assert np.all(margin[list(env.index.socket_geoms)] == -depth)
    assert np.all(margin[list(env.index.plug_geoms)] == 0.0)

    off = default_config()
    off.physics.allow_path_interference = False
    assert make_env([press_fit], off).path_interference[0] == 0.0

    # The plug halfway down its path: every wall overlaps it by OVERLAP.
    plain = mjx.put_model(env.mj_model)
    data = mjx.make_data(plain)
    mocap = env.index.socket_mocap
    lift = 0.5 * float(press_fit.insertion_depth)
    plug_qpos = np.concatenate(
        [np.asarray(data.mocap_pos[mocap]) + [0.0, 0.0, lift], np.asarray(data.mocap_quat[mocap])]
    )
    data = data.replace(qpos=data.qpos.at[env.index.plug_qpos : env.index.plug_qpos + 7].set(
        plug_qpos
    ))

    def contact_violation(model, data):
        """dist - includemargin of the plug-socket contacts (what the constraint pushes on)."""
        c = scene.batched_collision(model, mjx.kinematics(model, data))._impl.contact
        socket = jnp.asarray(np.isin(np.arange(model.ngeom), env.index.socket_geoms))
        return c.dist - c.includemargin, socket[c.geom[:, 0]] | socket[c.geom[:, 1]]

    for model, want in ((plain, -OVERLAP), (env.bank.base, 0.0)):
        run = jax.jit(lambda d, model=model: contact_violation(model, d))
        violation, plug_socket = jax.tree.map(np.asarray, run(data))
        assert plug_socket.any()
        assert violation[plug_socket].min() == pytest.approx(want, abs=1e-5)
