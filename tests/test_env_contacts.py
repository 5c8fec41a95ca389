"""The env's collider on CPU against MJX's: padding, repaired hulls, batched and gathered mesh
pairs, the fused edge test and the broad phase, on the pushed-down states of tests/env_world.py."""

import jax
import jax.numpy as jnp
import numpy as np
from env_world import BATCH, task_of
from mujoco import mjx

from envs import collision, insertion, model_bank, scene
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS


def test_contacts_do_not_depend_on_how_the_meshes_are_padded(env, pushed_down):
    """The env pads socket pieces and plug pieces to two shapes (one per body); padding every mesh
    to the one largest shape, as before, must give the same contacts."""
    final, rec = pushed_down
    assert (rec["min_dist"][-1] < 0).sum() >= 2  # plug-socket contacts in several envs
    d = final.pipeline_state
    models = [env.bank.model(k) for k in range(len(env.tasks))]
    one_shape = model_bank.pad_convex(models, by_body=False)

    def edge_counts(m):
        return {c.edge.shape[0] for c in m._impl.mesh_convex}

    assert len(edge_counts(models[0])) == 2  # socket pieces and plug pieces differ
    assert all(len(edge_counts(m)) == 1 for m in one_shape)
    collide = jax.jit(collision.batched_collision)
    for b, task in enumerate(task_of(final)):
        d_b = jax.tree.map(lambda x, b=b: x[b], d)
        got = collide(models[task], d_b)._impl.contact
        want = collide(one_shape[task], d_b)._impl.contact
        np.testing.assert_allclose(np.asarray(got.dist), np.asarray(want.dist), atol=1e-7)
        np.testing.assert_allclose(np.asarray(got.pos), np.asarray(want.pos), atol=1e-7)
        np.testing.assert_array_equal(np.asarray(got.geom), np.asarray(want.geom))


def _repaired_contacts_match(env, final, corrupt, repair, atol=1e-7):
    """(repaired, sound) models of each env's task in `final`, after asserting that the
    repaired model's contacts are the sound model's and that those of the model with
    `corrupt` (mesh -> mesh) applied to every socket piece differ in at least one env (so the
    check can fail)."""
    socket_meshes = {int(env.bank.base.geom_dataid[g]) for g in np.asarray(env.index.socket_geoms)}

    def corrupted(model):
        convex = list(model._impl.mesh_convex)
        for i in socket_meshes:
            convex[i] = corrupt(convex[i])
        return model.replace(_impl=model._impl.replace(mesh_convex=tuple(convex)))

    collide = jax.jit(collision.batched_collision)
    differed, out = 0, []
    for b, task in enumerate(task_of(final)):
        d_b = jax.tree.map(lambda x, b=b: x[b], final.pipeline_state)
        sound = env.bank.model(task)
        bad = corrupted(sound)
        fixed = repair(bad)
        want = collide(sound, d_b)._impl.contact
        got = collide(fixed, d_b)._impl.contact
        np.testing.assert_allclose(np.asarray(got.dist), np.asarray(want.dist), atol=atol)
        np.testing.assert_allclose(np.asarray(got.pos), np.asarray(want.pos), atol=atol)
        np.testing.assert_array_equal(np.asarray(got.geom), np.asarray(want.geom))
        broken = collide(bad, d_b)._impl.contact
        differed += not np.allclose(np.asarray(broken.dist), np.asarray(want.dist), atol=atol)
        out.append((fixed, sound))
    assert differed > 0  # the corruption does change contacts
    return out


def test_degenerate_hull_faces_are_replaced_so_contacts_stay_those_of_the_sound_hull(
    env, pushed_down
):
    """A face with fewer than three distinct vertices gets a NaN normal from MJX (00320's
    socket_piece3 has two; its physics went NaN mid-insertion). Appended to every socket piece
    with such a face and an edge with NaN normals, the hulls give other contacts (NaN or
    missing); `_without_degenerate_faces` makes them the sound hulls' contacts again."""
    final, _ = pushed_down

    def degenerate(c):
        face = jnp.asarray(c.face)
        bad_face = face[0].at[2:].set(face[0, 0])  # vertices A, B, A, A, ...
        return c.replace(
            face=jnp.concatenate([face, bad_face[None]]),
            face_normal=jnp.concatenate([c.face_normal, jnp.full((1, 3), jnp.nan)]),
            edge=jnp.concatenate([c.edge, c.edge[:1]]),
            edge_face_normal=jnp.concatenate([c.edge_face_normal, jnp.full((1, 2, 3), jnp.nan)]),
        )

    for fixed, _ in _repaired_contacts_match(
        env, final, degenerate, model_bank.without_degenerate_faces
    ):
        assert all(np.isfinite(np.asarray(c.face_normal)).all() for c in fixed._impl.mesh_convex)
    clean = env.bank.model(0)
    assert model_bank.without_degenerate_faces(clean) is clean  # sound hulls are left as they are


def test_faces_get_the_normal_of_their_plane_so_contacts_stay_those_of_the_sound_hull(
    env, pushed_down
):
    """MJX gives some merged hull faces another face's direction as their normal (00700's
    socket_piece7: side faces with a +-x normal); the SAT then clips against the wrong face and
    finds no contact. Each socket piece's face normals handed one face on (and the edges' as
    MJX copies them), the hulls give other contacts; `with_face_plane_normals` makes them the
    sound hulls' contacts again, and leaves sound hulls as they are."""
    final, _ = pushed_down

    def shifted(c):
        normal = np.asarray(c.face_normal)
        wrong = np.roll(normal, 1, axis=0)
        edge_normal = np.asarray(c.edge_face_normal)
        of_face = np.all(edge_normal[:, :, None] == normal[None, None], axis=-1)  # [E, 2, F]
        edge_normal = np.where(of_face.any(-1)[..., None], wrong[of_face.argmax(-1)], edge_normal)
        return c.replace(face_normal=jnp.asarray(wrong), edge_face_normal=jnp.asarray(edge_normal))

    for fixed, sound in _repaired_contacts_match(
        env, final, shifted, model_bank.with_face_plane_normals, atol=1e-6
    ):
        for c_fixed, c_sound in zip(fixed._impl.mesh_convex, sound._impl.mesh_convex, strict=True):
            np.testing.assert_allclose(c_fixed.face_normal, c_sound.face_normal, atol=1e-5)
            np.testing.assert_allclose(
                c_fixed.edge_face_normal, c_sound.edge_face_normal, atol=1e-5
            )
    clean = env.bank.model(0)
    assert model_bank.with_face_plane_normals(clean) is clean  # sound hulls are left as they are


def _active_by_pair(contact) -> dict:
    """{(geom, geom): (active points, deepest distance)} of a contact set."""
    dist, geom = np.asarray(contact.dist), np.asarray(contact.geom)
    out = {}
    for g, x in zip(map(tuple, geom[dist < 0].tolist()), dist[dist < 0], strict=True):
        count, deepest = out.get(g, (0, 0.0))
        out[g] = (count + 1, min(deepest, float(x)))
    return out


def _assert_same_active_contacts_as_mjx(bank, final, reference_bank=None):
    """batched_collision under `bank`'s models finds, in every env of `final`, the geom pairs
    in contact of mjx.collision (under `reference_bank`'s, default the same), each with as
    many active points and the same deepest distance. (Which points of a face contact are
    kept can differ: where a plug face and a socket face are parallel, the SAT's two face
    axes tie exactly and float rounding picks the reference face.)"""
    ours, theirs = jax.jit(collision.batched_collision), jax.jit(mjx.collision)
    checked = 0
    for b, task in enumerate(task_of(final)):
        d_b = jax.tree.map(lambda x, b=b: x[b], final.pipeline_state)
        got = _active_by_pair(ours(bank.model(task), d_b)._impl.contact)
        want = _active_by_pair(theirs((reference_bank or bank).model(task), d_b)._impl.contact)
        assert got.keys() == want.keys()
        for pair, (count, deepest) in want.items():
            assert got[pair][0] == count
            np.testing.assert_allclose(got[pair][1], deepest, atol=1e-6)
        checked += len(want)
    assert checked > 0


def test_batched_collision_batches_the_mesh_pairs_and_matches_mjx(env, pushed_down, monkeypatch):
    """All plug x socket pairs go through ONE vmapped convex-convex call (not MJX's function per
    mesh pair, which once happened silently because mujoco 4's enums do not equal numpy ints),
    with the same active contacts as mjx.collision's own path."""
    final, _ = pushed_down
    d = final.pipeline_state
    calls = []
    traced = collision._convex_convex
    monkeypatch.setattr(
        collision, "_convex_convex", lambda c1, c2: calls.append(1) or traced(c1, c2)
    )
    d_0 = jax.tree.map(lambda x: x[0], d)
    # A fresh function: jax caches traces of batched_collision itself (the padding test jits it).
    jax.make_jaxpr(lambda m, dd: collision.batched_collision(m, dd))(env.bank.model(0), d_0)
    assert len(calls) == 1
    _assert_same_active_contacts_as_mjx(env.bank, final)


def test_fused_edge_test_gives_mjx_convex_convex_contacts(env):
    """envs.collision._convex_convex (the SAT with its edge x edge axes as fused broadcasts) returns
    what MJX's convex-convex collider does on the env's own plug and socket hulls at 512 random
    poses near contact: the same normals and deepest points everywhere, the same contacts in
    all but near-ties of 1% of the poses; both face and edge contacts occur."""
    from mujoco.mjx._src import collision_convex as mjx_convex
    from mujoco.mjx._src import math as mjx_math

    m = env.bank.model(0)
    hulls = m._impl.mesh_convex
    plug = hulls[m.geom_dataid[env.index.plug_geoms[0]]]
    socket = hulls[m.geom_dataid[env.index.socket_geoms[0]]]
    rng = np.random.default_rng(5)
    n = 512
    quats = rng.normal(size=(2, n, 4))
    mats = jax.vmap(jax.vmap(mjx_math.quat_to_mat))(jnp.asarray(quats / np.linalg.norm(
        quats, axis=-1, keepdims=True), jnp.float32))  # fmt: skip
    reach = float(np.abs(np.asarray(plug.vert)).max() + np.abs(np.asarray(socket.vert)).max())
    offsets = jnp.asarray(rng.normal(size=(n, 3)) * 0.4 * reach, jnp.float32)

    def placed(hull, pos, mat):
        return collision._hull_info(hull, collision.Placed(pos=pos, mat=mat, size=None, row=None))

    def theirs(c1, c2):
        dist, pos, normal = mjx_convex._convex_convex(c1, c2)
        return dist, pos, jax.vmap(mjx_math.make_frame)(normal)

    def run(collider):
        def one(offset, mat1, mat2):
            return collider(placed(plug, offset, mat1), placed(socket, jnp.zeros(3), mat2))

        return jax.jit(jax.vmap(one))(offsets, mats[0], mats[1])

    got, want = run(collision._convex_convex), run(theirs)
    (dist_g, pos_g, frame_g), (dist, pos_w, frame_w) = jax.device_get((got, want))
    np.testing.assert_allclose(frame_g, frame_w, atol=1e-6)
    np.testing.assert_allclose(dist_g.min(1), dist.min(1), atol=1e-6)
    # Contact for contact but for the odd near-tie in which of a clipped face's points fill
    # the manifold's last slots (XLA's optimisation level settles it either way).
    differ = (np.abs(dist_g - dist) > 1e-6).any(1) | (np.abs(pos_g - pos_w) > 1e-6).any((1, 2))
    assert differ.sum() <= 0.01 * len(differ), np.flatnonzero(differ)
    edge = (dist[:, 0] < 0) & np.all(dist[:, 1:] == 1.0, axis=1)  # one deepest point
    face = np.sum(dist < 0, axis=1) >= 2
    assert edge.sum() > 10 and face.sum() > 10


def test_batch_gathered_sat_and_face_gap_give_the_contacts_of_every_pair(
    env, pushed_down, monkeypatch
):
    """Under vmap the SAT runs only on the batch's touching pairs, gathered into
    sat_pairs_per_env slots an env, and the face-axis gap only on the pairs whose bounding
    spheres are near, in gap_pairs_per_env slots; with room for them in one round (4 and 48 an
    env) and in several (0.5 and 0.5 an env) the active contacts equal those of the SAT on every
    kept pair after every pair's face gap."""
    from srsa_jax.tools import pair_count

    final, _ = pushed_down
    d, task = final.pipeline_state, final.info["task_index"]
    kept = scene.exact_mesh_pairs(env.config.physics, env.layout)
    touching, near = (
        int(x.sum())
        for x in jax.jit(jax.vmap(lambda dd, t: pair_count._pair_counts(env, dd, t)))(d, task)
    )
    assert kept < touching <= BATCH * 4 < BATCH * kept  # 1 round at 4 an env, 2+ at 0.5
    assert near > BATCH  # 2+ rounds of the face gap at 0.5 an env
    numeric = collision._numeric_value
    contacts = {}
    for per_env in ((-1.0, -1.0), (4.0, 48.0), (0.5, 0.5)):
        values = dict(zip(("sat_pairs_per_env", "gap_pairs_per_env"), per_env, strict=True))
        monkeypatch.setattr(
            collision, "_numeric_value", lambda m, name, v=values: v.get(name, numeric(m, name))
        )
        collide = jax.jit(
            jax.vmap(lambda t, dd: collision.batched_collision(env.bank.model(t), dd))
        )
        contacts[per_env] = collide(task, d)._impl.contact
    want = contacts[(-1.0, -1.0)]
    active = np.asarray(want.dist) < 0
    assert active.sum() >= 8
    for per_env in ((4.0, 48.0), (0.5, 0.5)):
        got = contacts[per_env]
        np.testing.assert_array_equal(np.asarray(got.dist) < 0, active)
        for env_index in range(BATCH):
            got_points = _contact_points(got, env_index)
            want_points = _contact_points(want, env_index)
            if not len(want_points):
                continue
            apart = np.abs(got_points[:, None] - want_points[None]).max(axis=-1)
            assert apart.min(axis=1).max() <= 1e-6 and apart.min(axis=0).max() <= 1e-6


def _contact_points(contact, env_index: int) -> np.ndarray:
    """(active contacts, 11): geoms, dist, pos and normal of one env's active contacts. An edge
    contact fills its pair's 4 slots with repeats of its 2 points, and which of them repeats
    moves with float rounding, so the tests match points, not slots."""
    fields = (contact.geom, contact.dist[..., None], contact.pos, contact.frame[..., 0, :])
    rows = np.concatenate([np.asarray(f, np.float64)[env_index] for f in fields], axis=-1)
    return rows[np.asarray(contact.dist)[env_index] < 0]


def test_face_axis_broad_phase_keeps_every_active_contact(env, pushed_down):
    """With fewer exact tests than plug x socket pairs (4 of 9 here), the pairs chosen by their
    face-axis gap hold every active contact that mjx.collision finds among all pairs."""
    final, _ = pushed_down
    config = insertion.default_config()
    config.physics.max_mesh_pairs = 4
    config.physics.max_contact_points = 16
    capped = insertion.make_env([EASY_TASK_ID, SMOKE_TASK_IDS[0]], config)
    pairs = len(capped.index.plug_geoms) * len(capped.index.socket_geoms)
    assert pairs > 4
    # mjx.collision ignores the pair cap; the env's model of the same tasks is its reference.
    _assert_same_active_contacts_as_mjx(capped.bank, final, reference_bank=env.bank)


def test_pair_count_finds_the_pairs_in_contact(env, pushed_down):
    """srsa_jax.tools.pair_count: every pair with an active plug-socket contact is within its margin
    along the face axes, and far pieces are not. The contacts are mjx.collision's at the
    state's positions (the state's own contacts are of its last substep's start)."""
    from srsa_jax.tools import pair_count

    final, _ = pushed_down
    within, spheres = jax.jit(jax.vmap(lambda d, t: pair_count._pair_counts(env, d, t)))(
        final.pipeline_state, final.info["task_index"]
    )
    within, spheres = np.asarray(within), np.asarray(spheres)
    plug, socket = set(env.index.plug_geoms), set(env.index.socket_geoms)
    collide = jax.jit(mjx.collision)
    found = 0
    for b, task in enumerate(task_of(final)):
        d_b = jax.tree.map(lambda x, b=b: x[b], final.pipeline_state)
        c = collide(env.bank.model(task), d_b)._impl.contact
        active = np.asarray(c.dist) < np.asarray(c.includemargin)
        pairs_in_contact = {
            tuple(sorted(g))
            for g in np.asarray(c.geom)[active].tolist()
            if (g[0] in plug and g[1] in socket) or (g[1] in plug and g[0] in socket)
        }
        assert within[b] >= len(pairs_in_contact)
        found += len(pairs_in_contact)
    assert found > 0
    assert (within < len(env.index.plug_geoms) * len(env.index.socket_geoms)).all()
    assert within.sum() < spheres.sum()


def test_put_model_gives_mjx_put_models_leaves(env):
    """model_bank.put_model converts the convex mesh data on the host: every leaf, mesh data
    included, equals mjx.put_model's in shape, dtype and value, and MJX's module is restored."""
    from mujoco.mjx._src import mesh as mjx_mesh

    for mj_model in env.mj_models:
        ours, theirs = model_bank.put_model(mj_model), mjx.put_model(mj_model)
        assert len(ours._impl.mesh_convex) == mj_model.nmesh > 0
        mine, their = jax.tree.leaves(ours), jax.tree.leaves(theirs)
        assert jax.tree.structure(ours) == jax.tree.structure(theirs)
        for a, b in zip(mine, their, strict=True):
            assert isinstance(a, jax.Array) == isinstance(b, jax.Array)
            assert np.shape(a) == np.shape(b) and np.asarray(a).dtype == np.asarray(b).dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert mjx_mesh.jp is jnp
