"""Forward kinematics for the insertion scene in a few hundred XLA ops.

`mjx.kinematics` writes each level of the body tree out in scalar quaternion arithmetic, about
5,600 ops a call; the env traces it five times (substep, step, reset, settle, IK), nearly half
of a training iteration's program and of its compile time. `kinematics` computes the same
fields (qpos with unit quaternions, xanchor, xaxis, xpos, xquat, xmat, xipos, ximat, geom and
site frames) with quaternion products written as small tensor contractions, body by body.
Models it does not cover (a body with several joints, or a ball joint) go to mjx.kinematics.
"""

import jax.numpy as jnp
import numpy as np
from mujoco import mjx

_FREE, _BALL, _SLIDE, _HINGE = (int(t) for t in mjx.JointType)


def _hamilton() -> np.ndarray:
    """Q with (u * v)_i = sum_jk Q[i, j, k] u_j v_k for quaternions (w, x, y, z)."""
    q = np.zeros((4, 4, 4), np.float32)
    terms = {
        0: ((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
        1: ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
        2: ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
        3: ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)),
    }
    for i, entries in terms.items():
        for j, k, sign in entries:
            q[i, j, k] = sign
    return q


def _rotation() -> np.ndarray:
    """M with R(q)_ab = sum_jk M[a, b, j, k] q_j q_k for a unit quaternion q (w, x, y, z)."""
    m = np.zeros((3, 3, 4, 4), np.float32)
    m[0, 0, 0, 0] = m[0, 0, 1, 1] = m[1, 1, 0, 0] = m[1, 1, 2, 2] = 1.0
    m[2, 2, 0, 0] = m[2, 2, 3, 3] = 1.0
    m[0, 0, 2, 2] = m[0, 0, 3, 3] = m[1, 1, 1, 1] = m[1, 1, 3, 3] = -1.0
    m[2, 2, 1, 1] = m[2, 2, 2, 2] = -1.0
    for a, b, j, k, sign in (
        (0, 1, 1, 2, 1), (0, 1, 0, 3, -1), (0, 2, 1, 3, 1), (0, 2, 0, 2, 1),
        (1, 0, 1, 2, 1), (1, 0, 0, 3, 1), (1, 2, 2, 3, 1), (1, 2, 0, 1, -1),
        (2, 0, 1, 3, 1), (2, 0, 0, 2, -1), (2, 1, 2, 3, 1), (2, 1, 0, 1, 1),
    ):  # fmt: skip
        m[a, b, j, k] = 2.0 * sign
    return m


_Q = _hamilton()
_M = _rotation()


def quat_mul(u, v):
    """Hamilton product of [..., 4] quaternions."""
    return jnp.sum(_Q * u[..., None, :, None] * v[..., None, None, :], axis=(-2, -1))


def quat_to_mat(q):
    """[..., 4] unit quaternions -> [..., 3, 3] rotation matrices."""
    return jnp.sum(_M * (q[..., :, None] * q[..., None, :])[..., None, None, :, :], axis=(-2, -1))


def _apply(mat, v):
    """[..., 3, 3] @ [..., 3] as a product and a sum, elementwise work that XLA fuses."""
    return jnp.sum(mat * v[..., None, :], axis=-1)


def _normalize(q):
    return q / jnp.maximum(jnp.linalg.norm(q, axis=-1, keepdims=True), 1e-15)


def covers(m: mjx.Model) -> bool:
    """Whether `kinematics` handles m: at most one joint a body, none of them a ball joint."""
    return bool(
        np.all(np.asarray(m.body_jntnum) <= 1) and not np.any(np.asarray(m.jnt_type) == _BALL)
    )


def kinematics(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """mjx.kinematics(m, d) for one env (unbatched, as inside the env's vmap)."""
    if not covers(m):
        return mjx.kinematics(m, d)
    parent = np.asarray(m.body_parentid)
    jnt_num, jnt_adr = np.asarray(m.body_jntnum), np.asarray(m.body_jntadr)
    jnt_type, qpos_adr = np.asarray(m.jnt_type), np.asarray(m.jnt_qposadr)
    mocap = np.asarray(m.body_mocapid)
    qpos = d.qpos
    pos = [jnp.zeros(3, qpos.dtype)] * m.nbody
    quat = [jnp.array([1.0, 0.0, 0.0, 0.0], qpos.dtype)] * m.nbody
    mat = [jnp.eye(3, dtype=qpos.dtype)] * m.nbody
    anchors, axes = [None] * m.njnt, [None] * m.njnt
    for b in range(1, m.nbody):
        if mocap[b] >= 0:
            pos[b] = d.mocap_pos[mocap[b]]
            quat[b] = _normalize(d.mocap_quat[mocap[b]])
            mat[b] = quat_to_mat(quat[b])
            continue
        p = parent[b]
        x = pos[p] + _apply(mat[p], m.body_pos[b])
        q = quat_mul(quat[p], m.body_quat[b])
        r = quat_to_mat(q)
        if jnt_num[b]:
            j, a = jnt_adr[b], qpos_adr[jnt_adr[b]]
            if jnt_type[j] == _FREE:
                x, q = qpos[a : a + 3], _normalize(qpos[a + 3 : a + 7])
                r = quat_to_mat(q)
                qpos = qpos.at[a + 3 : a + 7].set(q)
                anchors[j], axes[j] = x, jnp.array([0.0, 0.0, 1.0], qpos.dtype)
            else:
                anchor = _apply(r, m.jnt_pos[j]) + x
                axis = _apply(r, m.jnt_axis[j])
                anchors[j], axes[j] = anchor, axis
                amount = qpos[a] - m.qpos0[a]
                if jnt_type[j] == _HINGE:
                    half = 0.5 * amount
                    local = jnp.concatenate([jnp.cos(half)[None], m.jnt_axis[j] * jnp.sin(half)])
                    q = quat_mul(q, local)
                    r = quat_to_mat(q)
                    x = anchor - _apply(r, m.jnt_pos[j])
                else:
                    x = x + axis * amount
        pos[b], quat[b], mat[b] = x, q, r
    xpos, xquat, xmat = jnp.stack(pos), jnp.stack(quat), jnp.stack(mat)
    empty = jnp.zeros((0, 3), qpos.dtype)
    d = d.replace(
        qpos=qpos,
        xanchor=jnp.stack(anchors) if m.njnt else empty,
        xaxis=jnp.stack(axes) if m.njnt else empty,
        xpos=xpos,
        xquat=xquat,
        xmat=xmat,
        xipos=xpos + _apply(xmat, m.body_ipos),
        ximat=quat_to_mat(quat_mul(xquat, m.body_iquat)),
    )
    if m.ngeom:
        g = np.asarray(m.geom_bodyid)
        d = d.replace(
            geom_xpos=xpos[g] + _apply(xmat[g], m.geom_pos),
            geom_xmat=quat_to_mat(quat_mul(xquat[g], m.geom_quat)),
        )
    if m.nsite:
        s = np.asarray(m.site_bodyid)
        d = d.replace(
            site_xpos=xpos[s] + _apply(xmat[s], m.site_pos),
            site_xmat=quat_to_mat(quat_mul(xquat[s], m.site_quat)),
        )
    return d
