"""The MJX insertion env (brax `Env`): the Panda holds a plug above a socket and inserts it.

An episode is `episode_length` policy steps of `ctrl_dt / sim_dt` physics substeps each, the
impedance controller (envs.controller) evaluated every substep. Actions are 6-D increments of the
fingertip target (position, axis-angle) in [-1, 1]. Episodes have a fixed length: done = 1 with
info["truncation"] = 1 at the last step (under brax's EpisodeWrapper set done_at_time_limit =
False); success is latched in info["success"]. Reset: socket uniform over config.reset's box,
plug from where no part of it can touch the socket (`start_clear_lift`: the insertion depth on
most tasks) up to 2 cm higher with lateral noise (or partly inserted), arm by damped
least squares IK, plug in the achieved (weld) grasp. Many tasks run in one program: each env
picks its task's model (envs.model_bank) and `TaskData` by info["task_index"] in the jitted step.
"""

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from envs import controller as ctl
from envs import panda, pose, rewards, scene, solver
from envs.kinematics import kinematics
from envs.model_bank import ModelBank, put_model
from envs.substep import physics_substep
from envs.task_data import TaskData, task_arrays
from srsa_jax.config import apply_overrides
from srsa_jax.errors import SrsaError
from srsa_jax.tasks.base import Task

STATE_OBS_SIZE = 28
PRIVILEGED_OBS_SIZE = 44


def default_config() -> ml_collections.ConfigDict:
    cfg = ml_collections.ConfigDict()
    cfg.impl = "jax"  # MJX implementation; "warp" needs warp-lang (not used here)
    cfg.ctrl_dt = 1.0 / 60.0
    cfg.sim_dt = scene.SIM_DT
    cfg.episode_length = 128
    # done = truncation = 1 at the last step. Set False under brax's EpisodeWrapper, which sets
    # done and truncation itself and would read an env's done as a termination (truncation 0).
    cfg.done_at_time_limit = True
    cfg.action_scale_pos = 0.005  # m per step at |action| = 1
    cfg.action_scale_rot = 0.03  # rad per step
    cfg.target_box = 0.1  # m, the target stays this close to the goal (per axis)
    cfg.kp = (1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0)
    cfg.kd = ml_collections.config_dict.placeholder(tuple)  # None: 2 sqrt(kp)
    cfg.null_kp = 10.0
    cfg.null_kd = 6.32
    cfg.grip_squeeze = 0.002  # m inside the grasp width: about 15 N a finger at kp 7500

    # keypoint ("dense" is its old name) | automate | sparse (envs/rewards.py)
    cfg.reward_mode = "keypoint"
    cfg.reward_scales = ml_collections.ConfigDict(
        dict(
            keypoint_baseline=1.0,  # squash (a, b) = (5, 4)
            keypoint_coarse=1.0,  # (50, 2)
            keypoint_fine=1.0,  # (100, 0)
            surface=1.0,  # 1 - tanh(mean surface point distance / surface_length)
            success=1.0,  # per step once succeeded
        )
    )
    cfg.surface_length = 0.02  # m
    cfg.reward_automate = rewards.default_automate_config()
    cfg.curriculum = rewards.default_curriculum_config()
    cfg.num_keypoints = 4
    cfg.num_surface_points = 32

    cfg.success = ml_collections.ConfigDict(
        dict(
            depth_fraction=0.1,  # within this fraction of the insertion depth of fully inserted
            max_depth_tolerance=0.002,  # m, and at most this
            lateral_tolerance=0.002,  # m, plus the task's clearance
            # m below fully inserted, plus the clearance (restore_clearance erodes a socket
            # piece by up to the clearance): a plug deeper than that went through the socket
            sink_tolerance=0.002,
        )
    )

    cfg.reset = ml_collections.ConfigDict(
        dict(
            socket_x=(0.4, 0.6),  # m, robot base at the origin
            socket_y=(-0.1, 0.1),
            socket_yaw=0.0,  # rad, +- this
            start_height=(0.0, 0.02),  # m above the start lift (start_clear_lift)
            lateral_noise=0.01,  # m, +- this per axis
            # Curriculum knob: the plug starts this fraction of its insertion depth inside the
            # socket (then without lateral noise); 0 = from the start lift upwards.
            start_inserted_fraction=0.0,
            # s of simulation inside reset to settle the grasp (friction grasp); 0 skips it, and
            # with it a second compiled copy of the physics.
            settle_time=0.0,
            ik_iterations=20,
            ik_damping=0.05,
        )
    )
    cfg.physics = scene.default_physics_config()
    return cfg


# The rewards a run chooses (srsa train/adapt --reward): dense is the keypoint reward.
REWARDS = ("dense", "sparse", "automate")


def reward_config(reward: str, overrides=()) -> ml_collections.ConfigDict:
    """default_config() for a reward choice of REWARDS, AutoMate's curriculum on for "automate"
    (as AutoMate trains), then `key=value` overrides."""
    if reward not in REWARDS:
        raise SrsaError(f"unknown reward {reward!r}; use one of: {', '.join(REWARDS)}")
    cfg = default_config()
    cfg.reward_mode = reward
    cfg.curriculum.enabled = reward == "automate"
    return apply_overrides(cfg, list(overrides))


# ----------------------------------------------------------------------------- the env


@dataclasses.dataclass(frozen=True)
class SuccessTolerances:
    """Where a plug counts as inserted, in m (arrays, per env, or floats): less than `depth`
    above its assembled pose along the socket axis, less than `sink` below it, and less than
    `lateral` off the axis."""

    depth: jax.Array
    lateral: jax.Array
    sink: jax.Array

    def holds(self, height, lateral):
        """height: plug position along the socket axis relative to fully inserted; lateral: its
        distance from the axis (same shapes as the tolerances, or broadcastable)."""
        return (height < self.depth) & (height > -self.sink) & (lateral < self.lateral)


def success_tolerances(success_cfg, insertion_depth, clearance) -> SuccessTolerances:
    """The success tolerances of a task of that insertion depth and clearance (m)."""
    depth = jnp.minimum(
        success_cfg.depth_fraction * insertion_depth, success_cfg.max_depth_tolerance
    )
    return SuccessTolerances(
        depth=depth,
        lateral=success_cfg.lateral_tolerance + clearance,
        sink=success_cfg.sink_tolerance + clearance,
    )


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Static ids into the scene's model."""

    robot: ctl.RobotIndex
    plug_body: int
    plug_qpos: int  # first qpos of the plug's free joint
    plug_qvel: int
    socket_mocap: int
    plug_geoms: tuple[int, ...]
    socket_geoms: tuple[int, ...]


def full_float32_matmuls(method):
    """Traces `method` with every matrix product in full float32. A GPU runs a float32 matmul
    of default precision in TF32 (10-bit mantissa), and the physics' products (constraint
    Jacobians, the solver's Hessian, the hulls' frames) are tested in full float32 on the CPU."""

    @functools.wraps(method)
    def traced(*args, **kwargs):
        with jax.default_matmul_precision("float32"):
            return method(*args, **kwargs)

    return traced


class InsertionEnv(Env):
    """Insert a grasped plug into a socket; one or several tasks side by side."""

    def __init__(self, tasks: Sequence[Task], config: ml_collections.ConfigDict | None = None):
        if not tasks:
            raise SrsaError("InsertionEnv: no tasks given")
        self._config = config = config if config is not None else default_config()
        if config.impl != "jax":
            raise SrsaError(f"impl={config.impl!r} is not supported here; use impl='jax'")
        try:
            self.reward_mode = rewards.canonical_mode(config.reward_mode)
        except ValueError as err:
            raise SrsaError(str(err)) from err
        self.tasks = tuple(tasks)
        self.task_ids = tuple(t.id for t in tasks)
        self.layout = scene.layout_for(self.tasks)
        self.mj_models = [scene.build_scene(t, config, self.layout) for t in self.tasks]
        self.mj_model = self.mj_models[0]
        m = self.mj_model
        plug_joint = m.body(scene.PLUG_BODY).jntadr[0]
        self.index = SceneIndex(
            robot=ctl.robot_index(m),
            plug_body=m.body(scene.PLUG_BODY).id,
            plug_qpos=int(m.jnt_qposadr[plug_joint]),
            plug_qvel=int(m.jnt_dofadr[plug_joint]),
            socket_mocap=int(m.body_mocapid[m.body(scene.SOCKET_BODY).id]),
            plug_geoms=tuple(
                m.geom(f"plug_piece{k}").id for k in range(self.layout.num_plug_pieces)
            ),
            socket_geoms=tuple(
                m.geom(f"socket_piece{k}").id for k in range(self.layout.num_socket_pieces)
            ),
        )
        num_slots = self.layout.num_socket_pieces
        self.socket_erosion = np.array(
            [
                scene.clearance_erosion(mm, t, num_slots)
                if config.physics.restore_clearance
                else np.zeros(num_slots)
                for mm, t in zip(self.mj_models, self.tasks, strict=True)
            ]
        )  # (tasks, socket slots) m
        socket_geoms = self.index.socket_geoms
        self.bank = ModelBank(
            [
                scene.erode_socket(put_model(mm, impl=config.impl), socket_geoms, depths)
                for mm, depths in zip(self.mj_models, self.socket_erosion, strict=True)
            ]
        )
        num_geoms = m.ngeom
        self.is_plug_geom = (
            jnp.zeros(num_geoms, bool).at[jnp.array(self.index.plug_geoms)].set(True)
        )
        self.is_socket_geom = (
            jnp.zeros(num_geoms, bool).at[jnp.array(self.index.socket_geoms)].set(True)
        )
        arrays = [task_arrays(t, config) for t in self.tasks]
        self.task_data = TaskData(
            **{k: jnp.asarray(np.stack([a[k] for a in arrays])) for k in arrays[0]}
        )
        self.gains = ctl.gains_from_config(config)
        phys = config.physics
        self.constraint_solve = solver.constraint_solver(
            phys.line_search, phys.solver, phys.cone, phys.compact_after, phys.compact_fraction
        )
        self.n_substeps = max(1, int(round(config.ctrl_dt / config.sim_dt)))
        self.settle_substeps = int(round(config.reset.settle_time / config.sim_dt))

    # -- brax Env API

    @property
    def config(self) -> ml_collections.ConfigDict:
        return self._config

    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    @property
    def curriculum(self) -> rewards.Curriculum | None:
        """The start-height curriculum a trainer drives per member (config.curriculum), or
        None when it is off."""
        curriculum = self._config.curriculum
        return rewards.Curriculum(curriculum) if curriculum.enabled else None

    @property
    def observation_size(self) -> dict:
        return {"state": (STATE_OBS_SIZE,), "privileged_state": (PRIVILEGED_OBS_SIZE,)}

    @property
    def action_size(self) -> int:
        return 6

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.n_substeps * float(self._config.sim_dt)

    def reset(self, rng: jax.Array, curriculum_band: jax.Array | None = None) -> State:
        """A fresh episode of a task drawn uniformly among the env's tasks (`reset_task`)."""
        rng, task_rng = jax.random.split(rng)
        task_index = jax.random.randint(task_rng, (), 0, self.num_tasks)
        return self.reset_task(rng, task_index, curriculum_band)

    @full_float32_matmuls
    def reset_task(
        self, rng: jax.Array, task_index: jax.Array, curriculum_band: jax.Array | None = None
    ) -> State:
        """A fresh episode of task `task_index` (an int index into `task_ids`); with
        config.curriculum.enabled the plug starts in `curriculum_band` (2,), which
        info["curriculum_band"] carries on. Without a band it starts as with the curriculum off
        (the full task: evaluation), info holding the config's initial band."""
        cfg = self._config.reset
        curriculum = self._config.curriculum
        band = jnp.asarray(
            curriculum.band if curriculum_band is None else curriculum_band, jnp.float32
        )
        task_index = jnp.asarray(task_index, dtype=jnp.int32)
        m = self.bank.model(task_index)
        td = jax.tree.map(lambda x: x[task_index], self.task_data)
        rng, xy_rng, yaw_rng, height_rng, lateral_rng = jax.random.split(rng, 5)

        socket_pos = jnp.array(
            [
                jax.random.uniform(xy_rng, (), minval=cfg.socket_x[0], maxval=cfg.socket_x[1]),
                jax.random.uniform(
                    jax.random.fold_in(xy_rng, 1),
                    (),
                    minval=cfg.socket_y[0],
                    maxval=cfg.socket_y[1],
                ),
                td.socket_lift,
            ]
        )
        yaw = jax.random.uniform(yaw_rng, (), minval=-cfg.socket_yaw, maxval=cfg.socket_yaw)
        socket_quat = jnp.array([jnp.cos(0.5 * yaw), 0.0, 0.0, jnp.sin(0.5 * yaw)])

        inserted = float(cfg.start_inserted_fraction)
        height = jax.random.uniform(
            height_rng, (), minval=cfg.start_height[0], maxval=cfg.start_height[1]
        )
        if inserted == 0.0:
            rise, lateral_scale = td.start_lift + height, 1.0
        else:
            rise, lateral_scale = (1.0 - inserted) * td.insertion_depth, 0.0
        lateral = lateral_scale * jax.random.uniform(
            lateral_rng, (2,), minval=-cfg.lateral_noise, maxval=cfg.lateral_noise
        )
        if curriculum.enabled and curriculum_band is not None:
            rise = rewards.curriculum_start_height(
                jax.random.fold_in(height_rng, 1), band, td.insertion_depth, curriculum.freespace
            )
            lateral = jax.random.uniform(
                lateral_rng, (2,), minval=-cfg.lateral_noise, maxval=cfg.lateral_noise
            ) * (rise >= td.start_lift)
        plug_in_socket = jnp.array([lateral[0], lateral[1], rise])
        plug_pos = socket_pos + pose.quat_rotate(socket_quat, plug_in_socket)
        plug_quat = socket_quat
        tip_pos, tip_quat = pose.pose_mul(plug_pos, plug_quat, td.grasp_pos, td.grasp_quat)

        d = mjx.make_data(self.bank.base)
        d = d.replace(
            mocap_pos=d.mocap_pos.at[self.index.socket_mocap].set(socket_pos),
            mocap_quat=d.mocap_quat.at[self.index.socket_mocap].set(socket_quat),
        )
        arm_q = self._solve_ik(m, d, tip_pos, tip_quat)
        d = d.replace(qpos=d.qpos.at[:7].set(arm_q))
        d = kinematics(m, d)
        ft_pos, ft_quat = ctl.fingertip_pose(d, self.index.robot)
        # Plug placed in the achieved grasp: plug = fingertip * grasp^-1.
        inv_pos, inv_quat = pose.pose_inv(td.grasp_pos, td.grasp_quat)
        plug_pos, plug_quat = pose.pose_mul(ft_pos, ft_quat, inv_pos, inv_quat)
        qp = self.index.plug_qpos
        qpos = d.qpos.at[qp : qp + 3].set(plug_pos).at[qp + 3 : qp + 7].set(plug_quat)
        qpos = qpos.at[7:9].set(td.grasp_half_width)
        d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

        ctrl_fn = self._ctrl_fn(ft_pos, ft_quat, td.grasp_half_width)

        def settle(d, _):
            return physics_substep(m, d, ctrl_fn, self.constraint_solve), None

        if self.settle_substeps > 0:
            d, _ = jax.lax.scan(settle, d, None, length=self.settle_substeps)
        d = kinematics(m, d)
        d = mjx.com_pos(m, d)

        goal_pos, goal_quat = pose.pose_mul(socket_pos, socket_quat, td.grasp_pos, td.grasp_quat)
        info = {
            "task_index": task_index,
            "step": jnp.int32(0),
            "success": jnp.float32(0.0),
            "socket_pos": socket_pos,
            "socket_quat": socket_quat,
            "goal_pos": goal_pos,
            "goal_quat": goal_quat,
            "truncation": jnp.float32(0.0),
            "rng": rng,
            "curriculum_band": band,
        }
        if self.reward_mode == "automate":
            tip = self._tip_in_goal_frame(d, info)
            window = jnp.tile(tip[None], (self._config.reward_automate.window, 1))
            info["fingertip_window"] = window
        success, terms, extras = self._evaluate(d, info, td)
        metrics = {k: jnp.float32(0.0) for k in terms}
        if self.reward_mode == "automate":
            metrics.update({k: jnp.float32(0.0) for k in ("sdf", "imitation", "interpenetration")})
        metrics.update({k: v for k, v in extras.items()})
        metrics["success"] = jnp.float32(0.0)
        obs = self._observe(d, info)
        return State(
            pipeline_state=d,
            obs=obs,
            reward=jnp.float32(0.0),
            done=jnp.float32(0.0),
            metrics=metrics,
            info=info,
        )

    @full_float32_matmuls
    def step(self, state: State, action: jax.Array) -> State:
        cfg = self._config
        m = self.bank.model(state.info["task_index"])
        td = jax.tree.map(lambda x: x[state.info["task_index"]], self.task_data)
        d = state.pipeline_state
        info = self._episode_info(state.info, d, td)
        action = jnp.clip(action, -1.0, 1.0)
        ft_pos, ft_quat = ctl.fingertip_pose(d, self.index.robot)
        target_pos = ft_pos + cfg.action_scale_pos * action[:3]
        box = cfg.target_box
        target_pos = jnp.clip(target_pos, info["goal_pos"] - box, info["goal_pos"] + box)
        target_quat = pose.quat_mul(
            pose.quat_from_axis_angle(cfg.action_scale_rot * action[3:]), ft_quat
        )
        ctrl_fn = self._ctrl_fn(target_pos, target_quat, td.grasp_half_width)

        def substep(d, _):
            return physics_substep(m, d, ctrl_fn, self.constraint_solve), None

        d, _ = jax.lax.scan(substep, d, None, length=self.n_substeps)
        # Kinematics of the new state (mjx.step leaves positions of the substep's start).
        d = kinematics(m, d)
        d = mjx.com_pos(m, d)

        success_now, terms, extras = self._evaluate(d, info, td)
        success = jnp.maximum(info["success"], success_now)
        step = info["step"] + 1
        at_limit = (step >= cfg.episode_length).astype(jnp.float32)
        done = at_limit if cfg.done_at_time_limit else jnp.zeros_like(at_limit)
        if self.reward_mode == "keypoint":
            terms = dict(terms, success=success)
            scaled = {k: v * cfg.reward_scales[k] for k, v in terms.items()}
        elif self.reward_mode == "automate":
            info, terms, scaled = self._automate_reward(d, info, td, success, at_limit)
        else:
            once = rewards.first_success(success, info["success"])
            scaled = {"success": once * cfg.reward_scales.success}
        reward = sum(scaled.values())
        info = dict(info, step=step, success=success, truncation=done)
        metrics = dict(state.metrics)
        for k in terms:
            metrics[k] = scaled.get(k, jnp.float32(0.0))
        if self.reward_mode == "automate":
            metrics["interpenetration"] = terms["interpenetration"]
        metrics.update(extras)
        metrics["success"] = success
        return state.replace(
            pipeline_state=d,
            obs=self._observe(d, info),
            reward=jnp.asarray(reward, jnp.float32),
            done=done,
            metrics=metrics,
            info=info,
        )

    # -- pieces

    def _episode_info(self, info, d, td) -> dict:
        """info at the start of a step: the socket and goal come from the mocap pose in
        pipeline_state, and a finished episode's counters restart, so brax's AutoResetWrapper
        (which restores a cached first pipeline_state and obs but not info) stays consistent."""
        socket_pos = d.mocap_pos[self.index.socket_mocap]
        socket_quat = d.mocap_quat[self.index.socket_mocap]
        goal_pos, goal_quat = pose.pose_mul(socket_pos, socket_quat, td.grasp_pos, td.grasp_quat)
        finished = info["step"] >= self._config.episode_length
        info = dict(
            info,
            step=jnp.where(finished, 0, info["step"]),
            success=jnp.where(finished, 0.0, info["success"]),
            socket_pos=socket_pos,
            socket_quat=socket_quat,
            goal_pos=goal_pos,
            goal_quat=goal_quat,
        )
        if "fingertip_window" in info:
            fresh = jnp.broadcast_to(
                self._tip_in_goal_frame(d, info), info["fingertip_window"].shape
            )
            info["fingertip_window"] = jnp.where(finished, fresh, info["fingertip_window"])
        return info

    def _ctrl_fn(self, target_pos, target_quat, grasp_half_width):
        idx, gains = self.index.robot, self.gains

        def fn(m, d):
            return ctl.control(m, d, idx, gains, target_pos, target_quat, grasp_half_width)

        return fn

    def _solve_ik(self, m, d, tip_pos, tip_quat):
        """Damped least squares from the nominal posture to the fingertip pose; (7,) joints."""
        cfg = self._config.reset
        lam2 = cfg.ik_damping**2
        lower = jnp.asarray(panda.JOINT_LOWER)
        upper = jnp.asarray(panda.JOINT_UPPER)

        def body(q, _):
            dd = d.replace(qpos=d.qpos.at[:7].set(q))
            dd = kinematics(m, dd)
            dd = mjx.com_pos(m, dd)
            pos, quat = ctl.fingertip_pose(dd, self.index.robot)
            err = jnp.concatenate([tip_pos - pos, pose.rotation_error(tip_quat, quat)])
            jac = ctl.fingertip_jacobian(m, dd, self.index.robot)
            dq = jac.T @ jnp.linalg.solve(jac @ jac.T + lam2 * jnp.eye(6), err)
            return jnp.clip(q + dq, lower, upper), None

        q0 = jnp.asarray(panda.NOMINAL_QPOS, dtype=jnp.float32)
        q, _ = jax.lax.scan(body, q0, None, length=cfg.ik_iterations)
        return q

    def _tip_in_goal_frame(self, d, info) -> jax.Array:
        """Fingertip position relative to the goal fingertip, socket axes; (3,)."""
        ft_pos, _ = ctl.fingertip_pose(d, self.index.robot)
        return pose.quat_rotate(pose.quat_conj(info["socket_quat"]), ft_pos - info["goal_pos"])

    def _automate_reward(self, d, info, td, success, at_limit):
        """AutoMate's reward terms (envs.rewards.automate_reward): info with the fingertip
        window moved on, unscaled terms and scaled terms."""
        plug_pos, plug_quat = self.plug_pose(d)
        window, terms, scaled = rewards.automate_reward(
            self._config.reward_automate,
            td,
            plug_pos,
            plug_quat,
            info["socket_pos"],
            info["socket_quat"],
            self._tip_in_goal_frame(d, info),
            info["fingertip_window"],
            info["curriculum_band"],
            d._impl.contact,
            self.is_plug_geom,
            self.is_socket_geom,
            success,
            at_limit,
        )
        return dict(info, fingertip_window=window), terms, scaled

    def plug_pose(self, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
        b = self.index.plug_body
        return d.xpos[b], d.xquat[b]

    def plug_spin(self, d: mjx.Data) -> jax.Array:
        """The plug's angular speed (rad/s) in pipeline state `d` (any leading batch axes)."""
        dof = self.index.plug_qvel
        return jnp.linalg.norm(d.qvel[..., dof + 3 : dof + 6], axis=-1)

    def _evaluate(self, d, info, td):
        """Success now (float), unscaled dense reward terms, and diagnostic metrics."""
        cfg = self._config
        plug_pos, plug_quat = self.plug_pose(d)
        s_pos, s_quat = info["socket_pos"], info["socket_quat"]
        # Goal plug pose = socket pose (assembled plug pose is the identity in the socket frame).
        rel = pose.quat_rotate(pose.quat_conj(s_quat), plug_pos - s_pos)
        tolerances = success_tolerances(cfg.success, td.insertion_depth, td.clearance)
        lateral = jnp.linalg.norm(rel[:2])
        success = tolerances.holds(rel[2], lateral).astype(jnp.float32)

        def world(points, pos, quat):
            return pos + pose.quat_rotate(quat[None], points)

        kp_now = world(td.keypoints, plug_pos, plug_quat)
        kp_goal = world(td.keypoints, s_pos, s_quat)
        kp_dist = jnp.mean(jnp.linalg.norm(kp_now - kp_goal, axis=-1))
        sp_now = world(td.surface_points, plug_pos, plug_quat)
        sp_goal = world(td.surface_points, s_pos, s_quat)
        sp_dist = jnp.mean(jnp.linalg.norm(sp_now - sp_goal, axis=-1))

        def squash(x, a, b):
            return 1.0 / (jnp.exp(a * x) + b + jnp.exp(-a * x))

        terms = {
            "keypoint_baseline": squash(kp_dist, 5.0, 4.0),
            "keypoint_coarse": squash(kp_dist, 50.0, 2.0),
            "keypoint_fine": squash(kp_dist, 100.0, 0.0),
            "surface": 1.0 - jnp.tanh(sp_dist / cfg.surface_length),
        }
        extras = {
            "keypoint_distance": kp_dist,
            "plug_height": rel[2],
            "plug_lateral_error": lateral,
        }
        return success, terms, extras

    def _observe(self, d, info) -> dict:
        ft_pos, ft_quat = ctl.fingertip_pose(d, self.index.robot)
        ft_quat = pose.canonical_quat(ft_quat, pose.FINGERTIP_DOWN_QUAT)
        goal_pos = info["goal_pos"]
        goal_quat = pose.canonical_quat(info["goal_quat"], pose.FINGERTIP_DOWN_QUAT)
        rel_quat = pose.canonical_quat(pose.quat_mul(pose.quat_conj(goal_quat), ft_quat))
        jacp, jacr = mjx.jac(
            self.bank.base, d, ft_pos, self.index.robot.hand_body
        )  # the Jacobian's structure is shared by every task
        lin_vel = jacp.T @ d.qvel
        ang_vel = jacr.T @ d.qvel
        plug_pos, plug_quat = self.plug_pose(d)
        q = d.qpos[:7]
        state = jnp.concatenate(
            [q, ft_pos, ft_quat, goal_pos, goal_quat, ft_pos - goal_pos, rel_quat]
        )
        privileged = jnp.concatenate(
            [
                q,
                d.qvel[:7],
                ft_pos,
                ft_quat,
                lin_vel,
                ang_vel,
                goal_pos,
                goal_quat,
                plug_pos,
                pose.canonical_quat(plug_quat),
                goal_pos - ft_pos,
            ]
        )
        return {"state": state, "privileged_state": privileged}


def make_env(
    task_ids: str | Sequence[str] | Task | Sequence[Task],
    config: ml_collections.ConfigDict | None = None,
) -> InsertionEnv:
    """InsertionEnv of one task id or several (or Task objects)."""
    if isinstance(task_ids, (str, Task)):
        task_ids = [task_ids]
    tasks = []
    for t in task_ids:
        if isinstance(t, Task):
            tasks.append(t)
        else:
            from srsa_jax.tasks import get_task

            tasks.append(get_task(t))
    return InsertionEnv(tasks, config)
