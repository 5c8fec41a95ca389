"""Quaternions (w, x, y, z, as in MuJoCo) and rigid poses (position, quaternion), in jax."""

import jax
import jax.numpy as jnp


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
