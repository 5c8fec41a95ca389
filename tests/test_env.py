"""InsertionEnv on CPU: one multi-task env, one compiled (brax-wrapped) step shared by every test.

The env holds EASY_TASK_ID (1 plug piece, 9 socket pieces) and SMOKE_TASK_IDS[0] (a square,
1 x 5 pieces, so its spare socket slots are parked), side by side in one batch.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from mujoco import mjx
from mujoco.mjx._src import solver as _mjx_solver

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import collision, insertion, model_bank, pose, scene, scripted, solver, substep
from srsa_jax.tasks import EASY_TASK_ID, SMOKE_TASK_IDS
from srsa_jax.tools import diagnose

BATCH = 8
SEED = 3


@pytest.fixture(scope="module")
def env():
    config = insertion.default_config()
    config.done_at_time_limit = False  # brax's EpisodeWrapper owns done and truncation here
    return insertion.make_env([EASY_TASK_ID, SMOKE_TASK_IDS[0]], config)


@pytest.fixture(scope="module")
def wrapped(env):
    """brax's training wrappers (episode, vmap, auto-reset) around the env, jitted once."""
    w = brax_training.wrap(env, episode_length=env.config.episode_length)
    return w, jax.jit(w.reset), jax.jit(w.step)


@pytest.fixture(scope="module")
def start(wrapped):
    _, reset, _ = wrapped
    return reset(jax.random.split(jax.random.PRNGKey(SEED), BATCH))


def _rollout(wrapped, state, policy, steps):
    """Python loop over the jitted step; returns the final state and per-step records."""
    _, _, step = wrapped
    records = []
    for i in range(steps):
        state = step(state, policy(state, i))
        d = state.pipeline_state
        plug_socket = _plug_socket_mask(state)
        dist = np.where(plug_socket, np.asarray(d._impl.contact.dist), np.inf)
        records.append(
            dict(
                success=np.asarray(state.metrics["success"]),
                height=np.asarray(state.metrics["plug_height"]),
                lateral=np.asarray(state.metrics["plug_lateral_error"]),
                min_dist=dist.min(axis=1),
                finite=np.isfinite(np.asarray(d.qpos)).all(axis=1)
                & np.isfinite(np.asarray(state.reward))
                & np.isfinite(np.asarray(state.obs["privileged_state"])).all(axis=1),
                done=np.asarray(state.done),
                truncation=np.asarray(state.info["truncation"]),
                spin=np.asarray(_ENV[0].plug_spin(d)),
                active=np.asarray(jax.vmap(collision.active_contacts)(d)),
            )
        )
    stacked = {k: np.stack([r[k] for r in records]) for k in records[0]}
    return state, stacked


def _plug_socket_mask(state):
    """(B, ncon) True where a contact is between a plug piece and a socket piece."""
    env = _ENV[0]
    geom = np.asarray(state.pipeline_state._impl.contact.geom)
    plug, sock = list(env.index.plug_geoms), list(env.index.socket_geoms)
    a, b = geom[..., 0], geom[..., 1]
    return (np.isin(a, plug) & np.isin(b, sock)) | (np.isin(b, plug) & np.isin(a, sock))


_ENV = []


@pytest.fixture(scope="module", autouse=True)
def _remember_env(env):
    _ENV.append(env)
    yield
    _ENV.clear()


def _task(env, state):
    return np.asarray(state.info["task_index"])


def test_batch_holds_both_tasks(env, start):
    assert set(_task(env, start).tolist()) == {0, 1}


def test_observation_shapes_and_values(env, start):
    assert env.observation_size == {"state": (28,), "privileged_state": (44,)}
    assert env.action_size == 6
    obs = {k: np.asarray(v) for k, v in start.obs.items()}
    assert obs["state"].shape == (BATCH, 28) and obs["privileged_state"].shape == (BATCH, 44)
    d = start.pipeline_state
    site = env.index.robot.fingertip_site
    tip_pos = np.asarray(d.site_xpos[:, site])
    tip_quat = np.asarray(d.xquat[:, env.index.robot.hand_body])
    # the downward fingertip's sign is chosen on x (w ~ 0 would flip between nearby poses)
    tip_quat = np.where(tip_quat[:, 1:2] < 0, -tip_quat, tip_quat)
    np.testing.assert_allclose(obs["state"][:, :7], np.asarray(d.qpos[:, :7]), atol=1e-6)
    np.testing.assert_allclose(obs["state"][:, 7:10], tip_pos, atol=1e-6)
    np.testing.assert_allclose(obs["state"][:, 10:14], tip_quat, atol=1e-6)
    # Goal fingertip pose = socket pose x grasp pose (plug assembled pose is the identity).
    for b, k in enumerate(_task(env, start)):
        task = env.tasks[k]
        goal = np.asarray(start.info["socket_pos"][b]) + _rotate(
            np.asarray(start.info["socket_quat"][b]), task.grasp_pose[:3]
        )
        np.testing.assert_allclose(obs["state"][b, 14:17], goal, atol=1e-6)
    np.testing.assert_allclose(obs["state"][:, 21:24], tip_pos - obs["state"][:, 14:17], atol=1e-6)
    priv = obs["privileged_state"]
    np.testing.assert_allclose(priv[:, 14:21], obs["state"][:, 7:14], atol=1e-6)
    np.testing.assert_allclose(
        priv[:, 34:37], np.asarray(d.xpos[:, env.index.plug_body]), atol=1e-6
    )
    np.testing.assert_allclose(priv[:, 41:44], -obs["state"][:, 21:24], atol=1e-6)


def _rotate(q, v):
    w, u = q[0], q[1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def test_reset_distribution(env, start):
    cfg = env.config.reset
    sock = np.asarray(start.info["socket_pos"])
    assert np.all((sock[:, 0] >= cfg.socket_x[0]) & (sock[:, 0] <= cfg.socket_x[1]))
    assert np.all((sock[:, 1] >= cfg.socket_y[0]) & (sock[:, 1] <= cfg.socket_y[1]))
    assert np.all(sock[:, 2] == 0.0)  # no piece of these assemblies reaches below the table
    depth = np.array([env.tasks[k].insertion_depth for k in _task(env, start)])
    height = np.asarray(start.metrics["plug_height"])
    lateral = np.asarray(start.metrics["plug_lateral_error"])
    assert np.all(height >= depth - 1e-3) and np.all(height <= depth + 0.02 + 1e-3)
    assert np.all(lateral <= np.sqrt(2) * cfg.lateral_noise + 1e-3)
    # IK put the fingertip where the grasp wants it: the plug is at its sampled pose, upright.
    plug_quat = np.asarray(start.pipeline_state.xquat[:, env.index.plug_body])
    assert np.all(np.abs(plug_quat[:, 0]) > 0.999)
    assert np.all(np.asarray(start.metrics["success"]) == 0.0)


def test_determinism(wrapped, start):
    _, reset, step = wrapped
    again = reset(jax.random.split(jax.random.PRNGKey(SEED), BATCH))
    np.testing.assert_array_equal(np.asarray(again.obs["state"]), np.asarray(start.obs["state"]))
    action = jnp.tile(jnp.array([0.3, -0.2, -0.5, 0.1, 0.0, -0.2]), (BATCH, 1))
    a, b = step(start, action), step(again, action)
    np.testing.assert_array_equal(
        np.asarray(a.obs["privileged_state"]), np.asarray(b.obs["privileged_state"])
    )
    other = reset(jax.random.split(jax.random.PRNGKey(SEED + 1), BATCH))
    assert not np.allclose(np.asarray(other.obs["state"]), np.asarray(start.obs["state"]))


@pytest.fixture(scope="module")
def scripted_run(env, wrapped, start):
    def policy(state, _):
        return scripted.scripted_insertion_action(env, state)

    steps = env.config.episode_length - 1  # stop before brax's auto-reset
    return _rollout(wrapped, start, policy, steps)


@pytest.fixture(scope="module")
def zero_run(wrapped, start):
    zero = jnp.zeros((BATCH, 6))
    return _rollout(wrapped, start, lambda s, i: zero, 64)


def test_scripted_insertion_succeeds_and_success_flips_only_at_insertion(env, scripted_run, start):
    _, rec = scripted_run
    assert rec["finite"].all()
    easy = _task(env, start) == 0
    assert easy.sum() >= 3
    assert rec["success"][-1][easy].all(), rec["height"][-1]
    assert rec["success"][-1].mean() >= 0.9
    depth = np.array([env.tasks[k].insertion_depth for k in _task(env, start)])
    tol = np.minimum(0.1 * depth, 0.002)
    flips = rec["success"][1:] > rec["success"][:-1]
    first = rec["success"][0] > 0
    assert not first.any()  # starts above the socket: not a success
    t, b = np.nonzero(flips)
    assert np.all(rec["height"][t + 1, b] < tol[b])
    assert np.all(
        rec["lateral"][t + 1, b]
        < 0.002 + np.array([env.tasks[k].clearance for k in _task(env, start)])[b]
    )
    # While the plug is still above the socket entry, no success.
    above = rec["height"] > depth[None]
    assert not rec["success"][above].any()
    # Contacts during insertion do not penetrate more than 1 mm.
    assert rec["min_dist"].min() > -1e-3


def test_success_holds_only_within_its_tolerances_above_and_below_the_goal(env, start):
    """The plug's body moved to offsets from its assembled pose (socket frame), the env's own
    success test on each: in within the depth, sink and lateral tolerances, out beyond them
    (a plug far below the goal went through the socket, not in)."""
    d, info = start.pipeline_state, start.info
    td = jax.tree.map(lambda x: x[info["task_index"]], env.task_data)
    tol = insertion.success_tolerances(env.config.success, td.insertion_depth, td.clearance)
    zero, half_mm = jnp.zeros(BATCH), jnp.full(BATCH, 5e-4)
    offsets = {
        "at the goal": ((zero, zero, zero), True),
        "just above": ((zero, zero, tol.depth - half_mm), True),
        "too high": ((zero, zero, tol.depth + half_mm), False),
        "just below": ((zero, zero, -tol.sink + half_mm), True),
        "through the socket": ((zero, zero, -tol.sink - half_mm), False),
        "just off the axis": ((tol.lateral - half_mm, zero, zero), True),
        "too far off": ((zero, tol.lateral + half_mm, zero), False),
    }
    body = env.index.plug_body
    for name, (offset, inside) in offsets.items():
        rel = jnp.stack(offset, axis=-1)
        world = info["socket_pos"] + jax.vmap(pose.quat_rotate)(info["socket_quat"], rel)
        moved = d.replace(
            xpos=d.xpos.at[:, body].set(world), xquat=d.xquat.at[:, body].set(info["socket_quat"])
        )
        success, _, extras = jax.vmap(env._evaluate)(moved, info, td)
        np.testing.assert_allclose(extras["plug_height"], rel[:, 2], atol=1e-6)
        assert (np.asarray(success) == float(inside)).all(), name


def test_zero_action_does_not_succeed(env, zero_run, start):
    _, rec = zero_run
    assert rec["finite"].all()
    assert not rec["success"].any()
    depth = np.array([env.tasks[k].insertion_depth for k in _task(env, start)])
    assert np.all(rec["height"][-1] > 0.5 * depth)


def test_diagnosis_names_scripted_insertions_inserted_and_held_plugs_by_where_they_are(
    env, scripted_run, zero_run
):
    final, rec = scripted_run
    rows = diagnose.diagnose(env, final, scripted.EpisodeTrace(rec["spin"], rec["active"]))
    inserted = np.asarray(final.metrics["success"]) > 0
    assert [r.outcome == "inserted" for r in rows] == inserted.tolist()
    for r, peak in zip(rows, rec["active"].max(0), strict=True):
        assert r.slip_mm < 1.0  # still held at the grasp pose (the weld)
        assert r.contacts["plug-table"][0] == 0
        assert 0 <= r.peak_angular_step < len(rec["spin"])
        assert r.peak_active_contacts == peak
    # The zero action holds the plug where it started, upright, at or above the hole's mouth
    # (the start height), so on the rim where it touches the socket; the start's lateral noise
    # (up to 1 cm) puts most off the socket's axis.
    final, rec = zero_run
    rows = diagnose.diagnose(env, final, scripted.EpisodeTrace(rec["spin"], rec["active"]))
    clearance = np.array([env.tasks[k].clearance for k in _task(env, final)])
    off = np.asarray(final.metrics["plug_lateral_error"]) >= clearance + 0.002
    c = final.pipeline_state._impl.contact
    active = np.asarray(c.dist) < np.asarray(c.includemargin)
    touching = (_plug_socket_mask(final) & active).any(1)
    expected = [
        "on the rim" if t else ("off axis" if o else "hovering")
        for o, t in zip(off, touching, strict=True)
    ]
    assert [r.outcome for r in rows] == expected
    heights = 1000 * np.asarray(final.metrics["plug_height"])
    np.testing.assert_allclose([r.height_mm for r in rows], heights, atol=1e-2)
    assert max(r.tilt_deg for r in rows) < 1.0


def test_random_actions_no_nan_or_penetration_and_brax_auto_reset(env, wrapped, start):
    keys = jax.random.split(jax.random.PRNGKey(7), 200)

    def policy(state, i):
        return jax.random.uniform(keys[i], (BATCH, 6), minval=-1.0, maxval=1.0)

    final, rec = _rollout(wrapped, start, policy, 200)
    assert rec["finite"].all()
    assert rec["min_dist"].min() > -1e-3, rec["min_dist"].min()
    # Time limit: done and truncation exactly at step 128 (brax EpisodeWrapper and the env agree).
    n = env.config.episode_length
    assert rec["done"][n - 1].all() and rec["truncation"][n - 1].all()
    assert not rec["done"][: n - 1].any() and not rec["done"][n:].any()
    # brax's AutoResetWrapper brought every env back to its cached first state, and the env's
    # own counters restarted with it.
    assert np.all(np.asarray(final.info["step"]) == 200 - n)


def test_dense_reward_is_the_sum_of_its_scaled_terms(env, wrapped, start):
    _, _, step = wrapped
    s = step(start, jnp.zeros((BATCH, 6)))
    terms = ["keypoint_baseline", "keypoint_coarse", "keypoint_fine", "surface", "success"]
    total = sum(np.asarray(s.metrics[k]) for k in terms)
    np.testing.assert_allclose(np.asarray(s.reward), total, rtol=1e-5)
    assert np.all(np.asarray(s.metrics["keypoint_fine"]) > 0)


def test_multi_task_uses_each_tasks_data(env, start):
    goal_z = np.asarray(start.obs["state"][:, 16]) - np.asarray(start.info["socket_pos"][:, 2])
    want = np.array([env.tasks[k].grasp_pose[2] for k in _task(env, start)])
    np.testing.assert_allclose(goal_z, want, atol=1e-6)
    assert len(set(np.round(want, 6))) == 2
    assert env.bank.varying  # some model arrays differ between the two tasks


@pytest.fixture(scope="module")
def pushed_down(wrapped, start):
    """(final state, records) of 30 random actions pushing down, so the plugs meet their
    sockets; the collision tests compare contacts on its final state."""
    keys = jax.random.split(jax.random.PRNGKey(11), 30)

    def down(state, i):
        a = jax.random.uniform(keys[i], (BATCH, 6), minval=-1.0, maxval=1.0)
        return a.at[:, 2].set(-1.0)

    return _rollout(wrapped, start, down, 30)


@pytest.fixture(scope="module")
def pre_solve(env, pushed_down):
    """(task index, data) of the pushed-down states, taken to just before the constraint solve."""
    final, _ = pushed_down

    def stages(i, d):
        return substep.pre_solve(env.bank.model(i), d)

    index = final.info["task_index"]
    return index, jax.jit(jax.vmap(stages))(index, final.pipeline_state)


def test_exact_newton_solve_matches_mjx_solve_on_contact_states(env, pre_solve):
    index, data = pre_solve
    active = np.asarray(jax.vmap(collision.active_contacts)(data))
    assert (active > 0).sum() >= 2, active  # the comparison covers contact rows

    def solves(i, d):
        m = env.bank.model(i)
        exact = solver.exact_newton_solve(m, d)
        zoom_loop = solver.newton_solve(m, d, _mjx_solver._linesearch)
        return mjx.solve(m, d).qacc, exact.qacc, zoom_loop.qacc, exact._impl.solver_niter

    want, got, zoom_loop, niter = (np.asarray(x) for x in jax.jit(jax.vmap(solves))(index, data))
    assert np.all(np.isfinite(got))
    scale = np.abs(want).max(axis=1, keepdims=True)
    assert np.all(np.abs(got - want) <= 1e-3 * scale + 1e-4), np.abs(got - want).max()
    # With MJX's own line search the loop is mjx.solve's; the count is recorded per env.
    np.testing.assert_allclose(zoom_loop, want, rtol=1e-5, atol=1e-5 * scale.max())
    assert niter.shape == (len(index),) and np.all((niter >= 1) & (niter <= 8)), niter
    # Not trivially equal to the unconstrained accelerations: the contacts push.
    assert np.abs(want - np.asarray(data.qacc_smooth)).max() > 1e-2


def test_compacted_newton_solve_gives_each_env_the_plain_solve(env, pre_solve):
    """physics.compact_after: all envs up to 2 iterations, the rest in sub-batches of two envs
    (fraction 2/8), so several rounds of gather, solve and write-back run. Each env makes the
    same iterations; float rounding of the batched ops may move a tolerance test by one."""
    index, data = pre_solve
    rows = 2

    def solves(i, d):
        m = env.bank.model(i)
        plain = solver.newton_solve(m, d)
        compact = solver.newton_solve(m, d, compact_after=2, compact_fraction=rows / BATCH)
        zoom = solver.newton_solve(m, d, _mjx_solver._linesearch, 2, rows / BATCH)
        return plain, compact, mjx.solve(m, d).qacc, zoom.qacc

    plain, compact, want_zoom, zoom = jax.jit(jax.vmap(solves))(index, data)
    niter = np.asarray(plain._impl.solver_niter)
    assert (niter > 2).sum() > rows, niter  # more unfinished envs than one sub-batch holds
    assert np.abs(np.asarray(compact._impl.solver_niter) - niter).max() <= 1
    scale = np.abs(np.asarray(plain.qacc)).max()
    for name in ("qacc", "qfrc_constraint"):
        got, want = getattr(compact, name), getattr(plain, name)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * scale, err_msg=name)
    np.testing.assert_allclose(zoom, want_zoom, rtol=1e-4, atol=1e-4 * scale)


def test_exact_line_search_finds_the_minimum_of_the_cost_along_the_step(env, pre_solve):
    """Against MJX's own cost (Context.create) on a grid of steps along the first Newton step."""
    index, data = pre_solve
    alphas = np.linspace(0.0, 2.0, 401)

    def costs(i, d):
        m = env.bank.model(i)
        d = d.replace(qacc=d.qacc_smooth)
        ctx = _mjx_solver.Context.create(m, d)
        moved = solver.exact_line_search(m, d, ctx)
        alpha = jnp.dot(moved.qacc - d.qacc, ctx.search) / jnp.dot(ctx.search, ctx.search)

        def cost(a):
            return _mjx_solver.Context.create(m, d.replace(qacc=d.qacc + a * ctx.search)).cost

        return alpha, cost(alpha), jax.vmap(cost)(jnp.asarray(alphas, jnp.float32))

    alpha, best, grid = (np.asarray(x) for x in jax.jit(jax.vmap(costs))(index, data))
    assert np.all(alpha >= 0)
    spread = grid.max(axis=1) - grid.min(axis=1)
    assert np.all(best <= grid.min(axis=1) + 1e-4 * spread + 1e-6), (best, grid.min(axis=1))
    # A real search: the step is not the trivial one and the grid's minimum is not at 0.
    assert np.all(grid[:, 0] - grid.min(axis=1) > 1e-3 * spread)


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
    for b, task in enumerate(_task(env, final)):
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
    for b, task in enumerate(_task(env, final)):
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
    for b, task in enumerate(_task(None, final)):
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
    for b, task in enumerate(_task(env, final)):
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
