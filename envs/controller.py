"""Task-space impedance control of the Panda, evaluated at physics rate inside every substep.

torque = J^T (Kp * pose error - Kd * J qdot) + null-space pull + qfrc_bias (gravity, Coriolis),
clipped at the joint torque limits. J is the 6 x 7 fingertip Jacobian from MJX (`mjx.jac`),
the rotation error is the axis-angle of the shortest quaternion from the current to the target
orientation, and the null-space pull kp_null (q_nominal - q) - kd_null qdot is scaled by the arm's
mass matrix and projected with the dynamically consistent null-space projector
I - J^T (Lambda J M^-1), Lambda = (J M^-1 J^T)^-1. The fingers are position-controlled (the
gripper actuators in assets/panda.xml) towards `grip_squeeze` inside the grasp width. It runs
inside every physics substep (envs.substep), on that substep's kinematics.
"""

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from envs import panda
from envs.pose import rotation_error


class ImpedanceGains(struct.PyTreeNode):
    """Controller parameters (arrays, so they could be randomised per env)."""

    kp: jax.Array  # (6,) position N/m x3, rotation N m/rad x3
    kd: jax.Array  # (6,)
    null_kp: jax.Array  # ()
    null_kd: jax.Array  # ()
    nominal_qpos: jax.Array  # (7,)
    torque_limit: jax.Array  # (7,)
    grip_squeeze: jax.Array  # () m, finger targets this far inside the grasp width


def gains_from_config(config) -> ImpedanceGains:
    kp = jnp.asarray(config.kp, dtype=jnp.float32)
    kd = jnp.asarray(config.kd, dtype=jnp.float32) if config.kd is not None else 2.0 * jnp.sqrt(kp)
    return ImpedanceGains(
        kp=kp,
        kd=kd,
        null_kp=jnp.float32(config.null_kp),
        null_kd=jnp.float32(config.null_kd),
        nominal_qpos=jnp.asarray(panda.NOMINAL_QPOS, dtype=jnp.float32),
        torque_limit=jnp.asarray(panda.TORQUE_LIMITS, dtype=jnp.float32),
        # With the weld grasp the pads do not collide: fingers rest at the plug's width.
        grip_squeeze=jnp.float32(
            config.grip_squeeze if config.physics.grasp == "friction" else 0.0
        ),
    )


class RobotIndex(struct.PyTreeNode):
    """Model ids the controller needs (static ints)."""

    fingertip_site: int = struct.field(pytree_node=False)
    hand_body: int = struct.field(pytree_node=False)


def robot_index(model: mujoco.MjModel) -> RobotIndex:
    return RobotIndex(
        fingertip_site=model.site(panda.FINGERTIP_SITE).id,
        hand_body=model.body(panda.HAND_BODY).id,
    )


def fingertip_pose(d: mjx.Data, idx: RobotIndex) -> tuple[jax.Array, jax.Array]:
    """World position (3,) and quaternion (4,) of the fingertip site (its frame is the hand's)."""
    return d.site_xpos[idx.fingertip_site], d.xquat[idx.hand_body]


def fingertip_jacobian(m: mjx.Model, d: mjx.Data, idx: RobotIndex) -> jax.Array:
    """(6, 7) Jacobian of the fingertip (linear rows, then angular) over the arm joints."""
    jacp, jacr = mjx.jac(m, d, d.site_xpos[idx.fingertip_site], idx.hand_body)
    return jnp.concatenate([jacp.T, jacr.T], axis=0)[:, :7]


def impedance_torque(
    m: mjx.Model,
    d: mjx.Data,
    idx: RobotIndex,
    gains: ImpedanceGains,
    target_pos: jax.Array,
    target_quat: jax.Array,
) -> jax.Array:
    """Arm joint torques (7,) driving the fingertip to (target_pos, target_quat)."""
    pos, quat = fingertip_pose(d, idx)
    jac = fingertip_jacobian(m, d, idx)
    qpos, qvel = d.qpos[:7], d.qvel[:7]
    error = jnp.concatenate([target_pos - pos, rotation_error(target_quat, quat)])
    twist = jac @ qvel
    wrench = gains.kp * error - gains.kd * twist
    tau_task = jac.T @ wrench

    mass = mjx.full_m(m, d)[:7, :7]
    mass_inv_jt = jnp.linalg.solve(mass, jac.T)  # M^-1 J^T (7, 6)
    task_mass = jnp.linalg.inv(jac @ mass_inv_jt + 1e-6 * jnp.eye(6))  # Lambda (6, 6)
    jac_bar_t = task_mass @ mass_inv_jt.T  # Lambda J M^-1 (6, 7)
    posture_error = jnp.mod(gains.nominal_qpos - qpos + jnp.pi, 2 * jnp.pi) - jnp.pi
    u_null = mass @ (gains.null_kp * posture_error - gains.null_kd * qvel)
    tau_null = (jnp.eye(7) - jac.T @ jac_bar_t) @ u_null

    tau = tau_task + tau_null + d.qfrc_bias[:7]
    return jnp.clip(tau, -gains.torque_limit, gains.torque_limit)


def control(m, d, idx, gains, target_pos, target_quat, grasp_half_width) -> jax.Array:
    """Full ctrl vector: 7 arm torques then the 2 finger position targets.

    The fingers aim `grip_squeeze` inside the plug's half width, so the squeeze force is about
    kp_finger * grip_squeeze whatever the plug's width.
    """
    tau = impedance_torque(m, d, idx, gains, target_pos, target_quat)
    grip = jnp.maximum(grasp_half_width - gains.grip_squeeze, -0.01)
    return jnp.concatenate([tau, jnp.full((2,), grip)])
