"""Task-space impedance control of the Panda, evaluated at physics rate inside every substep.

torque = J^T (Kp * pose error - Kd * J qdot) + null-space pull + qfrc_bias (gravity, Coriolis),
clipped at the joint torque limits. J is the 6 x 7 fingertip Jacobian from MJX (`mjx.jac`),
the rotation error is the axis-angle of the shortest quaternion from the current to the target
orientation, and the null-space pull kp_null (q_nominal - q) - kd_null qdot is scaled by the arm's
mass matrix and projected with the dynamically consistent null-space projector
I - J^T (Lambda J M^-1), Lambda = (J M^-1 J^T)^-1. The fingers are position-controlled (the
gripper actuators in assets/panda.xml) towards `grip_squeeze` inside the grasp width.

`physics_substep` splits `mjx.step` so the controller sees the kinematics, Jacobian, mass matrix
and bias forces of the current substep (no one-step lag): fwd_position, fwd_velocity, control,
fwd_actuation, fwd_acceleration, solve, integrate; fwd_position is envs.scene's, which batches
all mesh-mesh pairs into one collision call.
"""

import jax
import jax.numpy as jnp
import mujoco
from flax import struct
from mujoco import mjx

from envs import panda, scene

# ----------------------------------------------------------------------------- quaternion math
# Quaternions are (w, x, y, z) as in MuJoCo.


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product a * b; (..., 4) x (..., 4) -> (..., 4)."""
    aw, ax, ay, az = jnp.moveaxis(a, -1, 0)
    bw, bx, by, bz = jnp.moveaxis(b, -1, 0)
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


# The fingertip points down: its quaternion has w ~ 0, so "w >= 0" would flip the sign of the
# observed quaternion at random between two nearby poses. Fingertip-like quaternions take the
# sign whose x is positive instead (the half-space of a yaw-free downward fingertip, (0, 1, 0, 0)),
# which stays continuous for yaws within +-180 degrees of it.
FINGERTIP_DOWN_QUAT = (0.0, 1.0, 0.0, 0.0)


def canonical_quat(q: jax.Array, reference=(1.0, 0.0, 0.0, 0.0)) -> jax.Array:
    """(..., 4) q or -q (one rotation), whichever lies on the side of `reference` (4,)."""
    side = jnp.sum(q * jnp.asarray(reference, dtype=q.dtype), axis=-1, keepdims=True)
    return jnp.where(side < 0.0, -q, q)


def quat_conj(q: jax.Array) -> jax.Array:
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotates v (..., 3) by the unit quaternion q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_from_axis_angle(rotvec: jax.Array) -> jax.Array:
    """Rotation vector (..., 3) (axis times angle) -> unit quaternion (..., 4)."""
    angle = jnp.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 0.5 at angle 0.
    safe = jnp.where(angle > 1e-9, angle, 1.0)
    scale = jnp.where(angle > 1e-9, jnp.sin(half) / safe, 0.5)
    return jnp.concatenate([jnp.cos(half), rotvec * scale], axis=-1)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """Shortest rotation vector of q (sign chosen so w >= 0); (..., 4) -> (..., 3)."""
    q = jnp.where(q[..., :1] < 0.0, -q, q)
    v = q[..., 1:]
    n = jnp.linalg.norm(v, axis=-1, keepdims=True)
    w = q[..., :1]
    safe_n = jnp.where(n > 1e-9, n, 1.0)
    # 2 atan2(n, w) / n, with its limit 2 / w at n -> 0.
    scale = jnp.where(n > 1e-9, 2.0 * jnp.arctan2(n, w) / safe_n, 2.0 / jnp.maximum(w, 1e-9))
    return v * scale


def rotation_error(target_quat: jax.Array, quat: jax.Array) -> jax.Array:
    """Axis-angle (world frame) of the shortest rotation taking `quat` to `target_quat`."""
    return quat_to_axis_angle(quat_mul(target_quat, quat_conj(quat)))


def pose_mul(pos_a, quat_a, pos_b, quat_b):
    """Composes poses: (a * b) maps b's frame into a's parent frame."""
    return pos_a + quat_rotate(quat_a, pos_b), quat_mul(quat_a, quat_b)


def pose_inv(pos, quat):
    inv = quat_conj(quat)
    return -quat_rotate(inv, pos), inv


# ----------------------------------------------------------------------------- controller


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


def pre_solve(m: mjx.Model, d: mjx.Data, ctrl_fn=None) -> mjx.Data:
    """The stages of a physics step before the constraint solve, with ctrl = ctrl_fn(m, d)
    computed from this substep's kinematics (None: d's ctrl as it is)."""
    d = scene.fwd_position(m, d)
    d = mjx.fwd_velocity(m, d)
    if ctrl_fn is not None:
        d = d.replace(ctrl=ctrl_fn(m, d))
    d = mjx.fwd_actuation(m, d)
    return mjx.fwd_acceleration(m, d)


def physics_substep(m: mjx.Model, d: mjx.Data, ctrl_fn, solve=mjx.solve) -> mjx.Data:
    """One physics step with ctrl = ctrl_fn(m, d) computed from this substep's kinematics;
    `solve(m, d)` is the constraint solve (envs.solver.constraint_solver)."""
    d = solve(m, pre_solve(m, d, ctrl_fn))
    if m.opt.integrator == mjx.IntegratorType.EULER:
        return mjx.euler(m, d)
    return mjx.implicit(m, d)
