"""The env's models of many tasks as one: a shared mjx.Model plus the leaves that differ, stacked.

Every task of an env compiles to a model of one structure (envs.scene's SceneLayout); the convex
mesh data is padded to one shape per body and cleaned of degenerate faces, so one jitted step
picks any task's model by index.
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from srsa_jax.errors import SrsaError


class _HostConvert:
    """jax.numpy as mujoco.mjx._src.mesh sees it in `put_model`, except that `array` of a host
    array converts on the host and puts the result on the device in one transfer."""

    def __getattr__(self, name):
        return getattr(jnp, name)

    @staticmethod
    def array(x, dtype=None):
        if isinstance(x, jax.Array) or np.ndim(x) == 0:
            return jnp.array(x, dtype)
        host = np.asarray(x, dtype)
        return _on_device(host.astype(jax.dtypes.canonicalize_dtype(host.dtype), copy=False))


def put_model(mj_model: mujoco.MjModel, impl=None) -> mjx.Model:
    """mjx.put_model, the same leaves, without its cost per mesh: MJX turns each mesh's convex
    data into jax arrays with jnp.array, which compiles a convert for every new array shape
    (hundreds for an env of AutoMate tasks)."""
    from mujoco.mjx._src import mesh as mjx_mesh

    saved, mjx_mesh.jp = mjx_mesh.jp, _HostConvert()
    try:
        return mjx.put_model(mj_model, impl=impl)
    finally:
        mjx_mesh.jp = saved


class ModelBank:
    """One mjx.Model per task, stored as a shared model plus the leaves that differ, stacked."""

    def __init__(self, models: Sequence[mjx.Model]):
        models = pad_convex([with_face_plane_normals(without_degenerate_faces(m)) for m in models])
        leaves0, self.treedef = jax.tree.flatten(models[0])
        all_leaves = [jax.tree.flatten(m)[0] for m in models]
        if any(len(leaves) != len(leaves0) for leaves in all_leaves):
            raise SrsaError("tasks of one env compile to different model structures")
        self.base_leaves = leaves0
        self.varying = []
        stacked = []
        for i in range(len(leaves0)):
            values = [np.asarray(leaves[i]) for leaves in all_leaves]
            if any(v.shape != values[0].shape for v in values):
                raise SrsaError(f"model leaf {i} has different shapes across tasks")
            if any(not np.array_equal(v, values[0]) for v in values[1:]):
                self.varying.append(i)
                stacked.append(jnp.asarray(np.stack(values)))
        self.stacked = tuple(stacked)
        self.base = models[0]

    def model(self, task_index: jax.Array) -> mjx.Model:
        """The model of task `task_index` (a traced int)."""
        if not self.varying:
            return self.base
        leaves = list(self.base_leaves)
        for i, arr in zip(self.varying, self.stacked, strict=True):
            leaves[i] = arr[task_index]
        return jax.tree.unflatten(self.treedef, leaves)


def _mesh_bodies(model: mjx.Model) -> dict[int, int]:
    """Mesh id -> id of the body whose geom uses it (the plug's or the socket's pieces)."""
    is_mesh = np.asarray(model.geom_type) == int(mujoco.mjtGeom.mjGEOM_MESH)
    ids = np.asarray(model.geom_dataid)[is_mesh]
    bodies = np.asarray(model.geom_bodyid)[is_mesh]
    return {int(i): int(b) for i, b in zip(ids, bodies, strict=True)}


def pad_convex(models: Sequence[mjx.Model], by_body: bool = True) -> list[mjx.Model]:
    """Pads every mesh's convex data to the largest shape among the meshes of the same body in
    all `models` (repeating entries), so every task has one structure and envs.collision's
    batched_collision can stack the meshes of each side of the plug-socket pairs. With
    `by_body=False` every mesh gets the one largest shape (a test compares the two's contacts).
    The models share one scene layout, so the mesh -> body map of the first holds for all.

    Padding per body rather than to one shape for all meshes keeps the socket's small pieces
    small: the separating-axis test costs plug edges x socket edges. Repeated vertices, faces
    (with their normals) and edges change no support function, no separating-axis maximum and
    no contact face choice; MJX itself pads faces this way.
    """
    bodies = _mesh_bodies(models[0]) if by_body else {}
    size: dict[int, tuple[int, int, int, int]] = {}
    for model in models:
        for mesh_id, c in enumerate(model._impl.mesh_convex):
            body = bodies.get(mesh_id, -1)
            shape = (c.vert.shape[0], c.face.shape[0], c.face.shape[1], c.edge.shape[0])
            size[body] = tuple(max(a, b) for a, b in zip(size.get(body, shape), shape, strict=True))

    def pad(mesh_id: int, mesh):
        nvert, nface, width, nedge = size[bodies.get(mesh_id, -1)]
        face = _repeat_last(mesh.face, width, axis=1)
        return mesh.replace(
            vert=_repeat_last(mesh.vert, nvert, 0),
            face=_repeat_last(face, nface, 0),
            face_normal=_repeat_last(mesh.face_normal, nface, 0),
            edge=_repeat_last(mesh.edge, nedge, 0),
            edge_face_normal=_repeat_last(mesh.edge_face_normal, nedge, 0),
        )

    return [_with_meshes(model, pad) for model in models]


def without_degenerate_faces(model: mjx.Model) -> mjx.Model:
    """`model` whose convex meshes have no face or edge with a non-finite normal.

    MJX takes a face's normal from the cross product of two of its edges at its first vertex
    (mjx/_src/mesh.py); a face polygon with fewer than three distinct vertices there (seen on
    decomposed AutoMate pieces: 00320's socket_piece3 has two) gets 0/0, a NaN normal, and a
    separating-axis test that meets it returns NaN contacts: the physics went NaN mid-insertion
    in 5 of 8 scripted episodes of 00320. Such a face has no area and so no separating axis; it
    and any edge with a NaN adjacent normal become copies of the mesh's first sound one, which,
    like the padding, changes no support function, SAT maximum or contact face.
    """
    return _with_meshes(model, _without_degenerate_faces)


def _without_degenerate_faces(mesh_id: int, mesh):
    sound_face = np.isfinite(np.asarray(mesh.face_normal)).all(axis=1)
    efn = np.asarray(mesh.edge_face_normal)
    sound_edge = np.isfinite(efn.reshape(efn.shape[0], -1)).all(axis=1)
    if sound_face.all() and sound_edge.all():
        return mesh
    if not sound_face.any() or (sound_edge.size and not sound_edge.any()):
        raise SrsaError(
            f"mesh {mesh_id}: no face or edge of its convex hull has a finite normal "
            "(a degenerate piece: check the task's decomposition)"
        )
    faces = np.where(sound_face, np.arange(sound_face.size), np.argmax(sound_face))
    edges = np.arange(sound_edge.size)
    if sound_edge.size:
        edges = np.where(sound_edge, edges, np.argmax(sound_edge))
    return mesh.replace(
        face=_on_device(np.asarray(mesh.face)[faces]),
        face_normal=_on_device(np.asarray(mesh.face_normal)[faces]),
        edge=_on_device(np.asarray(mesh.edge)[edges]),
        edge_face_normal=_on_device(efn[edges]),
    )


def _with_meshes(model: mjx.Model, fix) -> mjx.Model:
    """`model` with fix(mesh id, mesh) for each of its convex meshes; `model` itself where fix
    returns every mesh as it was."""
    meshes = model._impl.mesh_convex
    convex = tuple(fix(i, mesh) for i, mesh in enumerate(meshes))
    if all(new is old for new, old in zip(convex, meshes, strict=True)):
        return model
    return model.replace(_impl=model._impl.replace(mesh_convex=convex))


# m: a face whose vertices spread further than this along its normal does not lie in the plane
# of that normal (the coplanar merge of a hull's faces leaves micrometres).
FACE_PLANE_TOLERANCE = 1e-5


def _face_plane_normal(points: np.ndarray, centroid: np.ndarray) -> np.ndarray | None:
    """The outward unit normal of the plane through a face's distinct `points` [N, 3] (least
    squares), or None for fewer than three points."""
    if points.shape[0] < 3:
        return None
    _, _, vt = np.linalg.svd(points - points.mean(axis=0))
    normal = vt[-1]
    return normal if normal @ (points.mean(axis=0) - centroid) > 0 else -normal


def with_face_plane_normals(model: mjx.Model) -> mjx.Model:
    """`model` whose convex meshes give each face the normal of the plane it lies in.

    MJX takes a merged face's normal from two of its edges at one vertex (mjx/_src/mesh.py);
    for some decomposed AutoMate pieces that is another face's direction (00700's socket_piece7
    and plug_piece1: side faces with a +-z or +-x normal, their vertices 2.9 and 6.3 mm apart
    along it). The separating-axis test then takes such a face as the reference face of the
    overlap axis, the clipping finds no point, and hulls 2 mm into each other read as apart.
    A face whose vertices spread more than FACE_PLANE_TOLERANCE along its normal, or whose
    normal points into the hull, gets its plane's outward normal, and the edges beside it the
    same; sound faces are left as they are.
    """
    return _with_meshes(model, _with_face_plane_normals)


def _with_face_plane_normals(_, mesh):
    face, normal = np.asarray(mesh.face), np.asarray(mesh.face_normal)
    vert = np.asarray(mesh.vert)
    centroid, tolerance = vert.mean(axis=0), FACE_PLANE_TOLERANCE
    along = np.einsum("fvk,fk->fv", face, normal)  # each face's vertices along its normal
    beyond = (vert @ normal.T).max(axis=0) - along.max(axis=1)  # > 0: not a bounding plane
    unsound = np.nonzero((np.ptp(along, axis=1) > tolerance) | (beyond > tolerance))[0]
    fixed = normal.copy()
    for f in unsound:
        points = np.unique(face[f], axis=0)
        plane = _face_plane_normal(points, centroid)
        # only a plane that bounds the hull: a face polygon that is not flat keeps its normal
        if plane is not None and (vert @ plane).max() - (points @ plane).max() < tolerance:
            fixed[f] = plane
    repaired = np.nonzero(np.any(fixed != normal, axis=1))[0]
    if repaired.size == 0:
        return mesh
    stored = np.asarray(mesh.edge_face_normal)
    edge_normal = stored.copy()
    ends = vert[np.asarray(mesh.edge)]  # [E, 2, 3]
    for f in repaired:
        # the edges of face f: both end points among its vertices
        on_face = np.all(
            np.any(np.all(np.isclose(ends[:, :, None], face[f][None, None]), -1), -1), -1
        )
        side = on_face[:, None] & np.all(stored == normal[f], axis=-1)
        edge_normal[side] = fixed[f]
    return mesh.replace(face_normal=_on_device(fixed), edge_face_normal=_on_device(edge_normal))


def _on_device(x: np.ndarray) -> jax.Array:
    """A host array (of a dtype jax keeps) as a device array by one transfer: jnp.asarray
    compiles a convert program for every distinct shape, hundreds over an env's meshes."""
    return jax.device_put(x)


def _repeat_last(x, size, axis):
    """x padded to `size` along `axis` by repeating its last entry; numpy on the host, then one
    device array (eager jnp ops here would compile a program per distinct shape)."""
    x = np.asarray(x)
    n = x.shape[axis]
    if n != size:
        last = np.take(x, [n - 1], axis=axis)
        x = np.concatenate([x, np.repeat(last, size - n, axis=axis)], axis=axis)
    return _on_device(x)
