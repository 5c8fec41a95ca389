"""envs.kinematics against mjx.kinematics on the insertion scene and on models it hands back."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import insertion, kinematics
from srsa_jax.tasks import EASY_TASK_ID

FIELDS = ("qpos", "xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat")
FIELDS += ("geom_xpos", "geom_xmat", "site_xpos", "site_xmat")


@pytest.fixture(scope="module")
def scene():
    env = insertion.make_env([EASY_TASK_ID])
    return env.bank.model(jnp.int32(0)), mjx.make_data(env.bank.base)


def _random_states(d0, count: int, seed: int = 0):
    """States around d0 with every coordinate moved (free-joint quaternions left unnormalised,
    so the normalisation is compared too) and a random socket mocap pose."""

    def one(key):
        k1, k2, k3 = jax.random.split(key, 3)
        return d0.replace(
            qpos=d0.qpos + 0.7 * jax.random.normal(k1, d0.qpos.shape),
            mocap_pos=jax.random.normal(k2, d0.mocap_pos.shape),
            mocap_quat=jax.random.normal(k3, d0.mocap_quat.shape),
        )

    return jax.vmap(one)(jax.random.split(jax.random.PRNGKey(seed), count))


def test_the_scene_is_covered_and_every_field_matches_mjx(scene):
    m, d0 = scene
    assert kinematics.covers(m)
    states = _random_states(d0, 32)
    ours = jax.jit(jax.vmap(lambda d: kinematics.kinematics(m, d)))(states)
    theirs = jax.jit(jax.vmap(lambda d: mjx.kinematics(m, d)))(states)
    for field in FIELDS:
        np.testing.assert_allclose(
            np.asarray(getattr(ours, field)),
            np.asarray(getattr(theirs, field)),
            atol=2e-6,
            err_msg=field,
        )


def test_it_writes_fewer_ops_than_mjx(scene):
    m, d0 = scene

    def ops(fn):
        return jax.jit(lambda d: fn(m, d)).lower(d0).as_text().count(" = ")

    assert ops(kinematics.kinematics) * 3 < ops(mjx.kinematics)


def test_quaternion_helpers_match_mujoco():
    rng = np.random.default_rng(1)
    u, v = rng.normal(size=4), rng.normal(size=4)
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    vec = rng.normal(size=3)
    expected_mul, expected_mat, expected_rot = np.zeros(4), np.zeros(9), np.zeros(3)
    mujoco.mju_mulQuat(expected_mul, u, v)
    mujoco.mju_quat2Mat(expected_mat, u)
    mujoco.mju_rotVecQuat(expected_rot, vec, u)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    np.testing.assert_allclose(kinematics.quat_mul(f32(u), f32(v)), expected_mul, atol=1e-6)
    np.testing.assert_allclose(kinematics.quat_to_mat(f32(u)).ravel(), expected_mat, atol=1e-6)
    rotated = kinematics._apply(kinematics.quat_to_mat(f32(u)), f32(vec))
    np.testing.assert_allclose(rotated, expected_rot, atol=1e-5)


def test_a_ball_joint_goes_to_mjx():
    xml = """<mujoco><worldbody><body><joint type="ball"/><geom size="0.1"/>
      <body pos="0 0 0.3"><joint type="hinge" axis="0 1 0"/><geom size="0.1"/></body>
      </body></worldbody></mujoco>"""
    m = mjx.put_model(mujoco.MjModel.from_xml_string(xml))
    d = mjx.make_data(m)
    d = d.replace(qpos=jnp.array([0.9, 0.1, 0.3, 0.2, 0.7]))
    assert not kinematics.covers(m)
    ours, theirs = kinematics.kinematics(m, d), mjx.kinematics(m, d)
    np.testing.assert_allclose(np.asarray(ours.xpos), np.asarray(theirs.xpos), atol=1e-6)
