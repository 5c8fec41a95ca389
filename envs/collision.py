"""Batched convex collision: mjx.collision with all mesh-mesh and plane-mesh pairs in one call.

MJX compiles one collision function per (geom types, mesh ids) group, so P plug pieces x S socket
pieces cost P*S compiled mesh-mesh functions. The meshes of one body share one padded convex
shape (envs.model_bank), so all mesh-mesh pairs of a condim run as one vmapped call on hull data
gathered per side, and all plane-mesh pairs as another. A broad phase keeps the pairs with the
smallest face-axis gap (`exact_mesh_pairs` of them); under jax.vmap only the kept pairs that touch
run the separating-axis test, gathered over the batch (`_gathered`). Other pairs use MJX's own
functions. Same contacts, in the same order, as mjx.collision, except that no point of a face
contact is deeper than the two hulls overlap along its normal. Uses private MJX modules, so
mujoco-mjx is pinned.
"""

import functools
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco.mjx._src import collision_convex as _mjx_cc
from mujoco.mjx._src import collision_driver as _mjx_cd
from mujoco.mjx._src import math as _mjx_math
from mujoco.mjx._src import support as _mjx_support
from mujoco.mjx._src.collision_types import ConvexInfo as _ConvexInfo

from srsa_jax.errors import SrsaError

# As ints: MJX's group keys hold numpy ints, and `mjtGeom == np.int32` is False in mujoco 4.0,
# so a `key.types in ((mjtGeom, mjtGeom),)` test never matched and every pair took MJX's path.
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)


def _plane_convex(plane_pos, plane_mat, convex: _ConvexInfo):
    """Up to 4 contacts of a convex hull with a plane (as mjx's plane_convex)."""
    vert = convex.vert
    local_plane = convex.mat.T @ (plane_pos - convex.pos)
    n_local = convex.mat.T @ plane_mat[:, 2]
    support = (local_plane - vert) @ n_local
    idx = _mjx_cc._manifold_points(vert, support > jnp.maximum(0.0, support.max() - 1e-3), n_local)
    pos = convex.pos + vert[idx] @ convex.mat.T
    n = plane_mat[:, 2]
    frame = jnp.stack([_mjx_math.make_frame(n)] * 4)
    unique = jnp.tril(idx == idx[:, None]).sum(axis=1) == 1
    dist = jnp.where(unique, -support[idx], 1.0)
    pos = pos - 0.5 * dist[:, None] * n
    return dist, pos, frame


# Full float32 products for the broad phase: a GPU may run a default-precision float32 matmul in
# TF32 (10-bit mantissa, ~0.05 mm at these coordinates), far above the gap's slack.
_matmul = functools.partial(jnp.matmul, precision=jax.lax.Precision.HIGHEST)


def hull_supports(vert: jax.Array, face_normal: jax.Array) -> jax.Array:
    """[..., F] each face plane's offset from the hull's origin (its vertices' largest extent
    along the face's normal), in the hull's own frame; vert [..., V, 3], face_normal [..., F, 3]."""
    return jnp.max(_matmul(vert, jnp.swapaxes(face_normal, -1, -2)), axis=-2)


def _face_separation(c1: _ConvexInfo, c2: _ConvexInfo, support1=None, support2=None) -> jax.Array:
    """Largest gap (m) between two convex hulls along any face normal of either: a lower bound
    on their distance, so a pair whose gap exceeds its contact margin has no active contact.

    The separating-axis test's face axes only; its edge-edge axes (plug edges x socket edges,
    most of its cost) are left to the exact test of the pairs that pass. Each hull's faces are
    tested in its own frame against the other's vertices, so the hulls' own extents along their
    normals (`hull_supports`, computed here unless given) are constants of the hull.
    """
    if support1 is None:
        support1 = hull_supports(c1.vert, c1.face_normal)
    if support2 is None:
        support2 = hull_supports(c2.vert, c2.face_normal)
    rel_mat = _matmul(c1.mat.T, c2.mat)  # c2's axes in c1's frame
    offset = _matmul(c1.mat.T, c2.pos - c1.pos)  # c2's origin in c1's frame
    vert2 = offset + _matmul(c2.vert, rel_mat.T)  # c2's vertices in c1's frame
    vert1 = _matmul(c1.vert - offset, rel_mat)  # c1's vertices in c2's frame
    gap1 = _matmul(vert2, c1.face_normal.T).min(0) - support1
    gap2 = _matmul(vert1, c2.face_normal.T).min(0) - support2
    return jnp.maximum(gap1.max(), gap2.max())


def _dot3(x: jax.Array, y: jax.Array) -> jax.Array:
    """[...] dot products over the last (xyz) axis of x, y [..., 3], broadcasting.

    Written out as three products rather than a reduction: XLA's CPU backend (jaxlib 0.10)
    turns a sum over a size-3 axis into a YNNPACK reduce several times slower than these
    elementwise terms, and on every backend it stays full float32 (a matmul may run in TF32 on
    a GPU)."""
    return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1] + x[..., 2] * y[..., 2]


def _pair_dots(x: jax.Array, y: jax.Array) -> jax.Array:
    """[M, N] dot products of x [M, 3] with y [N, 3]."""
    return _dot3(x[:, None, :], y[None, :, :])


def _unit(x: jax.Array) -> jax.Array:
    """x [..., 3] over its length; zero stays zero."""
    n = jnp.sqrt(_dot3(x, x))[..., None]
    return x / jnp.where(n == 0.0, 1e-6, n)


# Edges closer to parallel than about 1.1 degrees give no edge axis (MJX: 0.06 degrees). Their
# cross product's direction is set by the meshes' rounding, and on inexact hulls (AutoMate
# 00308) such a pair wins the Gauss-map test as a gap where the hulls overlap; the face axes
# beside them cover that contact.
_PARALLEL_EDGES_SIN = 0.02


def _best_edge_axis(centroid1, edges1, edges2, edge_normals1, edge_normals2):
    """The edge x edge separating axis of two hulls (one frame) with the largest separation.

    The test of MJX's `_sat_gaussmap` (Gauss-map arcs crossing, nearly parallel edges out, axis
    pointing away from hull 1's centroid) but written as [E2, E1] broadcasts, where MJX gathers
    E1 * E2 copies of each edge first: XLA fuses the broadcasts into the argmax, so nothing of
    size E1 * E2 x 3 is written to memory (at 16 pairs x 720 edge pairs x 8192 envs each such
    copy is 1.1 GB). Ties go to the same flat index as MJX's.

    Args:
      centroid1: [3] hull 1's origin in the common frame.
      edges1, edges2: [E1, 2, 3], [E2, 2, 3] edge end points.
      edge_normals1, edge_normals2: [E1, 2, 3], [E2, 2, 3] normals of each edge's two faces.
    Returns:
      (separation, unit axis [3], the two edges' end points [2, 2, 3]).
    """
    a0, b0 = edges1[:, 0], edges2[:, 0]
    # The pair spans a face of the Minkowski difference iff arc (n1, n1') crosses (-n2, -n2').
    n1, n1b = edge_normals1[:, 0], edge_normals1[:, 1]
    n2, n2b = -edge_normals2[:, 0], -edge_normals2[:, 1]
    arc1, arc2 = jnp.cross(n1b, n1), jnp.cross(n2b, n2)
    c_on_1, d_on_1 = _pair_dots(n2, arc1), _pair_dots(n2b, arc1)  # [E2, E1]
    a_on_2, b_on_2 = _pair_dots(arc2, n1), _pair_dots(arc2, n1b)
    spans_face = (c_on_1 * d_on_1 < 0) & (a_on_2 * b_on_2 < 0) & (c_on_1 * b_on_2 > 0)

    dir1, dir2 = _unit(a0 - edges1[:, 1]), _unit(b0 - edges2[:, 1])
    axis = jnp.cross(dir1[None, :, :], dir2[:, None, :])  # [E2, E1, 3]
    degenerate = _dot3(axis, axis) < _PARALLEL_EDGES_SIN**2
    axis = _unit(axis)
    outward = _dot3(axis, (a0 - centroid1)[None]) > 0.0
    sep = _dot3(axis, b0[:, None, :] - a0[None, :, :])
    sep = jnp.where(outward, sep, -sep)
    sep = jnp.where(degenerate | ~spans_face, -jnp.inf, sep).reshape(-1)
    best = jnp.argmax(sep)
    j2, j1 = best // edges1.shape[0], best % edges1.shape[0]
    best_axis = _unit(jnp.cross(dir1[j1], dir2[j2]))
    best_axis = jnp.where(jnp.dot(best_axis, a0[j1] - centroid1) > 0.0, best_axis, -best_axis)
    return sep[best], best_axis, jnp.stack([edges1[j1], edges2[j2]])


def _hull_contact(
    faces1,
    faces2,
    verts1,
    verts2,
    normals1,
    normals2,
    centroid1,
    edges1,
    edges2,
    edge_normals1,
    edge_normals2,
):
    """Up to 4 contacts of two hulls in hull 2's frame (MJX's SAT + face clipping, with the
    edge axes of `_best_edge_axis`): (dist [4], pos [4, 3], normal [3])."""
    axes = jnp.concatenate([normals1, -normals2])
    # Per axis, vertex by vertex, as MJX computes it: parallel faces of plug and socket tie
    # exactly, and a matmul, summing in another order, could break such a tie the other way
    # (another reference face, other contact points).
    dot = jax.vmap(functools.partial(jnp.dot, precision=jax.lax.Precision.HIGHEST), (None, 0))

    def overlap(axis):  # how far the hulls' supports along `axis` overlap
        return dot(axis, verts1).max() - dot(axis, verts2).min()

    face_sep = jax.vmap(overlap)(axes)
    face_separating = jnp.any(face_sep < 0)
    best = jnp.argmin(jnp.where(face_sep < 0, 1e6, face_sep))
    best_axis = axes[best]
    f1, f2 = jnp.argmax(normals1 @ best_axis), jnp.argmax(normals2 @ -best_axis)
    on1 = best < normals1.shape[0]
    dist, pos, normal = _mjx_cc._create_contact_manifold(
        jnp.where(on1, faces1[f1], faces2[f2]),
        jnp.where(on1, faces2[f2], faces1[f1]),
        jnp.where(on1, normals1[f1], normals2[f2]),
        jnp.where(on1, normals2[f2], normals1[f1]),
        -best_axis,
    )
    # No point lies deeper along the axis than the hulls overlap along it; MJX's face clipping
    # can put an incident face's points far below the reference face (a side face taken as the
    # incident one), and such a reading is a kick, not a contact.
    dist = jnp.where(face_separating, 1.0, jnp.maximum(dist, -face_sep[best]))

    edge_sep, edge_axis, edge_pts = _best_edge_axis(
        centroid1, edges1, edges2, edge_normals1, edge_normals2
    )
    deepest = dist.max()
    edge_wins = jnp.where(
        deepest < 0.0, edge_sep > deepest - 1e-6, (edge_sep < 0) & ~jnp.isinf(edge_sep)
    )
    # The edge pair's line distance is the hulls' separation along its axis only where the two
    # edges support the hulls along it; where the hull's edge-face normals pass the Gauss-map
    # test for edges that do not (AutoMate 00308), the line distance reads a gap where the
    # hulls overlap, and the face contact stands.
    edge_wins = edge_wins & ~face_separating & (jnp.abs(overlap(edge_axis) + edge_sep) < 1e-5)
    # Nor does an edge contact read deeper than the hulls overlap along the best face axis. MJX
    # lets any penetrating edge pair win where a face contact point is not below its reference
    # face, which is most touching contacts: AutoMate 00855's pieces, touching along a face
    # axis, read 1-1.6 mm deep along an edge axis and were kicked apart.
    edge_wins = edge_wins & (edge_sep >= -face_sep[best] - 1e-6)
    p1, p2 = _mjx_math.closest_segment_to_segment_points(
        edge_pts[0, 0], edge_pts[0, 1], edge_pts[1, 0], edge_pts[1, 1]
    )
    normal = jnp.where(edge_wins, edge_axis, normal[0])
    dist = jnp.where(edge_wins, jnp.array([1.0, 1.0, 1.0, 1.0]).at[0].set(edge_sep), dist)
    pos = jnp.where(edge_wins, jnp.tile(0.5 * (p1 + p2), (4, 1)), pos)
    return dist, pos, normal


def _convex_convex(c1: _ConvexInfo, c2: _ConvexInfo):
    """Contacts of two convex hulls: (dist [4], pos [4, 3], frame [4, 3, 3]), as MJX's
    convex-convex collider (same frames, padding and order), with its edge test fused."""
    nvert1, nvert2 = c1.face.shape[1], c2.face.shape[1]
    if nvert1 != nvert2:  # the face polygons must broadcast against each other
        pad = ((0, 0), (0, abs(nvert1 - nvert2)), (0, 0))
        if nvert1 < nvert2:
            c1 = c1.replace(face=jnp.pad(c1.face, pad, "edge"))
        else:
            c2 = c2.replace(face=jnp.pad(c2.face, pad, "edge"))
    swapped = c1.vert.shape[0] > c2.vert.shape[0]  # the hull with fewer vertices goes first
    if swapped:
        c1, c2 = c2, c1
    rel_pos = c2.mat.T @ (c1.pos - c2.pos)  # hull 1 in hull 2's frame
    rel_mat = c2.mat.T @ c1.mat
    verts1 = rel_pos + c1.vert @ rel_mat.T
    dist, pos, normal = _hull_contact(
        rel_pos + c1.face @ rel_mat.T,
        c2.face,
        verts1,
        c2.vert,
        c1.face_normal @ rel_mat.T,
        c2.face_normal,
        rel_pos,
        jnp.take(verts1, c1.edge, axis=0),
        jnp.take(c2.vert, c2.edge, axis=0),
        c1.edge_face_normal @ rel_mat.T,
        c2.edge_face_normal,
    )
    pos = c2.pos + pos @ c2.mat.T
    n = normal @ c2.mat.T
    n = -n if swapped else n
    dist = jnp.where(jnp.isinf(dist), jnp.finfo(dist.dtype).max, dist)
    frame = _mjx_math.make_frame(n)
    return dist, pos, jnp.stack([frame] * 4)


def stack_hulls(m, mesh_ids: np.ndarray):
    """Hull data of the meshes `mesh_ids` (one side of some pairs), stacked, and each pair's row
    in the stack."""
    unique = np.unique(mesh_ids)
    hulls = [m._impl.mesh_convex[i] for i in unique]
    if len({tuple(x.shape for x in jax.tree.leaves(h)) for h in hulls}) > 1:
        raise SrsaError(
            "batched_collision: the meshes on one side of the mesh pairs differ in padded "
            "convex shape; build the models through envs.model_bank.ModelBank"
        )
    stack = jax.tree.map(lambda *x: jnp.stack(x), *hulls)
    return stack, np.searchsorted(unique, mesh_ids)


def convex_info(m, d, stack, geom, row) -> _ConvexInfo:
    """Hull `row` of the stacked hull data `stack`, placed at geom `geom`'s pose (or arrays of
    rows and geoms, giving stacked infos)."""
    return _hull_info(jax.tree.map(lambda x: x[row], stack), placed(m, d, geom, row))


# A pair whose face-axis gap exceeds its margin by more than this (m) skips the SAT. The slack
# covers float32 rounding: the gap is computed in the other hull's frame than the SAT's.
_GAP_SLACK = 1e-6


def _numeric_value(m, name: str) -> float:
    """The model's numeric `name` as a float (-1 when absent; MJX's own reader rounds to int)."""
    i = _mjx_support.name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, name)
    return float(m.numeric_data[i]) if i >= 0 else -1.0


class HullTable(struct.PyTreeNode):
    """Hull data of the meshes on one side of some pairs, stacked along axis 0 (R rows), with
    each face plane's offset (`hull_supports`)."""

    vert: jax.Array  # [R, V, 3]
    face: jax.Array  # [R, F, W, 3]
    face_normal: jax.Array  # [R, F, 3]
    edge: jax.Array  # [R, E, 2] vertex indices
    edge_face_normal: jax.Array  # [R, E, 2, 3]
    support: jax.Array  # [R, F]

    def rows(self, row: jax.Array) -> "HullTable":
        return jax.tree.map(lambda x: x[row], self)


# The hull fields that MJX's convex meshes, HullTable and _ConvexInfo share.
_HULL_FIELDS = ("vert", "face", "face_normal", "edge", "edge_face_normal")


def _hull_fields(hulls) -> dict:
    return {name: getattr(hulls, name) for name in _HULL_FIELDS}


def hull_table(stack) -> HullTable:
    """The HullTable of stacked MJX convex meshes (`stack_hulls`)."""
    return HullTable(**_hull_fields(stack), support=hull_supports(stack.vert, stack.face_normal))


class Placed(struct.PyTreeNode):
    """One side of K pairs: each pair's geom pose and size, and its hull's row in the side's
    HullTable. Pairs are carried as these (a few numbers each) and their hull data looked up
    only where a test runs, so no [pairs, hull] copy is written for pairs that skip it."""

    pos: jax.Array  # [K, 3]
    mat: jax.Array  # [K, 3, 3]
    size: jax.Array  # [K, 3]
    row: jax.Array  # [K] int


def placed(m, d, geom, row) -> Placed:
    return Placed(pos=d.geom_xpos[geom], mat=d.geom_xmat[geom], size=m.geom_size[geom], row=row)


def _hull_info(hulls, where: Placed) -> _ConvexInfo:
    """hulls: a HullTable's rows or MJX convex meshes (their vertices, faces and edges)."""
    return _ConvexInfo(pos=where.pos, mat=where.mat, size=where.size, **_hull_fields(hulls))


def _pair_sat(hulls1, hulls2, placed1, placed2):
    return jax.vmap(_convex_convex)(_hull_info(hulls1, placed1), _hull_info(hulls2, placed2))


def _pair_gap(hulls1, hulls2, placed1, placed2):
    c1, c2 = _hull_info(hulls1, placed1), _hull_info(hulls2, placed2)
    return jax.vmap(_face_separation)(c1, c2, hulls1.support, hulls2.support)


@functools.cache
def _gathered(fn, per_env: float):
    """g(selected [K], fill, tables, sides) -> fn(*hulls, *sides) where selected, else fill
    (pytrees of [K, ...]): one env's K pairs, fn evaluated on the selected ones, `hulls` the
    rows `p.row` of each HullTable of `tables` for the Placed `p` of `sides`.

    Under jax.vmap over B envs, few of each env's pairs are selected (near enough to matter), so
    the selected pairs of the whole batch are gathered into ceil(per_env * B) slots and only
    those run fn, in as many rounds as it takes (one, while no more than that many are
    selected); their hull rows are looked up per slot, in the round. So nothing selected is
    left out and an env's results do not depend on the rest of its batch. Nested vmaps gather
    over the innermost only (an outer vmap runs the rounds of its slowest member).
    """

    def every_pair(selected, fill, tables, sides):
        hulls = [t.rows(p.row) for t, p in zip(tables, sides, strict=True)]

        def keep(found, other):
            return jnp.where(selected.reshape((-1,) + (1,) * (found.ndim - 1)), found, other)

        return jax.tree.map(keep, fn(*hulls, *sides), fill)

    one_env = jax.custom_batching.custom_vmap(every_pair)

    @one_env.def_vmap
    def batch_of_envs(axis_size, in_batched, selected, fill, tables, sides):
        def batched(x, is_batched):
            return x if is_batched else jnp.broadcast_to(x, (axis_size,) + x.shape)

        selected, fill, sides = jax.tree.map(
            batched, (selected, fill, sides), (in_batched[0], in_batched[1], in_batched[3])
        )
        batch, pairs = selected.shape
        total = batch * pairs
        selected, fill, sides = jax.tree.map(
            lambda x: x.reshape((total,) + x.shape[2:]), (selected, fill, sides)
        )
        slots = min(total, max(pairs, math.ceil(per_env * batch)))
        rank = jnp.cumsum(selected) - 1  # of each selected pair among the batch's
        rounds = (selected.sum() + slots - 1) // slots

        def look_up(table, table_batched, row, env):
            # A table leaf that differs between envs is [B, R, ...]; one they share is [R, ...].
            return jax.tree.map(lambda x, b: x[env, row] if b else x[row], table, table_batched)

        def one_round(r, out):
            in_round = selected & (rank // slots == r)
            (index,) = jnp.nonzero(in_round, size=slots, fill_value=total)  # total: empty
            index_ = jnp.minimum(index, total - 1)
            picked = jax.tree.map(lambda x: x[index_], sides)
            hulls = [
                look_up(t, b, p.row, index_ // pairs)
                for t, b, p in zip(tables, in_batched[2], picked, strict=True)
            ]
            found = fn(*hulls, *picked)
            return jax.tree.map(lambda o, f: o.at[index].set(f, mode="drop"), out, found)

        out = jax.lax.fori_loop(0, rounds, one_round, fill)
        out = jax.tree.map(lambda x: x.reshape((batch, pairs) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return one_env


def _separate(num_pairs: int, dtype):
    """MJX's output for separate hulls, for `num_pairs` pairs: distance 1 at every point; the
    position and frame, unused, fixed."""
    return (
        jnp.ones((num_pairs, 4), dtype),
        jnp.zeros((num_pairs, 4, 3), dtype),
        jnp.broadcast_to(jnp.eye(3, dtype=dtype), (num_pairs, 4, 3, 3)),
    )


def _mesh_pair_contacts(m, contact, tables, placed1, placed2, max_pairs: int):
    """(contact, dist [K, 4], pos [K, 4, 3], frame [K, 4, 3, 3]) of the mesh-mesh pairs: the
    broad phases (bounding spheres, face axes), then the SAT on the pairs that may touch.
    `tables` holds each side's HullTable, `placed1`, `placed2` the pairs' sides."""
    gap_per_env = _numeric_value(m, "gap_pairs_per_env")
    sat_per_env = _numeric_value(m, "sat_pairs_per_env")
    num_pairs = placed1.pos.shape[0]

    def every(fn):
        return fn(tables[0].rows(placed1.row), tables[1].rows(placed2.row), placed1, placed2)

    if not (-1 < max_pairs < num_pairs or sat_per_env > 0):
        return (contact, *every(_pair_sat))
    if gap_per_env > 0:
        # Spheres about each piece's origin that hold it: their gap is also a lower bound on
        # the distance, so a pair whose spheres are apart by more than its margin keeps that
        # gap, and only the others get the tighter face-axis one.
        centres = jnp.linalg.norm(placed1.pos - placed2.pos, axis=-1)
        sphere_gap = centres - m.geom_rbound[contact.geom[:, 0]] - m.geom_rbound[contact.geom[:, 1]]
        near = sphere_gap - contact.includemargin <= _GAP_SLACK
        gather = _gathered(_pair_gap, gap_per_env)
        gap = gather(near, sphere_gap, tables, (placed1, placed2))
    else:
        gap = every(_pair_gap)
    gap = gap - contact.includemargin
    if -1 < max_pairs < num_pairs:
        # The pairs closest to touching along a face axis go to the SAT.
        _, keep = jax.lax.top_k(-gap, k=max_pairs)
        contact, placed1, placed2, gap = jax.tree.map(
            lambda x: x[keep], (contact, placed1, placed2, gap)
        )
    if sat_per_env > 0:
        touching = gap <= _GAP_SLACK
        fill = _separate(touching.shape[0], placed1.pos.dtype)
        found = _gathered(_pair_sat, sat_per_env)(touching, fill, tables, (placed1, placed2))
        return (contact, *found)
    return (contact, *every(_pair_sat))


def batched_collision(m, d):
    """mjx.collision with all mesh-mesh pairs (and all plane-mesh pairs) batched per condim."""
    if d._impl.ncon == 0:
        return d
    groups = _mjx_cd._contact_groups(m, d)

    place = jax.vmap(convex_info, in_axes=(None, None, None, 0, 0))  # one hull a pair
    merged: dict = {}
    done = []
    for key, contact in groups.items():
        types = tuple(int(t) for t in key.types)
        if types in ((_MESH, _MESH), (_PLANE, _MESH)):
            n = contact.geom.shape[0]
            ids = np.stack([np.full(n, key.data_ids[0]), np.full(n, key.data_ids[1])], axis=1)
            merged.setdefault((types, key.condim), []).append((contact, ids))
            continue
        func = _mjx_cd._COLLISION_FUNC[key.types]
        dist, pos, frame = func(m, d, key, contact.geom)
        if func.ncon > 1:
            contact = jax.tree.map(lambda x, r=func.ncon: jnp.repeat(x, r, axis=0), contact)
        done.append((key.condim, contact.replace(dist=dist, pos=pos, frame=frame)))

    max_pairs = _mjx_cd._numeric(m, "max_mesh_pairs")
    for (types, condim), parts in merged.items():
        contact = jax.tree.map(lambda *x: jnp.concatenate(x), *[p[0] for p in parts])
        mesh_ids = np.concatenate([p[1] for p in parts])
        stack1, rows1 = stack_hulls(m, mesh_ids[:, 1])
        if types == (_MESH, _MESH):
            stack0, rows0 = stack_hulls(m, mesh_ids[:, 0])
            ids = jnp.asarray(np.stack([rows0, rows1], axis=1))
        else:
            ids = jnp.asarray(np.stack([rows1, rows1], axis=1))  # column 0 (the plane) unused
        geom = contact.geom
        if types == (_MESH, _MESH):
            tables = (hull_table(stack0), hull_table(stack1))
            placed1 = placed(m, d, geom[:, 0], ids[:, 0])
            placed2 = placed(m, d, geom[:, 1], ids[:, 1])
            contact, dist, pos, frame = _mesh_pair_contacts(
                m, contact, tables, placed1, placed2, max_pairs
            )
        else:
            c2 = place(m, d, stack1, geom[:, 1], ids[:, 1])
            dist, pos, frame = jax.vmap(_plane_convex)(
                d.geom_xpos[geom[:, 0]], d.geom_xmat[geom[:, 0]], c2
            )
        contact = jax.tree.map(lambda x: jnp.repeat(x, 4, axis=0), contact)
        contact = contact.replace(
            dist=dist.reshape(-1), pos=pos.reshape(-1, 3), frame=frame.reshape(-1, 3, 3)
        )
        done.append((condim, contact))

    max_points = _mjx_cd._numeric(m, "max_contact_points")
    per_condim = []
    for condim in sorted({c for c, _ in done}):
        parts = [c for k, c in done if k == condim]
        contact = jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
        if -1 < max_points < contact.dist.shape[0]:  # keep the deepest, as mjx.collision does
            _, keep = jax.lax.top_k(-contact.dist, k=max_points)
            contact = jax.tree.map(lambda x, keep=keep: x[keep], contact)
        per_condim.append(contact)
    contact = jax.tree.map(lambda *x: jnp.concatenate(x), *per_condim)
    return d.tree_replace({"_impl.contact": contact})


def active_contacts(d):
    """Contacts of one env inside their margin (dist < includemargin): the constraint rows that
    can push. `physics.max_contact_points` keeps the deepest that many; a count above it means
    a contact is dropped."""
    return (d._impl.contact.dist < d._impl.contact.includemargin).sum()
