"""The Panda MJCF: structure, limits, and forward kinematics against our own DH computation."""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import panda


def _dh(a, d, alpha, theta):
    """Craig (modified) DH transform: RotX(alpha) TransX(a) RotZ(theta) TransZ(d)."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -d * sa],
            [st * sa, ct * sa, ca, d * ca],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_fingertip(q):
    """Fingertip pose (4x4) from the published DH table, the flange, the -45 deg hand, 0.1034 m."""
    table = [
        (0.0, 0.333, 0.0),
        (0.0, 0.0, -np.pi / 2),
        (0.0, 0.316, np.pi / 2),
        (0.0825, 0.0, np.pi / 2),
        (-0.0825, 0.384, -np.pi / 2),
        (0.0, 0.0, np.pi / 2),
        (0.088, 0.0, np.pi / 2),
    ]
    t = np.eye(4)
    for (a, d, alpha), theta in zip(table, q, strict=True):
        t = t @ _dh(a, d, alpha, theta)
    t = t @ _dh(0.0, 0.107, 0.0, -np.pi / 4)  # flange, hand yaw
    return t @ _dh(0.0, 0.1034, 0.0, 0.0)


@pytest.fixture(scope="module")
def model():
    return panda.load_panda_model()


def test_structure_and_limits(model):
    arm = [model.joint(n) for n in panda.ARM_JOINTS]
    fingers = [model.joint(n) for n in panda.FINGER_JOINTS]
    assert model.njnt == 9
    assert all(j.type[0] == mujoco.mjtJoint.mjJNT_HINGE for j in arm)
    assert all(j.type[0] == mujoco.mjtJoint.mjJNT_SLIDE for j in fingers)
    np.testing.assert_allclose(
        [j.range for j in arm], np.stack([panda.JOINT_LOWER, panda.JOINT_UPPER], 1)
    )
    np.testing.assert_allclose([j.range for j in fingers], [[0.0, 0.04]] * 2)
    limits = [model.actuator(n).ctrlrange[1] for n in panda.ARM_ACTUATORS]
    np.testing.assert_allclose(limits, [87, 87, 87, 87, 12, 12, 12])
    link_mass = [model.body(f"link{i}").mass[0] for i in range(1, 8)]
    np.testing.assert_allclose(link_mass, [4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.736])
    # Links do not collide; only the finger pads may.
    colliding = {
        model.geom(i).name
        for i in range(model.ngeom)
        if model.geom_conaffinity[i] or model.geom_contype[i]
    }
    assert colliding <= set(panda.PAD_GEOMS)


@pytest.mark.parametrize(
    "q",
    [
        panda.NOMINAL_QPOS,
        np.zeros(7) + np.array([0, 0, 0, -0.1, 0, 0.1, 0]),
        np.array([0.4, -0.6, 0.3, -2.2, 0.5, 1.9, -0.7]),
    ],
)
def test_fingertip_matches_dh(model, q):
    data = mujoco.MjData(model)
    data.qpos[:7] = q
    mujoco.mj_kinematics(model, data)
    site = model.site(panda.FINGERTIP_SITE).id
    want = dh_fingertip(q)
    np.testing.assert_allclose(data.site_xpos[site], want[:3, 3], atol=1e-7)
    np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), want[:3, :3], atol=1e-7)


def test_nominal_fingertip_points_down_in_front(model):
    t = dh_fingertip(panda.NOMINAL_QPOS)
    assert 0.5 < t[0, 3] < 0.6 and abs(t[1, 3]) < 1e-9 and 0.35 < t[2, 3] < 0.45
    np.testing.assert_allclose(t[:3, 2], [0, 0, -1], atol=5e-3)


def test_mjx_compiles_and_agrees(model):
    mx = mjx.put_model(model)
    dx = mjx.make_data(mx)
    q = np.array([0.4, -0.6, 0.3, -2.2, 0.5, 1.9, -0.7])
    dx = dx.replace(qpos=dx.qpos.at[:7].set(q))
    dx = jax.jit(mjx.kinematics)(mx, dx)
    site = model.site(panda.FINGERTIP_SITE).id
    np.testing.assert_allclose(np.asarray(dx.site_xpos[site]), dh_fingertip(q)[:3, 3], atol=1e-5)


def test_fingertip_quaternions_keep_one_sign_across_w_zero():
    import jax.numpy as jnp

    from envs import pose

    # two nearby downward fingertip orientations on either side of w = 0, each given with
    # either sign: all four must come out as (nearly) the same 4-vector
    a = jnp.array([0.002, 1.0, 0.01, 0.0])
    b = jnp.array([-0.002, 1.0, -0.01, 0.0])
    out = pose.canonical_quat(jnp.stack([a, -a, b, -b]), pose.FINGERTIP_DOWN_QUAT)
    assert float(jnp.max(jnp.abs(out - out[0]))) < 0.03
    assert float(out[0, 1]) > 0.99
    upright = pose.canonical_quat(jnp.array([-0.99, 0.0, 0.0, 0.14]))
    assert float(upright[0]) > 0
