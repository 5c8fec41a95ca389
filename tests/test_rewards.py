"""AutoMate's reward terms, soft-DTW, the curriculum rule and the once-an-episode sparse reward
(envs/rewards.py, envs/soft_dtw.py), as pure functions on small arrays; one env-level test."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh
from brax.envs.base import Env, State

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before a backend starts)
from envs import rewards, soft_dtw


def soft_dtw_reference(x, y, gamma):
    """Soft-DTW R[n, L] for L = 1..m by the textbook double loop (float64)."""
    cost = ((x[:, None, :] - y[None, :, :]) ** 2).sum(-1)
    n, m = cost.shape
    r = np.full((n + 1, m + 1), np.inf)
    r[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            a = np.array([r[i - 1, j - 1], r[i - 1, j], r[i, j - 1]])
            low = a.min()
            r[i, j] = cost[i - 1, j - 1] + low - gamma * np.log(np.exp(-(a - low) / gamma).sum())
    return r[n, 1:]


@pytest.mark.parametrize("gamma", [0.01, 1.0])
@pytest.mark.parametrize("shape", [(10, 17), (4, 3), (1, 5)])
def test_soft_dtw_matches_the_double_loop_for_every_prefix(gamma, shape):
    rng = np.random.default_rng(shape[0] * 7 + shape[1])
    x, y = rng.normal(size=(shape[0], 3)), rng.normal(size=(shape[1], 3))
    cost = soft_dtw.squared_distances(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))
    got = np.asarray(soft_dtw.soft_dtw_prefixes(cost, gamma))
    np.testing.assert_allclose(got, soft_dtw_reference(x, y, gamma), rtol=2e-5, atol=2e-5)


def test_soft_dtw_of_a_sequence_with_itself_is_below_that_of_a_shifted_copy():
    x = jnp.linspace(0.0, 0.05, 10)[:, None] * jnp.array([[0.0, 0.0, 1.0]])
    same = soft_dtw.soft_dtw(x, x, 0.01)
    shifted = soft_dtw.soft_dtw(x, x + 0.01, 0.01)
    assert same < shifted
    # gamma -> 0 is DTW: a sequence matched to itself costs nothing.
    assert float(soft_dtw.soft_dtw(x, x, 1e-5)) == pytest.approx(0.0, abs=1e-4)


def test_reward_modes_keep_dense_as_the_keypoint_reward():
    assert rewards.canonical_mode("dense") == "keypoint"
    assert [rewards.canonical_mode(m) for m in rewards.REWARD_MODES] == list(rewards.REWARD_MODES)
    with pytest.raises(ValueError, match="reward_mode"):
        rewards.canonical_mode("shaped")


# ----------------------------------------------------------------------------- SDF


def test_sdf_grid_of_a_box_is_its_signed_distance():
    half = np.array([0.01, 0.015, 0.02])
    box = trimesh.creation.box(extents=2 * half)
    grid, origin, spacing = rewards.sdf_grid(box, [box.vertices], resolution=21, margin=0.01)
    axes = [origin[k] + spacing[k] * np.arange(21) for k in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    q = np.abs(pts) - half
    exact = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    np.testing.assert_allclose(grid.reshape(-1), exact, atol=2e-5)


def test_interpolated_sdf_is_trilinear_inside_and_adds_the_distance_outside():
    # A linear field is reproduced exactly by trilinear interpolation.
    origin, spacing = jnp.array([-0.01, -0.01, -0.01]), jnp.full(3, 0.002)
    axes = [origin[k] + spacing[k] * jnp.arange(11) for k in range(3)]
    x, y, z = jnp.meshgrid(*axes, indexing="ij")
    grid = 0.5 * x - 0.2 * y + z
    pts = jnp.array([[0.0013, -0.0041, 0.0077], [-0.0099, 0.0, 0.0032]])
    np.testing.assert_allclose(
        rewards.interpolate_sdf(grid, origin, spacing, pts),
        0.5 * pts[:, 0] - 0.2 * pts[:, 1] + pts[:, 2],
        atol=1e-6,
    )
    outside = jnp.array([[0.0, 0.0, 0.03]])  # 2 cm above the grid's top face (z = 0.01)
    value = rewards.interpolate_sdf(grid, origin, spacing, outside)
    assert float(value[0]) == pytest.approx(0.01 + 0.02, abs=1e-6)


def test_sdf_reward_is_minus_log_of_the_mean_outside_distance():
    eps = 1e-4
    inside_and_on = jnp.array([-0.003, 0.0, -0.001])
    assert float(rewards.sdf_reward(inside_and_on, eps)) == pytest.approx(-np.log(eps), rel=1e-6)
    d = jnp.array([0.002, -0.001, 0.004, 0.0])
    assert float(rewards.sdf_reward(d, eps)) == pytest.approx(-np.log(0.0015 + eps), rel=1e-6)
    assert rewards.sdf_reward(d, eps) > rewards.sdf_reward(2 * d, eps)


# ----------------------------------------------------------------------------- imitation


def straight_demos(num=3, length=20):
    """Reversed demos: from 40 mm above the goal straight down to it, xy offsets of 0-2 mm."""
    z = jnp.linspace(0.04, 0.0, length)
    offsets = jnp.linspace(0.0, 0.002, num)
    return jnp.stack(
        [jnp.stack([jnp.full(length, o), jnp.zeros(length), z], axis=1) for o in offsets]
    )


def test_imitation_reward_is_high_on_a_demo_segment_and_falls_off_it():
    demos = straight_demos()
    on = demos[0, 3:13]
    off = on + jnp.array([0.02, 0.0, 0.0])
    r_on = float(rewards.imitation_reward(on, demos, 0.01))
    r_off = float(rewards.imitation_reward(off, demos, 0.01))
    assert r_on > r_off
    # The segment: demo 0 from step 3 (nearest to the oldest point) up to, not including,
    # step 12 (nearest to the newest); at gamma 0.01 the softmin of mm-scale squared
    # distances is slightly negative, so 1 - tanh exceeds 1 a little.
    sdtw = soft_dtw.soft_dtw(on, demos[0, 3:12], 0.01)
    assert float(sdtw) < 0.0
    assert r_on == pytest.approx(float((1 - jnp.tanh(sdtw)) * (1 - 3 / 20)), rel=1e-5)


def test_imitation_reward_is_scaled_down_along_the_demo():
    # Two windows on the same straight demo, 7 steps apart: same soft-DTW, so their rewards
    # differ only by the progress weight 1 - s / L.
    demos = straight_demos()
    early = float(rewards.imitation_reward(demos[1, 2:12], demos, 0.01))
    late = float(rewards.imitation_reward(demos[1, 9:19], demos, 0.01))
    assert early / late == pytest.approx((1 - 2 / 20) / (1 - 9 / 20), rel=1e-4)


def test_imitation_reward_of_a_window_that_stands_still():
    # Newest point nearest the start point itself: the segment is two copies of it.
    demos = straight_demos()
    still = jnp.tile(demos[0, 5][None], (10, 1))
    value = rewards.imitation_reward(still, demos, 0.01)
    seg = jnp.stack([demos[0, 5], demos[0, 5]])
    sdtw = soft_dtw.soft_dtw(still, seg, 0.01)
    assert float(value) == pytest.approx(float((1 - jnp.tanh(sdtw)) * (1 - 5 / 20)), rel=1e-5)


def test_envelope_mask_holds_within_the_demos_xy_spread():
    demos = straight_demos()  # x spread 0-2 mm at every step
    tol = 0.001
    assert float(rewards.envelope_mask(demos, jnp.array([0.001, 0.0, 0.02]), tol)) == 1.0
    assert float(rewards.envelope_mask(demos, jnp.array([0.0025, 0.0005, 0.02]), tol)) == 1.0
    assert float(rewards.envelope_mask(demos, jnp.array([0.004, 0.0, 0.02]), tol)) == 0.0
    assert float(rewards.envelope_mask(demos, jnp.array([0.001, -0.0015, 0.02]), tol)) == 0.0


def test_push_window_drops_the_oldest():
    w = jnp.arange(12.0).reshape(4, 3)
    out = rewards.push_window(w, jnp.array([-1.0, -2.0, -3.0]))
    np.testing.assert_array_equal(out[:3], w[1:])
    np.testing.assert_array_equal(out[3], [-1.0, -2.0, -3.0])


def test_planned_demo_paths_come_down_to_the_goal():
    from envs import disassembly

    cfg = disassembly.default_config()
    paths = rewards.planned_demo_paths(0.015, 4, 0, cfg)
    assert paths.shape == (4, cfg.steps, 3)
    np.testing.assert_allclose(paths[:, -1], 0.0, atol=1e-7)  # the assembled fingertip
    lift = max(cfg.lift_factor * 0.015, 0.015 + cfg.lift_extra)
    assert np.all(paths[:, 0, 2] > lift + cfg.goal_height - cfg.goal_position_noise - 1e-6)
    # The lift is straight up: the last steps (the first of the disassembly) keep x, y.
    np.testing.assert_allclose(paths[:, -cfg.lift_steps // 2 :, :2], 0.0, atol=1e-7)
    assert not np.allclose(paths[0], paths[1])


def test_recorded_demo_paths_are_in_the_socket_frame_relative_to_the_start():
    yaw = np.pi / 2  # socket turned 90 deg: world +x is socket -y
    quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    steps = np.linspace(0.0, 1.0, 5)[:, None]
    pos = np.array([0.5, 0.1, 0.2]) + steps * np.array([0.01, 0.0, 0.03])
    data = {
        "fingertip_pos": pos[None],
        "socket_pose": np.concatenate([[0.5, 0.0, 0.0], quat])[None],
    }
    paths = rewards.recorded_demo_paths(data, 2)
    assert paths.shape == (2, 5, 3)
    np.testing.assert_allclose(paths[0, -1], 0.0, atol=1e-7)
    np.testing.assert_allclose(paths[0, 0], [0.0, -0.01, 0.03], atol=1e-7)


# ----------------------------------------------------------------------------- scales, bonus


def test_contact_penetration_counts_only_plug_socket_contacts():
    is_plug = jnp.array([False, True, True, False, False])  # geoms 1, 2: plug pieces
    is_socket = jnp.array([False, False, False, True, True])  # 3, 4: socket; 0: table
    geom = jnp.array([[1, 3], [0, 2], [4, 2], [1, 4]])
    dist = jnp.array([-0.0004, -0.003, 0.001, -0.0002])
    margin = jnp.array([0.0, 0.0, 0.0, -0.0005])  # the last socket piece eroded by 0.5 mm
    pen = rewards.contact_penetration(dist, margin, geom, is_plug, is_socket)
    assert float(pen) == pytest.approx(0.0004)  # the table contact (3 mm) does not count
    none = rewards.contact_penetration(
        jnp.array([0.002]), jnp.zeros(1), geom[:1], is_plug, is_socket
    )
    assert float(none) == 0.0


def test_interpenetration_scale():
    thr = 0.001
    assert float(rewards.interpenetration_scale(jnp.float32(0.0), thr)) == 1.0
    half = float(rewards.interpenetration_scale(jnp.float32(0.0005), thr))
    assert half == pytest.approx(1.0 - np.tanh(0.5), rel=1e-6)
    assert float(rewards.interpenetration_scale(jnp.float32(0.0011), thr)) == 0.0


def latched(success_now):
    return np.maximum.accumulate(np.asarray(success_now, np.float32))


def test_sparse_reward_pays_once_so_the_return_is_the_success():
    for now in ([0, 0, 1, 0, 1, 1, 0], [0, 0, 0, 0], [1, 1, 0, 1], [0, 1, 0, 0]):
        success = latched(now)
        previous = np.concatenate([[0.0], success[:-1]])
        paid = np.asarray(rewards.first_success(jnp.asarray(success), jnp.asarray(previous)))
        assert paid.sum() == success[-1]
        if success[-1]:
            assert paid[np.argmax(success)] == 1.0


def test_success_bonus_only_at_the_last_step_of_a_successful_episode():
    success = jnp.array([0.0, 1.0, 1.0, 1.0])
    last = jnp.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(rewards.success_bonus(success, last, 10.0), [0, 0, 0, 10])
    assert float(rewards.success_bonus(jnp.float32(0.0), jnp.float32(1.0), 10.0)) == 0.0


# ----------------------------------------------------------------------------- curriculum


def test_curriculum_rises_above_0_8_falls_below_0_5_and_stays_in_range():
    cfg = rewards.default_curriculum_config()  # 10 steps: +0.1, -0.05
    band = jnp.array([[0.3, 1.0]] * 5)
    success = jnp.array([0.81, 0.8, 0.65, 0.5, 0.49])
    new = np.asarray(rewards.curriculum_update(band, success, cfg))
    np.testing.assert_allclose(new[:, 0], [0.4, 0.3, 0.3, 0.3, 0.25], atol=1e-6)
    np.testing.assert_allclose(new[:, 1], 1.0)
    top = rewards.curriculum_update(jnp.array([0.95, 1.0]), jnp.float32(1.0), cfg)
    bottom = rewards.curriculum_update(jnp.array([0.02, 1.0]), jnp.float32(0.0), cfg)
    np.testing.assert_allclose(top, [1.0, 1.0])
    np.testing.assert_allclose(bottom, [0.0, 1.0])


def test_curriculum_members_move_on_their_own_and_under_jit():
    cfg = rewards.default_curriculum_config()
    update = jax.jit(lambda b, s: rewards.curriculum_update(b, s, cfg))
    band = jnp.tile(jnp.array(cfg.band, jnp.float32), (3, 1))
    for _ in range(4):
        band = update(band, jnp.array([0.9, 0.2, 0.7]))
    np.testing.assert_allclose(band[:, 0], [0.4, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(rewards.curriculum_reward_scale(band), [1.4, 1.0, 1.0], atol=1e-6)


def test_curriculum_start_height_is_uniform_in_the_scaled_band():
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    band = jnp.array([0.5, 1.0])
    h = jax.vmap(lambda k: rewards.curriculum_start_height(k, band, 0.02, 0.01))(keys)
    assert float(h.min()) >= 0.015 and float(h.max()) <= 0.03
    assert float(h.mean()) == pytest.approx(0.0225, abs=5e-4)


class _BandEnv(Env):
    """A tiny brax Env (no physics) whose reset records the curriculum band it was given."""

    episode_length = 2
    num_tasks = 1

    def reset_task(self, rng, task_index, curriculum_band=None):
        band = jnp.zeros(2) if curriculum_band is None else jnp.asarray(curriculum_band)
        info = {
            "task_index": task_index,
            "step": jnp.int32(0),
            "rng": rng,
            "truncation": 0.0,
            "curriculum_band": band,
        }
        return State(None, jnp.zeros(2), jnp.float32(0), jnp.float32(0), {}, info)

    def reset(self, rng):
        return self.reset_task(rng, 0)

    def step(self, state, action):
        step = state.info["step"] + 1
        done = (step >= self.episode_length).astype(jnp.float32)
        return state.replace(done=done, info=dict(state.info, step=step, truncation=done))

    @property
    def observation_size(self):
        return 2

    @property
    def action_size(self):
        return 2

    @property
    def backend(self):
        return "none"


def test_randomized_auto_reset_keeps_each_envs_curriculum_band():
    from envs import wrappers

    env = wrappers.RandomizedAutoReset(_BandEnv(), num_envs=3)
    state = env.reset(jax.random.PRNGKey(0))
    bands = jnp.array([[0.1, 1.0], [0.5, 1.0], [0.9, 1.0]])
    state.info["curriculum_band"] = bands  # what the trainer does between iterations
    step = jax.jit(env.step)
    for _ in range(2):
        state = step(state, jnp.zeros((3, 2)))
    assert np.asarray(state.done).all() and np.all(np.asarray(state.info["step"]) == 0)
    np.testing.assert_array_equal(state.info["curriculum_band"], bands)


# ----------------------------------------------------------------------------- env


@pytest.mark.slow
def test_automate_reward_and_curriculum_in_the_env():
    from envs import insertion
    from srsa_jax.tasks import EASY_TASK_ID

    config = insertion.default_config()
    config.reward_mode = "automate"
    config.reward_automate.sdf_points = 200
    config.reward_automate.num_demos = 4
    config.curriculum.enabled = True
    config.reset.lateral_noise = 0.0  # the lifted start straight above, inside the demos' band
    env = insertion.make_env([EASY_TASK_ID], config)
    reset = jax.jit(jax.vmap(env.reset_task))
    step = jax.jit(jax.vmap(env.step))
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    # Env 0 starts assembled (band (0, 0)), env 1 at insertion depth + freespace.
    band = jnp.array([[0.0, 0.0], [1.0, 1.0]])
    state = reset(keys, jnp.zeros(2, jnp.int32), band)
    depth = float(env.task_data.insertion_depth[0])
    heights = np.asarray(state.metrics["plug_height"])
    assert heights[0] == pytest.approx(0.0, abs=1e-3)
    assert heights[1] == pytest.approx(depth + config.curriculum.freespace, abs=2e-3)
    np.testing.assert_array_equal(state.info["curriculum_band"], band)
    for _ in range(3):
        state = step(state, jnp.zeros((2, 6)))
    sdf = np.asarray(state.metrics["sdf"])
    assert np.all(np.isfinite(np.asarray(state.reward)))
    # Assembled: the plug's samples lie on the goal plug's surface, so its SDF term is the
    # largest; the lifted plug's is lower. The curriculum scales them by 1 + lo (1 and 2).
    assert sdf[0] > sdf[1] / 2.0 > 0.0
    assert sdf[0] > 10.0 * -np.log(0.5e-3 + config.reward_automate.sdf_epsilon)
    assert (
        np.asarray(state.metrics["interpenetration"]).max()
        < config.reward_automate.interpen_threshold
    )
    np.testing.assert_array_equal(state.info["curriculum_band"], band)
    assert state.info["fingertip_window"].shape == (2, config.reward_automate.window, 3)
    assert np.asarray(state.metrics["success"])[0] == 1.0
