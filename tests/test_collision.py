"""envs.collision without an env: the face-axis gap by hand, the batch gather, the pair cap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import collision, scene


def test_face_separation_of_two_cubes_by_hand():
    """Unit cubes, the second turned 45 degrees about z with its centre 1.5 m along x: along
    the first cube's x face the gap is 1.5 - 0.5 - sqrt(2)/2; the turned cube's face normals see
    them overlap; the lower bound is the larger. Moved to 0.9 m the cubes overlap."""
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    normals = np.concatenate([np.eye(3), -np.eye(3)])
    turn = np.array([[1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, np.sqrt(2.0)]]) / np.sqrt(2.0)

    def cube(x, mat):
        return collision._ConvexInfo(
            pos=jnp.array([x, 0.0, 0.0]),
            mat=jnp.asarray(mat),
            size=None,
            vert=jnp.asarray(corners),
            face=None,
            face_normal=jnp.asarray(normals),
            edge=None,
            edge_face_normal=None,
        )

    gap = collision._face_separation(cube(0.0, np.eye(3)), cube(1.5, turn))
    np.testing.assert_allclose(float(gap), 1.0 - np.sqrt(0.5), atol=1e-6)
    gap_swapped = collision._face_separation(cube(1.5, turn), cube(0.0, np.eye(3)))
    np.testing.assert_allclose(float(gap_swapped), float(gap), atol=1e-6)
    assert float(collision._face_separation(cube(0.0, np.eye(3)), cube(0.9, turn))) < 0.0


def test_face_separation_of_off_centre_hulls_equals_the_world_frame_gap():
    """Hulls whose vertices sit off their origin, at random poses: the gap (each hull's faces
    tested in its own frame, its extents given or computed) equals the largest of
    min(other's vertices . n) - max(own vertices . n) over both hulls' world-frame normals."""
    from mujoco.mjx._src import math as mjx_math

    rng = np.random.default_rng(3)
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    normals = np.concatenate([np.eye(3), -np.eye(3)])

    def hull(half, shift, pos, quat):
        return collision._ConvexInfo(
            pos=jnp.asarray(pos, jnp.float32), size=None, face=None, edge=None,
            mat=mjx_math.quat_to_mat(jnp.asarray(quat / np.linalg.norm(quat), jnp.float32)),
            vert=jnp.asarray(corners * half + shift, jnp.float32),
            face_normal=jnp.asarray(normals, jnp.float32), edge_face_normal=None,
        )  # fmt: skip

    def world_gap(a, b):
        va, vb = (np.asarray(h.vert) @ np.asarray(h.mat).T + np.asarray(h.pos) for h in (a, b))
        best = -np.inf
        for own, other, h in ((va, vb, a), (vb, va, b)):
            for n in np.asarray(h.face_normal) @ np.asarray(h.mat).T:
                best = max(best, (other @ n).min() - (own @ n).max())
        return best

    for _ in range(20):
        a = hull(rng.uniform(0.01, 0.03, 3), rng.uniform(-0.02, 0.02, 3), rng.normal(size=3) * 0.03,
                 rng.normal(size=4))  # fmt: skip
        b = hull(rng.uniform(0.01, 0.03, 3), rng.uniform(-0.02, 0.02, 3), rng.normal(size=3) * 0.03,
                 rng.normal(size=4))  # fmt: skip
        want = world_gap(a, b)
        given = collision._face_separation(
            a,
            b,
            collision.hull_supports(a.vert, a.face_normal),
            collision.hull_supports(b.vert, b.face_normal),
        )
        np.testing.assert_allclose(float(collision._face_separation(a, b)), want, atol=1e-6)
        np.testing.assert_allclose(float(given), want, atol=1e-6)


def _first_corners_and_shift(hulls, side):
    return hulls.vert[:, 0, 0] + hulls.face[:, 0, 0, 0], side.pos + 1.0


def test_gathered_evaluates_exactly_the_selected_pairs_in_one_or_more_rounds():
    """collision._gathered under vmap: fn's value on the selected pairs (their hull rows looked up
    in a table that differs between envs, or one they share), the fill elsewhere, alike with
    slots for every selected pair of the batch (one round) and for a third of them."""
    rng = np.random.default_rng(0)
    envs, pairs, rows = 6, 5, 4

    def normal(*shape):
        return jnp.asarray(rng.normal(size=shape), jnp.float32)

    table = collision.HullTable(
        vert=normal(envs, rows, 7, 3),
        face=normal(rows, 2, 3, 3),  # shared by every env
        face_normal=normal(envs, rows, 2, 3),
        edge=jnp.zeros((rows, 3, 2), jnp.int32),
        edge_face_normal=normal(envs, rows, 3, 2, 3),
        support=normal(envs, rows, 2),
    )
    table_axes = collision.HullTable(
        vert=0, face=None, face_normal=0, edge=None, edge_face_normal=0, support=0
    )
    side = collision.Placed(
        pos=normal(envs, pairs, 3),
        mat=normal(envs, pairs, 3, 3),
        size=normal(envs, pairs, 3),
        row=jnp.asarray(rng.integers(0, rows, size=(envs, pairs)), jnp.int32),
    )
    selected = jnp.asarray(rng.random((envs, pairs)) < 0.4)
    fill = (jnp.full((envs, pairs), -7.0), jnp.zeros((envs, pairs, 3)))
    row = np.asarray(side.row)
    corners = np.asarray(table.vert)[np.arange(envs)[:, None], row, 0, 0]
    corners = corners + np.asarray(table.face)[row, 0, 0, 0]
    want = (
        np.where(selected, corners, -7.0),
        np.where(selected[..., None], np.asarray(side.pos) + 1.0, 0.0),
    )
    first = jax.tree.map(lambda x: x[0], (selected, fill, side))
    varying = [k for k, axis in vars(table_axes).items() if axis == 0]
    table_0 = table.replace(**{k: getattr(table, k)[0] for k in varying})
    count = int(selected.sum())
    for per_env in (count / envs, count / (3 * envs)):
        gathered = collision._gathered(_first_corners_and_shift, per_env)
        run = jax.vmap(
            lambda s, f, t, p, g=gathered: g(s, f, (t,), (p,)), in_axes=(0, 0, table_axes, 0)
        )
        got = jax.jit(run)(selected, fill, table, side)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g), w)
        alone = gathered(first[0], first[1], (table_0,), (first[2],))
        np.testing.assert_array_equal(np.asarray(alone[0]), want[0][0])


def test_exact_mesh_pairs_per_plug_piece_explicit_and_all():
    """4 pairs per plug piece slot, at least enough for max_contact_points, -1 when that is
    every pair; an explicit max_mesh_pairs wins and is checked against max_contact_points."""
    phys = scene.default_physics_config()
    procedural = scene.SceneLayout(plug_vertices=(8,) * 4, socket_vertices=(8,) * 12)
    one_plug_piece = scene.SceneLayout(plug_vertices=(8,), socket_vertices=(8,) * 9)
    assert scene.exact_mesh_pairs(phys, procedural) == 16
    assert scene.exact_mesh_pairs(phys, one_plug_piece) == 8  # 4 pairs hold < 32 contacts
    phys.mesh_pairs_per_plug_piece = 12
    assert scene.exact_mesh_pairs(phys, procedural) == -1  # 48 = every pair
    phys.mesh_pairs_per_plug_piece = 0
    assert scene.exact_mesh_pairs(phys, procedural) == -1
    phys.max_mesh_pairs = 10
    assert scene.exact_mesh_pairs(phys, procedural) == 10
    phys.max_mesh_pairs = 4
    with pytest.raises(srsa_jax.errors.SrsaError, match="max_contact_points <= 4 \\* max_mesh"):
        scene.exact_mesh_pairs(phys, procedural)


def test_a_batch_of_16_finds_the_plug_inside_the_socket_wall():
    """A recorded state whose plug overlaps a socket piece by ~4.6 mm, vmapped at a batch of 16
    (the other envs' plugs lifted clear): the collision reports the overlap. XLA CPU's YNNPACK
    fusions (jaxlib 0.10) dropped it at 16 envs and more (srsa_jax._xla_flags turns them off)."""
    from mujoco import mjx

    from envs.insertion import default_config, make_env
    from envs.substep import fwd_position
    from srsa_jax.tasks import get_task

    env = make_env([get_task("round10-w6-d5-c0.10-f10")], default_config())
    qpos = np.array(
        [0.049763218, 0.42747632, 0.029350417, -2.4839442, -0.076729074, 2.9044902, 0.92669666,
         0.0030007516, 0.0029992489, 0.45794484, 0.041469768, -0.0054271161, 0.99998009,
         -0.0030701733, 0.0025049048, 0.0049317698],
        np.float32,
    )  # fmt: skip
    mocap = np.array([[0.45263687, 0.043460347, 0.0]], np.float32)

    def contacts(q):
        data = mjx.make_data(env.bank.base).replace(qpos=q, mocap_pos=jnp.asarray(mocap))
        return fwd_position(env.bank.model(0), data)._impl.contact.dist

    batch = np.tile(qpos, (16, 1))
    batch[1:, env.index.plug_qpos + 2] += 0.2
    dist = np.asarray(jax.jit(jax.vmap(contacts))(jnp.asarray(batch)))
    assert dist[0].min() < -0.004, f"deepest contact {dist[0].min() * 1e3:.2f} mm"


def _placed_hull(hull, pos, mat):
    return collision._hull_info(hull, collision.Placed(pos=pos, mat=mat, size=None, row=None))


def test_no_contact_point_is_deeper_than_the_hulls_overlap_along_its_normal():
    """A 4 mm sliver tetrahedron at 4096 random poses on a pentagonal prism (faces of 3, 4 and
    5 vertices, padded to one size): MJX's face clipping puts some clipped points below the
    reference face by more than the hulls overlap along the contact normal (garbage points of
    a padded polygon, which kick the plug); ours bounds every point by that overlap and
    otherwise returns MJX's contacts."""
    import mujoco
    from mujoco import mjx
    from mujoco.mjx._src import collision_convex as mjx_convex
    from mujoco.mjx._src import math as mjx_math

    rng = np.random.default_rng(0)
    angle = np.arange(5) * 2 * np.pi / 5
    prism = np.concatenate(
        [np.c_[np.cos(angle) * 0.01, np.sin(angle) * 0.01, np.full(5, z)] for z in (-4e-3, 4e-3)]
    )
    sliver = np.array([[0, 0, 0], [1, 0.2, 6], [1.6, 0.4, 0.5], [0.3, 1.5, 0.3]]) * 1e-3
    mesh = '<mesh name="{}" vertex="{}"/>'.format
    xml = (
        f"<mujoco><asset>{mesh('prism', ' '.join(map(str, prism.ravel())))}"
        f"{mesh('sliver', ' '.join(map(str, sliver.ravel())))}</asset><worldbody>"
        '<geom type="mesh" mesh="prism"/><body><freejoint/><geom type="mesh" mesh="sliver"/>'
        "</body></worldbody></mujoco>"
    )
    hulls = mjx.put_model(mujoco.MjModel.from_xml_string(xml))._impl.mesh_convex
    base, tip = hulls
    n = 4096
    quat = rng.normal(size=(n, 4))
    mats = jax.vmap(mjx_math.quat_to_mat)(jnp.asarray(quat / np.linalg.norm(quat, axis=1)[:, None]))
    offsets = np.c_[rng.uniform(-0.012, 0.012, (n, 2)), rng.uniform(0.0, 0.006, n)]
    offsets = jnp.asarray(offsets, jnp.float32)

    def run(collider):
        def one(offset, mat):
            dist, _, normal = collider(
                _placed_hull(tip, offset, mat), _placed_hull(base, jnp.zeros(3), jnp.eye(3))
            )
            return dist, normal.reshape(-1, 3)[0] if normal.ndim == 2 else normal[0, 0]

        return jax.device_get(jax.jit(jax.vmap(one))(offsets, mats))

    def excess(dist, normal):  # how much deeper than the overlap along the normal, per pose
        tip_vert = np.asarray(offsets)[:, None] + np.einsum(
            "vj,nij->nvi", np.asarray(tip.vert), np.asarray(mats)
        )
        a, b = np.einsum("nvi,ni->nv", tip_vert, normal), np.asarray(base.vert) @ normal.T
        overlap = np.minimum(a.max(1) - b.min(0), b.max(0) - a.min(1))
        return np.where((dist < 0).any(1), -dist.min(1) - overlap, 0.0)

    (ours, our_normal), (theirs, their_normal) = (
        run(collision._convex_convex),
        run(lambda c1, c2: mjx_convex._convex_convex(c1, c2)),
    )
    theirs_excess = excess(theirs, their_normal)
    assert (theirs_excess > 1e-4).sum() >= 3  # MJX's deep readings: the test can fail
    assert excess(ours, our_normal).max() < 1e-5
    within = (theirs_excess <= 1e-6) & (theirs < 0).any(1)
    assert within.sum() > 1000
    # Elsewhere the same contacts, but for the odd near-tie of two face axes that float rounding
    # (XLA's optimisation level, a GPU) settles the other way: another reference face.
    differ = (np.abs(ours - theirs) > 1e-6).any(1) & within
    assert differ.sum() <= 0.005 * within.sum(), np.flatnonzero(differ)


def _box_hull(size):
    """A cube of side `size` with a corner at the origin: vertices [8, 3], faces [6, 4, 3]
    (counter-clockwise about their outward normals), normals [6, 3]."""
    import itertools

    corners = np.array(list(itertools.product((0.0, 1.0), repeat=3))) * size
    normals = np.concatenate([np.eye(3), -np.eye(3)])
    faces = []
    for n in normals:
        face = corners[np.isclose(corners @ n, (corners @ n).max())]
        u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.5 else [0, 1.0, 0])
        rel = face - face.mean(0)
        faces.append(face[np.argsort(np.arctan2(rel @ np.cross(n, u), rel @ u))])
    return corners, np.array(faces), normals


# Edge-face normals for one edge of each hull that pass the Gauss-map test together, whatever
# the edges (the test reads only the normals), as inexact hull normals can.
_GAUSS_PASSING_EDGE_NORMALS = (
    np.array([[[0.189, -0.198, 0.962], [0.16, -0.818, 0.552]]]),
    np.array([[[0.742, 0.539, -0.4], [-0.897, -0.442, 0.029]]]),
)


def _pair_args(*hull_arrays):
    """`_hull_contact`'s first nine arguments as float32 and its two edge-face normals, the
    unit _GAUSS_PASSING_EDGE_NORMALS."""
    unit = [jnp.asarray(n / np.linalg.norm(n, axis=-1, keepdims=True), jnp.float32)
            for n in _GAUSS_PASSING_EDGE_NORMALS]  # fmt: skip
    return [jnp.asarray(x, jnp.float32) for x in hull_arrays], unit


def test_an_edge_pair_that_does_not_support_the_hulls_reads_no_gap():
    """A 1 cm cube tilted 0.1 rad about x sinks 2 mm into another; its vertical edge and the
    lower cube's, 3 mm apart along x, come with edge-face normals that pass the Gauss-map test
    (as the inexact normals of MJX's merged coplanar faces can, AutoMate 00308). Their line
    distance, +3 mm along -x, is no separation of the hulls (which overlap along every axis):
    the contact is the face contact, 2 mm deep along z."""
    s, tilt = 0.01, 0.1
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    shift = np.array([0.003, 0.002, s - 0.002])
    verts2, faces2, normals2 = _box_hull(s)
    verts1, faces1, normals1 = verts2 @ rot.T + shift, faces2 @ rot.T + shift, normals2 @ rot.T
    centroid1 = shift + rot @ np.full(3, s / 2)
    edges1 = np.array([[shift, shift + rot @ [0, 0, s]]])
    edges2 = np.array([[[0, 0, 0], [0, 0, s]]], float)
    args, unit = _pair_args(
        faces1, faces2, verts1, verts2, normals1, normals2, centroid1, edges1, edges2
    )
    line_sep, axis, _ = collision._best_edge_axis(*args[6:], *unit)
    assert abs(float(line_sep) - 0.003) < 1e-6  # the pair passes the test, reading a 3 mm gap
    np.testing.assert_allclose(np.asarray(axis), [-1.0, 0.0, 0.0], atol=1e-6)

    dist, _, normal = collision._hull_contact(*args, *unit)
    np.testing.assert_allclose(float(np.min(dist)), -0.002, atol=1e-6)
    np.testing.assert_allclose(np.abs(np.asarray(normal)), [0.0, 0.0, 1.0], atol=1e-6)


def test_nearly_parallel_edges_give_no_edge_axis():
    """The Gauss-map-passing edge pair of the test above with the upper cube tilted 0.3 degrees
    instead of 5.7: edges that close to parallel give no edge axis (their cross product points
    where the meshes' rounding sends it); at 3 degrees the pair's axis stands."""
    _, unit = _pair_args()
    edges2 = jnp.asarray([[[0, 0, 0], [0, 0, 0.01]]], jnp.float32)
    shift = np.array([0.003, 0.002, 0.008])

    def line_sep(tilt):
        top = shift + 0.01 * np.array([0.0, -np.sin(tilt), np.cos(tilt)])
        edges1 = jnp.asarray([[shift, top]], jnp.float32)
        centroid1 = jnp.asarray(shift + [0.005, 0.005, 0.005], jnp.float32)
        return float(collision._best_edge_axis(centroid1, edges1, edges2, *unit)[0])

    assert np.isneginf(line_sep(0.005))
    assert abs(line_sep(0.05) - 0.003) < 1e-6


def test_an_edge_contact_reads_no_deeper_than_the_best_face_axis():
    """A 1 cm cube over another, 1 mm into it along x and y and 10 um along z. Its bottom
    face's polygon is given the top face's vertices (a face whose polygon is not where its
    normal says, as on inexact hulls), so the face contact along z clips to points above the
    reference face: no penetrating point. Its bottom x edge and the lower cube's vertical edge
    (Gauss-map normals as above) support the hulls along y, 1 mm deep; MJX's rule takes that
    pair wherever the face contact has a point that is not penetrating. The reading is bounded
    by the 10 um along z."""
    s = 0.01
    verts2, faces2, normals2 = _box_hull(s)
    shift = np.array([s - 0.001, s - 0.001, s - 1e-5])
    verts1, faces1, normals1 = verts2 + shift, faces2 + shift, normals2
    top, bottom = np.argmax(normals1[:, 2]), np.argmin(normals1[:, 2])
    faces1 = faces1.copy()
    faces1[bottom] = faces1[top][::-1]
    centroid1 = shift + s / 2
    edges1 = np.array([[shift, shift + [s, 0, 0]]])
    edges2 = np.array([[[s, s, 0], [s, s, s]]])
    args, unit = _pair_args(
        faces1, faces2, verts1, verts2, normals1, normals2, centroid1, edges1, edges2
    )
    edge_sep, axis, _ = collision._best_edge_axis(*args[6:], *unit)
    np.testing.assert_allclose(float(edge_sep), -0.001, atol=1e-6)  # the pair: 1 mm along y
    np.testing.assert_allclose(np.abs(np.asarray(axis)), [0.0, 1.0, 0.0], atol=1e-6)

    dist, _, normal = collision._hull_contact(*args, *unit)
    assert float(np.min(dist)) > -1.1e-5
    np.testing.assert_allclose(np.abs(np.asarray(normal)), [0.0, 0.0, 1.0], atol=1e-6)
