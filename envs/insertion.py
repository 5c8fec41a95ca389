"""The MJX insertion environment (brax `Env`): the Panda holds a plug above a socket and inserts it.

Episode: `episode_length` policy steps at 1/ctrl_dt Hz, each `ctrl_dt / sim_dt` physics substeps
with the impedance controller evaluated every substep (envs/controller.py). Actions are 6-D in
[-1, 1] (clipped): position and axis-angle rotation increments of the fingertip target relative to
the current fingertip pose, times `action_scale_pos` (m) and `action_scale_rot` (rad); the target
is kept within `target_box` m of the goal.

Termination vs truncation: there is no termination; episodes have a fixed length, and at the last
step done = 1 with info["truncation"] = 1 (brax convention), so GAE bootstraps from the value of
the final observation. Success (`SuccessTolerances`, config.success: near the assembled pose
along the socket axis, from above and from below, and laterally) is latched in info["success"]
and does not end the episode. Under
brax's EpisodeWrapper set config.done_at_time_limit = False: that wrapper sets done and truncation
itself and reads an env's own done as a termination.

Many tasks, one program: every task of the env is compiled to an MJX model of one shared structure
(envs/scene.py, `SceneLayout`); the model arrays that differ between tasks (mesh hulls, geom
frames, friction, plug mass and inertia, ...) are stacked along a task axis, and each env picks its
task's slice with info["task_index"] inside the jitted step, as do the per-task arrays of
`TaskData` (grasp pose, depth, clearance, keypoints, surface points).

Reset: socket uniform over config.reset.socket_x x socket_y (20 x 20 cm in front of the robot,
yaw optional), plug from first contact (lifted by its insertion depth) up to 2 cm higher with up to
1 cm of lateral noise (curriculum: start_inserted_fraction starts it partly inserted, without
noise), arm by damped least squares IK to the fingertip pose, plug placed in the achieved grasp.
With the default weld grasp (envs/scene.py) the grasp is exact at reset, so no settling is needed
(config.reset.settle_time > 0 adds settling substeps inside reset, for the friction grasp).

Measured (2026-12-13, this repo's 2-core CPU shared with other jobs at load 12-17, jax 0.10.2,
mujoco-mjx 3.17.0); see MEASUREMENTS.
"""

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from envs import controller as ctl
from envs import panda, rewards, scene, solver
from srsa_jax.errors import SrsaError
from srsa_jax.tasks.base import Task

MEASUREMENTS = """
- Compile (CPU, load ~15): reset 79 s, brax-wrapped batched step 180 s (tests/test_env.py:
  EASY_TASK_ID + a square, batch 8). Collision alone on EASY_TASK_ID (1 x 9 pieces):
  mjx.collision 163 s, envs.scene.batched_collision 78 s, same contacts.
- Step cost (CPU, load ~15): 16 envs x 128 scripted steps in 15.9 s: 129 policy steps/s,
  515 physics steps/s.
- Random actions, EASY_TASK_ID alone, 16-step jitted scans (CPU saturated by other jobs): batch
  32: 127 policy / 507 physics steps/s (reset compile 125 s, scan compile 284 s); batch 128:
  109 / 434 (compile 84 s / 315 s). Two cores are saturated at batch 32 already.
- Scripted insertion: 16/16 on EASY_TASK_ID + square-w8-d8-c0.50-f0.5 side by side.
- Twelve procedural tasks, one per shape family, clearance >= 0.3 mm, in one env (layout 4 x 12
  slots, the procedural set's): scripted insertion 96/96 (8 episodes a task, 100% on every task,
  no NaN); one compile of reset + 128-step scan at batch 96 took 1343 s on the loaded CPU, and
  the rollout 697 s (70 physics steps/s: every pair's hull is padded to the set's largest,
  24 vertices / 18 faces / 40 edges, so the SAT costs ~7x the single-task env's).
- Procedural set in one env: 117 tasks, layout 4 plug x 12 socket slots (48 pairs), 100 model
  arrays differ between tasks (8 MB stacked), building the env takes 157 s (scene compile and
  mjx.put_model per task).
- The batched collision was not taken from the pin to mujoco 4.0 (2026-12-13) to commit f86c686
  (2026-12-15): every figure above the next line is of MJX's own function per mesh pair.
- Since f86c686 (2-core CPU, alone): 117 tasks, batch 64, `python -m envs.bench --tasks procedural
  --batches 64 --steps 32`: step compile 34 s (136 s before), 432 physics steps/s (387 before).
- Face-axis broad phase (f96a107; 2-core CPU, alone, same command): 16 of the 48 pairs to the
  SAT (the default, 4 per plug piece slot) 948 physics steps/s, all 48: 441; at most 7 pairs
  within their margin per env and step on the procedural set, 15 on 01053 (envs.pair_count).
- SAT only on the batch's touching pairs (5da0838; same command, on a CPU that ran f96a107's code
  at 549): 1,505 physics steps/s; on an H200, batch 16384: 773k physics steps/s (the H100 ran
  e9bdade at 303k at 8192). Mean pairs within their margin an env: 1.22 scripted, 0.36 random.
- One SAT slot an env instead of four (2026-12-18, 2-core CPU, batch 128, random actions):
  4,409 physics steps/s against 2,872 (0.5 slots: 4,580); scripted table of the 117 procedural
  tasks, batch 117: 222 s against 287 s wall, the same rate on every task.
- AutoMate: one task an env compiles in about 1-13 min on the CPU before f86c686 (2 x 12 pieces
  to 15 x 32: one SAT program per pair); ten tasks in one env ran out of 24 GB compiling. The
  layout pads every task to the set's largest piece counts (up to 16 x 32 = 512 pairs), so one
  compile serves a set, at the SAT cost of its largest task for every env; group tasks by piece
  count to limit that.
"""

STATE_OBS_SIZE = 28
PRIVILEGED_OBS_SIZE = 44


def default_config() -> ml_collections.ConfigDict:
    cfg = ml_collections.ConfigDict()
    cfg.impl = "jax"  # MJX implementation; "warp" needs warp-lang (not used here)
    cfg.ctrl_dt = 1.0 / 60.0
    cfg.sim_dt = 1.0 / 240.0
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
            start_height=(0.0, 0.02),  # m above first contact
            lateral_noise=0.01,  # m, +- this per axis
            # Curriculum knob: the plug starts this fraction of its insertion depth inside the
            # socket (then without lateral noise); 0 = from first contact upwards.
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


# ----------------------------------------------------------------------------- per-task data


class TaskData(struct.PyTreeNode):
    """Per-task arrays, stacked over the env's tasks along axis 0 (T)."""

    grasp_pos: jax.Array  # (T, 3) fingertip in the plug frame
    grasp_quat: jax.Array  # (T, 4)
    insertion_depth: jax.Array  # (T,)
    clearance: jax.Array  # (T,)
    grasp_half_width: jax.Array  # (T,) finger opening at the grasp, m
    keypoints: jax.Array  # (T, K, 3) along the plug axis, plug frame
    surface_points: jax.Array  # (T, N, 3) on the plug surface, plug frame
    # (T,) height of the socket frame above the table, m: 0 unless a piece of the assembly
    # reaches below the socket frame's base (AutoMate 00471's plug, 3.1 mm), which would then
    # rest on the table short of full insertion.
    socket_lift: jax.Array
    # AutoMate reward ("automate" mode; one-element placeholders otherwise): the plug's SDF
    # grid in the plug frame, its surface samples, and reversed demo fingertip paths relative
    # to the goal in the socket frame.
    sdf_grid: jax.Array  # (T, R, R, R)
    sdf_origin: jax.Array  # (T, 3)
    sdf_spacing: jax.Array  # (T, 3)
    sdf_points: jax.Array  # (T, N, 3) plug frame
    demo_paths: jax.Array  # (T, D, L, 3)


def _quat_np(q):
    return np.asarray(q, dtype=np.float64) / np.linalg.norm(q)


def _rotate_np(q, v):
    w, u = q[0], q[1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _grasp_half_width(task: Task) -> float:
    """Half the plug width between the pads: max |y| near the pads, in the fingertip frame."""
    gpos, gquat = np.asarray(task.grasp_pose[:3]), _quat_np(task.grasp_pose[3:])
    inv = gquat * np.array([1.0, -1.0, -1.0, -1.0])
    verts = np.concatenate(task.plug_pieces, axis=0)
    local = np.stack([_rotate_np(inv, v - gpos) for v in verts])
    near = np.abs(local[:, 2]) < 0.009  # the pads' half height
    sel = local[near] if near.any() else local
    return float(np.abs(sel[:, 1]).max())


def _automate_arrays(task: Task, config) -> dict:
    """The SDF grid, SDF samples and demo paths of the "automate" reward (placeholders in the
    other modes)."""
    ac = config.reward_automate
    if rewards.canonical_mode(config.reward_mode) != "automate":
        return dict(
            sdf_grid=np.zeros((2, 2, 2), np.float32),
            sdf_origin=np.zeros(3, np.float32),
            sdf_spacing=np.ones(3, np.float32),
            sdf_points=np.zeros((1, 3), np.float32),
            demo_paths=np.zeros((1, 2, 3), np.float32),
        )
    grid, origin, spacing = rewards.sdf_grid(
        task.plug_mesh, task.plug_pieces, ac.sdf_resolution, ac.sdf_margin
    )
    points, _ = _sample_surface(task.plug_mesh, ac.sdf_points, np.random.default_rng(1))
    from envs import disassembly  # it imports this module

    if ac.demo_dir:
        data = disassembly.load_disassembly(f"{ac.demo_dir}/{task.id}.npz")
        demos = rewards.recorded_demo_paths(data, ac.num_demos)
    else:
        demos = rewards.planned_demo_paths(
            task.insertion_depth, ac.num_demos, ac.demo_seed, disassembly.default_config()
        )
    return dict(
        sdf_grid=grid,
        sdf_origin=origin,
        sdf_spacing=spacing,
        sdf_points=points.astype(np.float32),
        demo_paths=demos.astype(np.float32),
    )


def _task_arrays(task: Task, config) -> dict:
    verts = np.concatenate(task.plug_pieces, axis=0)
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    lowest = min(float(lo[2]), min(float(np.min(p[:, 2])) for p in task.socket_pieces))
    centre = 0.5 * (lo + hi)
    zs = np.linspace(lo[2], hi[2], config.num_keypoints)
    keypoints = np.stack([np.full_like(zs, centre[0]), np.full_like(zs, centre[1]), zs], axis=1)
    rng = np.random.default_rng(0)
    points, _ = _sample_surface(task.plug_mesh, config.num_surface_points, rng)
    return dict(
        grasp_pos=np.asarray(task.grasp_pose[:3], np.float32),
        grasp_quat=_quat_np(task.grasp_pose[3:]).astype(np.float32),
        insertion_depth=np.float32(task.insertion_depth),
        clearance=np.float32(task.clearance),
        grasp_half_width=np.float32(_grasp_half_width(task)),
        keypoints=keypoints.astype(np.float32),
        surface_points=points.astype(np.float32),
        socket_lift=np.float32(max(0.0, -lowest)),
        **_automate_arrays(task, config),
    )


def _sample_surface(mesh, count, rng):
    """`count` area-weighted surface points of a trimesh, deterministic for a given rng."""
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    tri = np.asarray(mesh.triangles)[faces]
    u, v = rng.random((2, count))
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return pts, faces


# ----------------------------------------------------------------------------- model bank


class ModelBank:
    """One mjx.Model per task, stored as a shared model plus the leaves that differ, stacked."""

    def __init__(self, models: Sequence[mjx.Model]):
        models = _pad_convex([_without_degenerate_faces(m) for m in models])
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


def _pad_convex(models: Sequence[mjx.Model], by_body: bool = True) -> list[mjx.Model]:
    """Pads every mesh's convex data to the largest shape among the meshes of the same body in
    all `models` (repeating entries), so every task has one structure and envs/scene.py's
    batched_collision can stack the meshes of each side of the plug-socket pairs. With
    `by_body=False` every mesh gets the one largest shape (what the env did before; kept for the
    test that both give the same contacts). The models share one scene layout, so the mesh ->
    body map of the first holds for all.

    Padding per body rather than to one shape for all meshes keeps the socket's small pieces
    small: the separating-axis test costs plug edges x socket edges, and one shared shape made
    every 12-edge socket piece pay for the 40 edges of the largest plug piece.
    Repeated vertices, faces (with their normals) and edges change no support function, no
    separating-axis maximum and no contact face choice; MJX itself pads faces this way.
    """
    bodies = _mesh_bodies(models[0]) if by_body else {}
    size: dict[int, tuple[int, int, int, int]] = {}
    for model in models:
        for mesh_id, c in enumerate(model._impl.mesh_convex):
            body = bodies.get(mesh_id, -1)
            shape = (c.vert.shape[0], c.face.shape[0], c.face.shape[1], c.edge.shape[0])
            size[body] = tuple(max(a, b) for a, b in zip(size.get(body, shape), shape, strict=True))

    def pad(model: mjx.Model) -> mjx.Model:
        convex = []
        for mesh_id, mesh in enumerate(model._impl.mesh_convex):
            nvert, nface, width, nedge = size[bodies.get(mesh_id, -1)]
            face = _repeat_last(mesh.face, width, axis=1)
            convex.append(
                mesh.replace(
                    vert=_repeat_last(mesh.vert, nvert, 0),
                    face=_repeat_last(face, nface, 0),
                    face_normal=_repeat_last(mesh.face_normal, nface, 0),
                    edge=_repeat_last(mesh.edge, nedge, 0),
                    edge_face_normal=_repeat_last(mesh.edge_face_normal, nedge, 0),
                )
            )
        return model.replace(_impl=model._impl.replace(mesh_convex=tuple(convex)))

    return [pad(model) for model in models]


def _without_degenerate_faces(model: mjx.Model) -> mjx.Model:
    """`model` whose convex meshes have no face or edge with a non-finite normal.

    MJX takes a face's normal from the cross product of two of its edges at its first vertex
    (mjx/_src/mesh.py); a face polygon with fewer than three distinct vertices there (seen on
    decomposed AutoMate pieces: 00320's socket_piece3 has two) gets 0/0, a NaN normal, and a
    separating-axis test that meets it returns NaN contacts: the physics went NaN mid-insertion
    in 5 of 8 scripted episodes of 00320. Such a face has no area and so no separating axis; it
    and any edge with a NaN adjacent normal become copies of the mesh's first sound one, which,
    like the padding, changes no support function, SAT maximum or contact face.
    """
    convex, changed = [], False
    for mesh_id, mesh in enumerate(model._impl.mesh_convex):
        sound_face = np.isfinite(np.asarray(mesh.face_normal)).all(axis=1)
        efn = np.asarray(mesh.edge_face_normal)
        sound_edge = np.isfinite(efn.reshape(efn.shape[0], -1)).all(axis=1)
        if sound_face.all() and sound_edge.all():
            convex.append(mesh)
            continue
        if not sound_face.any() or (sound_edge.size and not sound_edge.any()):
            raise SrsaError(
                f"mesh {mesh_id}: no face or edge of its convex hull has a finite normal "
                "(a degenerate piece: check the task's decomposition)"
            )
        faces = np.where(sound_face, np.arange(sound_face.size), np.argmax(sound_face))
        edges = np.arange(sound_edge.size)
        if sound_edge.size:
            edges = np.where(sound_edge, edges, np.argmax(sound_edge))
        convex.append(
            mesh.replace(
                face=jnp.asarray(mesh.face)[faces],
                face_normal=jnp.asarray(mesh.face_normal)[faces],
                edge=jnp.asarray(mesh.edge)[edges],
                edge_face_normal=jnp.asarray(mesh.edge_face_normal)[edges],
            )
        )
        changed = True
    if not changed:
        return model
    return model.replace(_impl=model._impl.replace(mesh_convex=tuple(convex)))


def _repeat_last(x, size, axis):
    x = jnp.asarray(x)
    n = x.shape[axis]
    if n == size:
        return x
    last = jnp.take(x, jnp.array([n - 1]), axis=axis)
    reps = [1] * x.ndim
    reps[axis] = size - n
    return jnp.concatenate([x, jnp.tile(last, reps)], axis=axis)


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
                scene.erode_socket(mjx.put_model(mm, impl=config.impl), socket_geoms, depths)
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
        arrays = [_task_arrays(t, config) for t in self.tasks]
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

    def reset_task(
        self, rng: jax.Array, task_index: jax.Array, curriculum_band: jax.Array | None = None
    ) -> State:
        """A fresh episode of task `task_index` (an int index into `task_ids`); with
        config.curriculum.enabled the plug starts in `curriculum_band` (2,) (None: the config's
        initial band), which info["curriculum_band"] carries on."""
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
        rise = (1.0 - inserted) * td.insertion_depth + (height if inserted == 0.0 else 0.0)
        lateral = jax.random.uniform(
            lateral_rng, (2,), minval=-cfg.lateral_noise, maxval=cfg.lateral_noise
        ) * (1.0 if inserted == 0.0 else 0.0)
        if curriculum.enabled:
            rise = rewards.curriculum_start_height(
                jax.random.fold_in(height_rng, 1), band, td.insertion_depth, curriculum.freespace
            )
            lateral = jax.random.uniform(
                lateral_rng, (2,), minval=-cfg.lateral_noise, maxval=cfg.lateral_noise
            ) * (rise >= td.insertion_depth)
        plug_in_socket = jnp.array([lateral[0], lateral[1], rise])
        plug_pos = socket_pos + ctl.quat_rotate(socket_quat, plug_in_socket)
        plug_quat = socket_quat
        tip_pos, tip_quat = ctl.pose_mul(plug_pos, plug_quat, td.grasp_pos, td.grasp_quat)

        d = mjx.make_data(self.bank.base)
        d = d.replace(
            mocap_pos=d.mocap_pos.at[self.index.socket_mocap].set(socket_pos),
            mocap_quat=d.mocap_quat.at[self.index.socket_mocap].set(socket_quat),
        )
        arm_q = self._solve_ik(m, d, tip_pos, tip_quat)
        d = d.replace(qpos=d.qpos.at[:7].set(arm_q))
        d = mjx.kinematics(m, d)
        ft_pos, ft_quat = ctl.fingertip_pose(d, self.index.robot)
        # Plug placed in the achieved grasp: plug = fingertip * grasp^-1.
        inv_pos, inv_quat = ctl.pose_inv(td.grasp_pos, td.grasp_quat)
        plug_pos, plug_quat = ctl.pose_mul(ft_pos, ft_quat, inv_pos, inv_quat)
        qp = self.index.plug_qpos
        qpos = d.qpos.at[qp : qp + 3].set(plug_pos).at[qp + 3 : qp + 7].set(plug_quat)
        qpos = qpos.at[7:9].set(td.grasp_half_width)
        d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel))

        ctrl_fn = self._ctrl_fn(ft_pos, ft_quat, td.grasp_half_width)

        def settle(d, _):
            return ctl.physics_substep(m, d, ctrl_fn, self.constraint_solve), None

        if self.settle_substeps > 0:
            d, _ = jax.lax.scan(settle, d, None, length=self.settle_substeps)
        d = mjx.kinematics(m, d)
        d = mjx.com_pos(m, d)

        goal_pos, goal_quat = ctl.pose_mul(socket_pos, socket_quat, td.grasp_pos, td.grasp_quat)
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
        target_quat = ctl.quat_mul(
            ctl.quat_from_axis_angle(cfg.action_scale_rot * action[3:]), ft_quat
        )
        ctrl_fn = self._ctrl_fn(target_pos, target_quat, td.grasp_half_width)

        def substep(d, _):
            return ctl.physics_substep(m, d, ctrl_fn, self.constraint_solve), None

        d, _ = jax.lax.scan(substep, d, None, length=self.n_substeps)
        # Kinematics of the new state (mjx.step leaves positions of the substep's start).
        d = mjx.kinematics(m, d)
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
        goal_pos, goal_quat = ctl.pose_mul(socket_pos, socket_quat, td.grasp_pos, td.grasp_quat)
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
            dd = mjx.kinematics(m, dd)
            dd = mjx.com_pos(m, dd)
            pos, quat = ctl.fingertip_pose(dd, self.index.robot)
            err = jnp.concatenate([tip_pos - pos, ctl.rotation_error(tip_quat, quat)])
            jac = ctl.fingertip_jacobian(m, dd, self.index.robot)
            dq = jac.T @ jnp.linalg.solve(jac @ jac.T + lam2 * jnp.eye(6), err)
            return jnp.clip(q + dq, lower, upper), None

        q0 = jnp.asarray(panda.NOMINAL_QPOS, dtype=jnp.float32)
        q, _ = jax.lax.scan(body, q0, None, length=cfg.ik_iterations)
        return q

    def _tip_in_goal_frame(self, d, info) -> jax.Array:
        """Fingertip position relative to the goal fingertip, socket axes; (3,)."""
        ft_pos, _ = ctl.fingertip_pose(d, self.index.robot)
        return ctl.quat_rotate(ctl.quat_conj(info["socket_quat"]), ft_pos - info["goal_pos"])

    def _automate_reward(self, d, info, td, success, at_limit):
        """AutoMate's reward terms (envs/rewards.py): info with the fingertip window moved on,
        unscaled terms and scaled terms."""
        ac = self._config.reward_automate
        plug_pos, plug_quat = self.plug_pose(d)
        # The plug's samples at its pose, in the frame of the plug placed at the goal (the
        # socket frame: the assembled plug pose is the identity there).
        world = plug_pos + ctl.quat_rotate(plug_quat[None], td.sdf_points)
        s_quat = info["socket_quat"]
        local = ctl.quat_rotate(ctl.quat_conj(s_quat)[None], world - info["socket_pos"])
        sdf = rewards.sdf_reward(
            rewards.interpolate_sdf(td.sdf_grid, td.sdf_origin, td.sdf_spacing, local),
            ac.sdf_epsilon,
        )
        tip = self._tip_in_goal_frame(d, info)
        window = rewards.push_window(info["fingertip_window"], tip)
        imitation = rewards.imitation_reward(window, td.demo_paths, ac.gamma)
        contact = d._impl.contact
        penetration = rewards.contact_penetration(
            contact.dist,
            contact.includemargin,
            contact.geom,
            self.is_plug_geom,
            self.is_socket_geom,
        )
        scale = rewards.interpenetration_scale(penetration, ac.interpen_threshold)
        if ac.envelope_tolerance > 0:
            scale = scale * rewards.envelope_mask(td.demo_paths, tip, ac.envelope_tolerance)
        scale = scale * rewards.curriculum_reward_scale(info["curriculum_band"])
        terms = {"sdf": sdf, "imitation": imitation, "interpenetration": penetration}
        scaled = {
            "sdf": ac.sdf_scale * sdf * scale,
            "imitation": ac.imitation_scale * imitation * scale,
            "success": rewards.success_bonus(success, at_limit, ac.success_bonus),
        }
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
        rel = ctl.quat_rotate(ctl.quat_conj(s_quat), plug_pos - s_pos)
        tolerances = success_tolerances(cfg.success, td.insertion_depth, td.clearance)
        lateral = jnp.linalg.norm(rel[:2])
        success = tolerances.holds(rel[2], lateral).astype(jnp.float32)

        def world(points, pos, quat):
            return pos + ctl.quat_rotate(quat[None], points)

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
        ft_quat = ctl.canonical_quat(ft_quat, ctl.FINGERTIP_DOWN_QUAT)
        goal_pos = info["goal_pos"]
        goal_quat = ctl.canonical_quat(info["goal_quat"], ctl.FINGERTIP_DOWN_QUAT)
        rel_quat = ctl.canonical_quat(ctl.quat_mul(ctl.quat_conj(goal_quat), ft_quat))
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
                ctl.canonical_quat(plug_quat),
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
