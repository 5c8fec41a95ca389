"""Scripted disassembly: the waypoint maths by hand, then one small collection on the easy task
(one compile for the module) checked for shapes, action range, clearing the socket, the saved
file and resuming."""

import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import srsa_jax  # noqa: F401  (XLA CPU flag first)
from envs import disassembly as dis
from envs import pose
from envs.insertion import default_config as env_default_config
from srsa_jax.tasks import EASY_TASK_ID, get_task

# One env compile (reset + step scan): 659 s on 2 busy cores (load 16), so `-m slow`.
SLOW = pytest.mark.slow
TRAJECTORIES = 8
STEPS = 64


def _cfg(steps=128, lift_steps=64):
    cfg = dis.default_config()
    cfg.steps, cfg.lift_steps = steps, lift_steps
    return cfg


def test_lift_distance_is_three_depths_or_depth_plus_two_cm():
    cfg = _cfg()
    assert float(dis.lift_distance(jnp.float32(0.015), cfg)) == pytest.approx(0.045)
    assert float(dis.lift_distance(jnp.float32(0.005), cfg)) == pytest.approx(0.025)


def _plan():
    start_quat = jnp.array([0.0, 1.0, 0.0, 0.0])  # fingertip pointing down
    return dis.DisassemblyPlan(
        start_pos=jnp.array([0.5, 0.0, 0.05]),
        start_quat=start_quat,
        lifted_pos=jnp.array([0.5, 0.0, 0.095]),
        goal_pos=jnp.array([0.53, -0.02, 0.16]),
        goal_quat=pose.quat_mul(
            pose.quat_from_axis_angle(jnp.array([0.1, 0.0, -0.05])), start_quat
        ),
    )


def test_waypoints_reach_the_lifted_pose_then_the_goal():
    cfg = _cfg()
    plan = _plan()
    pos, quat = dis.waypoint(plan, jnp.float32(-1.0), cfg)  # the instant before step 0
    np.testing.assert_allclose(pos, plan.start_pos, atol=1e-7)
    np.testing.assert_allclose(quat, plan.start_quat, atol=1e-7)
    # The lift ends moving at 0.8 * 64 steps; the orientation is held during it.
    pos, quat = dis.waypoint(plan, jnp.float32(63.0), cfg)
    np.testing.assert_allclose(pos, plan.lifted_pos, atol=1e-7)
    np.testing.assert_allclose(quat, plan.start_quat, atol=1e-7)
    # Half way through the lift's motion the smoothstep is at one half.
    pos, _ = dis.waypoint(plan, jnp.float32(0.4 * 64 - 1.0), cfg)
    np.testing.assert_allclose(pos, 0.5 * (plan.start_pos + plan.lifted_pos), atol=1e-6)
    pos, quat = dis.waypoint(plan, jnp.float32(127.0), cfg)
    np.testing.assert_allclose(pos, plan.goal_pos, atol=1e-6)
    assert abs(float(jnp.dot(quat, plan.goal_quat))) == pytest.approx(1.0, abs=1e-6)


def test_action_is_the_scaled_error_clipped_as_a_whole():
    cfg = _cfg()
    env_cfg = env_default_config()
    plan = _plan()
    target, target_quat = dis.waypoint(plan, jnp.float32(3.0), cfg)
    # At the waypoint: no action.
    a = dis.disassembly_action(env_cfg, target, target_quat, plan, jnp.float32(3.0), cfg)
    np.testing.assert_allclose(a, np.zeros(6), atol=1e-5)
    # 1 mm below it: +0.2 in z (0.001 / 0.005).
    below = target - jnp.array([0.0, 0.0, 0.001])
    a = dis.disassembly_action(env_cfg, below, target_quat, plan, jnp.float32(3.0), cfg)
    np.testing.assert_allclose(a, [0, 0, 0.2, 0, 0, 0], atol=1e-4)
    # 20 mm off in x and 10 mm in y: scaled to (1, 0.5), direction kept.
    off = target - jnp.array([0.02, 0.01, 0.0])
    a = dis.disassembly_action(env_cfg, off, target_quat, plan, jnp.float32(3.0), cfg)
    np.testing.assert_allclose(a[:3], [1.0, 0.5, 0.0], atol=1e-4)


def test_random_goals_stay_in_their_ranges():
    cfg = _cfg()
    start_quat = jnp.array([0.0, 1.0, 0.0, 0.0])
    plans = jax.vmap(lambda k: dis.sample_plan(k, jnp.zeros(3), start_quat, 0.015, cfg))(
        jax.random.split(jax.random.PRNGKey(0), 256)
    )
    np.testing.assert_allclose(plans.lifted_pos, np.tile([0, 0, 0.045], (256, 1)), atol=1e-7)
    offset = np.asarray(plans.goal_pos - plans.lifted_pos - jnp.array([0.0, 0.0, 0.05]))
    assert np.all(np.abs(offset) <= 0.05 + 1e-7) and np.abs(offset).max() > 0.04
    turn = np.asarray(
        jax.vmap(lambda q: pose.quat_to_axis_angle(pose.quat_mul(q, pose.quat_conj(start_quat))))(
            plans.goal_quat
        )
    )
    assert np.all(np.abs(turn) <= math.radians(10.0) + 1e-5)
    assert np.abs(turn).max() > math.radians(8.0)


def test_a_task_progress_line_names_the_task_its_yield_and_time_left():
    report = dis.TaskProgress("t", 3, 117, 100, 160, 21.4, 2403.0, False)
    assert report.line() == "[3/117] t: kept 100 of 160 (62%) in 0:00:21; ~0:40:03 left"
    assert "left" not in dis.TaskProgress("t", 1, 1, 0, 0, 0.0, None, False).line()


def _scripted_rollout(heights: dict[int, np.ndarray], steps: int):
    """A stand-in for make_rollout: task index -> the final plug heights its paths reach, one
    per env in order (depth 0.01 m: above 0.011 clears); path k's actions are all k."""

    def rollout(keys, task_indices):
        idx = np.asarray(task_indices)
        b = len(idx)
        slot = np.zeros(b, int)
        for task in np.unique(idx):
            slot[idx == task] = np.arange(np.sum(idx == task))
        height = np.array(  # a padded call repeats a task: its extra envs repeat its paths
            [heights[int(t)][s % len(heights[int(t)])] for t, s in zip(idx, slot, strict=True)],
            np.float32,
        )
        z = lambda *shape: np.zeros((b, steps, *shape), np.float32)  # noqa: E731
        action = np.broadcast_to(height[:, None, None], (b, steps, 6)).astype(np.float32)
        traj = dis.Trajectory(z(3), z(4), z(7), action, z(7))
        cleared = height > 0.011
        true = np.ones(b, bool)
        outcome = dis.Outcome(cleared, cleared, true, true, cleared, height, np.zeros((b, 7)))
        return traj, outcome

    return rollout


class _FakeEnv:
    def __init__(self, task_ids):
        self.task_ids = list(task_ids)
        self.task_data = type("TaskData", (), {"insertion_depth": np.full(len(task_ids), 0.01)})
        self.dt = 1 / 60


def test_collection_stops_when_enough_clear_and_fills_a_stuck_task_with_its_highest_paths(
    tmp_path, monkeypatch
):
    n, steps = 4, 8
    per_task = dis.envs_per_task(n, dis.default_config())  # 6 envs a round
    cleared_all = np.full(per_task, 0.02)
    stuck = np.linspace(0.001, 0.009, per_task)  # never above 0.011; the last ends highest
    monkeypatch.setattr(
        dis, "make_rollout", lambda env, cfg: _scripted_rollout({0: cleared_all, 1: stuck}, steps)
    )
    reports = []
    cfg = dis.default_config()
    cfg.tasks_per_call = 2
    paths = dis.collect_disassembly(
        ["easy", "stuck"], tmp_path, num_trajectories=n, steps=steps, config=cfg,
        progress=reports.append, env=_FakeEnv(["easy", "stuck"]),
    )  # fmt: skip
    easy = json.loads((tmp_path / "easy.json").read_text())
    assert easy["attempted"] == per_task and easy["uncleared"] == 0  # one round was enough
    summary = json.loads((tmp_path / "stuck.json").read_text())
    assert summary["attempted"] == per_task * cfg.max_rounds and summary["cleared"] == 0
    assert summary["uncleared"] == n and summary["trajectories"] == n
    kept_heights = dis.load_disassembly(paths["stuck"])["action"][:, 0, 0]
    every_round = np.tile(stuck, cfg.max_rounds)  # the stand-in repeats its paths each round
    np.testing.assert_allclose(sorted(kept_heights), sorted(every_round)[-n:], rtol=1e-6)
    assert "4 of them uncleared" in reports[-1].line() and "uncleared" not in reports[0].line()


# ----------------------------------------------------------------------------- one collection


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    out = tmp_path_factory.mktemp("disassembly")
    reports = []
    t0 = time.perf_counter()
    paths = dis.collect_disassembly(
        [EASY_TASK_ID], out, num_trajectories=TRAJECTORIES, steps=STEPS, seed=0,
        progress=reports.append,
    )  # fmt: skip
    seconds = time.perf_counter() - t0
    summary = json.loads((out / f"{EASY_TASK_ID}.json").read_text())
    return {"out": out, "paths": paths, "reports": reports, "seconds": seconds, "summary": summary}


@SLOW
def test_most_trajectories_clear_the_socket(collected):
    s = collected["summary"]
    assert s["attempted"] >= TRAJECTORIES
    assert s["success_fraction"] >= 0.75, s
    assert s["trajectories"] == TRAJECTORIES and s["complete"]


@SLOW
def test_saved_arrays_have_the_documented_shapes_and_ranges(collected):
    data = dis.load_disassembly(collected["paths"][EASY_TASK_ID])
    n, t = TRAJECTORIES, STEPS
    expected = {
        "fingertip_pos": (n, t, 3),
        "fingertip_quat": (n, t, 4),
        "joint_pos": (n, t, 7),
        "action": (n, t, 6),
        "plug_pose": (n, t, 7),
        "socket_pose": (n, 7),
    }
    assert {k: v.shape for k, v in data.items()} == expected
    assert all(v.dtype == np.float32 for v in data.values())
    assert np.all(np.isfinite(data["action"]))
    assert np.all(np.abs(data["action"]) <= 1.0)
    np.testing.assert_allclose(np.linalg.norm(data["fingertip_quat"], axis=-1), 1.0, atol=1e-4)
    assert np.all(data["fingertip_quat"][..., 0] >= 0.0)
    # The lift commands up: the mean z action over the lift's motion is clearly positive.
    assert data["action"][:, : STEPS // 2, 2].mean() > 0.1


@SLOW
def test_paths_start_assembled_and_lift_the_plug_out(collected):
    task = get_task(EASY_TASK_ID)
    data = dis.load_disassembly(collected["paths"][EASY_TASK_ID])
    socket = data["socket_pose"]
    plug = data["plug_pose"]
    # Step 0: the plug at its assembled pose (= the socket's pose) to within a millimetre.
    np.testing.assert_allclose(plug[:, 0, :3], socket[:, :3], atol=1e-3)
    # Fingertip at the grasp pose of the assembled plug.
    grasp = np.asarray(pose.pose_mul(socket[:, :3], socket[:, 3:], task.grasp_pose[:3],
                                    task.grasp_pose[3:])[0])  # fmt: skip
    np.testing.assert_allclose(data["fingertip_pos"][:, 0], grasp, atol=3e-3)
    # By the end of the lift (step STEPS // 2) the plug rose more than its insertion depth.
    rise = plug[:, STEPS // 2 - 1, 2] - plug[:, 0, 2]
    assert np.all(rise > task.insertion_depth), rise
    # The plug travels with the fingertip to the random pose (held).
    slip = (plug[:, -1, :3] - data["fingertip_pos"][:, -1]) - (
        plug[:, 0, :3] - data["fingertip_pos"][:, 0]
    )
    assert np.abs(slip).max() < 0.01
    # Random final poses differ between trajectories.
    assert np.std(data["fingertip_pos"][:, -1, 0] - socket[:, 0]) > 0.005


@SLOW
def test_the_features_loader_reads_the_saved_file(collected):
    from srsa_jax.features.data import load_trajectory_file

    arrays = load_trajectory_file(collected["paths"][EASY_TASK_ID])
    assert arrays["fingertip_pos"].shape == (TRAJECTORIES, STEPS, 3)
    assert arrays["action"].shape == (TRAJECTORIES, STEPS, 6)


@SLOW
def test_a_second_call_skips_the_present_task(collected):
    path = collected["paths"][EASY_TASK_ID]
    before = path.stat().st_mtime_ns
    reports = []
    t0 = time.perf_counter()
    again = dis.collect_disassembly(
        [EASY_TASK_ID], collected["out"], num_trajectories=TRAJECTORIES, steps=STEPS,
        progress=reports.append,
    )  # fmt: skip
    assert time.perf_counter() - t0 < 5.0  # no env built, nothing compiled
    assert again == {EASY_TASK_ID: path}
    assert path.stat().st_mtime_ns == before
    assert [r.skipped for r in reports] == [True]
    assert [r.skipped for r in collected["reports"]] == [False]
