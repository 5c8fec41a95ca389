"""InsertionEnv on CPU: reset, observations, success, rewards, resets and the constraint solver
on the env of tests/env_world.py (two tasks side by side, one compiled brax-wrapped step)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from env_world import BATCH, SEED, plug_socket_mask, rollout, task_of
from mujoco import mjx
from mujoco.mjx._src import solver as _mjx_solver

from envs import collision, insertion, pose, scripted, solver, substep
from srsa_jax.tools import diagnose


def test_batch_holds_both_tasks(env, start):
    assert set(task_of(start).tolist()) == {0, 1}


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
    for b, k in enumerate(task_of(start)):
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
    depth = np.array([env.tasks[k].insertion_depth for k in task_of(start)])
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
    return rollout(wrapped, start, policy, steps)


@pytest.fixture(scope="module")
def zero_run(wrapped, start):
    zero = jnp.zeros((BATCH, 6))
    return rollout(wrapped, start, lambda s, i: zero, 64)


def test_scripted_insertion_succeeds_and_success_flips_only_at_insertion(env, scripted_run, start):
    _, rec = scripted_run
    assert rec["finite"].all()
    easy = task_of(start) == 0
    assert easy.sum() >= 3
    assert rec["success"][-1][easy].all(), rec["height"][-1]
    assert rec["success"][-1].mean() >= 0.9
    depth = np.array([env.tasks[k].insertion_depth for k in task_of(start)])
    tol = np.minimum(0.1 * depth, 0.002)
    flips = rec["success"][1:] > rec["success"][:-1]
    first = rec["success"][0] > 0
    assert not first.any()  # starts above the socket: not a success
    t, b = np.nonzero(flips)
    assert np.all(rec["height"][t + 1, b] < tol[b])
    assert np.all(
        rec["lateral"][t + 1, b]
        < 0.002 + np.array([env.tasks[k].clearance for k in task_of(start)])[b]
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
    depth = np.array([env.tasks[k].insertion_depth for k in task_of(start)])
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
    clearance = np.array([env.tasks[k].clearance for k in task_of(final)])
    off = np.asarray(final.metrics["plug_lateral_error"]) >= clearance + 0.002
    c = final.pipeline_state._impl.contact
    active = np.asarray(c.dist) < np.asarray(c.includemargin)
    touching = (plug_socket_mask(env, final) & active).any(1)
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

    final, rec = rollout(wrapped, start, policy, 200)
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


def test_reset_and_step_run_every_matrix_product_in_full_float32(env):
    """A GPU runs default-precision float32 matmuls in TF32; the physics must not."""
    keys, tasks = jax.random.split(jax.random.PRNGKey(0), 2), jnp.zeros(2, jnp.int32)
    state = jax.eval_shape(jax.vmap(env.reset_task), keys, tasks)
    action = jax.ShapeDtypeStruct((2, env.action_size), jnp.float32)
    for program in (
        jax.jit(jax.vmap(env.reset_task)).lower(keys, tasks),
        jax.jit(jax.vmap(env.step)).lower(state, action),
    ):
        dots = [line for line in program.as_text().splitlines() if "dot_general" in line]
        assert dots
        assert all("precision = [HIGHEST, HIGHEST]" in line for line in dots)


def test_multi_task_uses_each_tasks_data(env, start):
    goal_z = np.asarray(start.obs["state"][:, 16]) - np.asarray(start.info["socket_pos"][:, 2])
    want = np.array([env.tasks[k].grasp_pose[2] for k in task_of(start)])
    np.testing.assert_allclose(goal_z, want, atol=1e-6)
    assert len(set(np.round(want, 6))) == 2
    assert env.bank.varying  # some model arrays differ between the two tasks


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
