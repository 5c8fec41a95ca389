"""AutoMate's dense reward, its curriculum and the once-an-episode sparse reward, as pure functions.

Reward modes of the insertion env (config.reward_mode):
- "keypoint" (alias "dense", the earlier name): Factory-style keypoint squashes, surface term and a
  per-step success term (envs/insertion.py).
- "automate": sdf_scale x SDF term + imitation_scale x imitation term, both times the
  interpenetration scale and the demo-envelope mask, times the curriculum scale, plus
  success_bonus at the last step of a successful episode (REFERENCES.md, AutoMate).
- "sparse": the success scale once, at the step the latched success first holds, so an
  episode's return is its success.

The SDF of the plug is precomputed per task on a voxel grid in the plug frame (`sdf_grid`) and
trilinearly interpolated; queries outside the grid add their distance to the grid's box. The
interpenetration is the deepest plug-socket contact of the physics itself (the pieces MJX
collides), not a mesh query.
"""

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import trimesh
from scipy.spatial import cKDTree

from envs import disassembly_plan, pose, soft_dtw

REWARD_MODES = ("keypoint", "automate", "sparse")
_ALIASES = {"dense": "keypoint"}


def canonical_mode(mode: str) -> str:
    """The reward mode `mode` names ("dense" is the keypoint reward); ValueError if unknown."""
    mode = _ALIASES.get(mode, mode)
    if mode not in REWARD_MODES:
        raise ValueError(f"reward_mode={mode!r}; use one of {REWARD_MODES} (or 'dense')")
    return mode


def default_automate_config() -> ml_collections.ConfigDict:
    """Scales and settings of the "automate" reward."""
    return ml_collections.ConfigDict(
        dict(
            sdf_scale=10.0,
            imitation_scale=10.0,
            success_bonus=10.0,  # at the last step of an episode that succeeded
            sdf_points=1000,  # plug surface samples
            sdf_resolution=40,  # grid points per axis
            sdf_margin=0.01,  # m of grid around the plug's bounds
            sdf_epsilon=1e-4,  # m added to the mean outside distance before the log
            window=10,  # fingertip positions matched against the demos
            gamma=0.01,  # soft-DTW smoothing
            num_demos=16,
            # Folder of `srsa disassembly` recordings (<task>.npz); empty: the scripted
            # disassembly plan's waypoint paths (envs/disassembly_plan.py) stand in.
            demo_dir="",
            demo_seed=0,
            # m around the demos' xy spread at the nearest demo step (the reset's lateral
            # noise is 1 cm a side, so a fresh start stays inside); <= 0: no mask.
            envelope_tolerance=0.02,
            interpen_threshold=0.001,  # m: deeper than this, the dense terms pay nothing
        )
    )


def default_curriculum_config() -> ml_collections.ConfigDict:
    """AutoMate's sampling-based curriculum over the plug's start height.

    Heights are fractions of the task's range: 0 is the assembled pose, 1 is the insertion depth
    plus `freespace` above it. The start height is uniform in the band (lo, hi); lateral noise
    applies only to starts at or above the insertion depth."""
    return ml_collections.ConfigDict(
        dict(
            enabled=False,
            freespace=0.01,  # m above the insertion depth at fraction 1
            band=(0.0, 1.0),  # the band of a fresh env
            steps=10,  # stages from 0 to 1: lo rises 1/steps, falls half that
            raise_above=0.8,
            lower_below=0.5,
        )
    )


# ----------------------------------------------------------------------------- per-task arrays


def sample_surface(mesh: trimesh.Trimesh, count: int, rng: np.random.Generator):
    """`count` area-weighted surface points (count, 3) of a trimesh and their face ids,
    deterministic for a given rng."""
    areas = np.asarray(mesh.area_faces, dtype=np.float64)
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    tri = np.asarray(mesh.triangles)[faces]
    u, v = rng.random((2, count))
    flip = u + v > 1.0
    u, v = np.where(flip, 1.0 - u, u), np.where(flip, 1.0 - v, v)
    pts = tri[:, 0] + u[:, None] * (tri[:, 1] - tri[:, 0]) + v[:, None] * (tri[:, 2] - tri[:, 0])
    return pts, faces


def automate_placeholder_arrays() -> dict:
    """One-element stand-ins for automate_task_arrays' arrays in the other reward modes."""
    return dict(
        sdf_grid=np.zeros((2, 2, 2), np.float32),
        sdf_origin=np.zeros(3, np.float32),
        sdf_spacing=np.ones(3, np.float32),
        sdf_points=np.zeros((1, 3), np.float32),
        demo_paths=np.zeros((1, 2, 3), np.float32),
    )


def automate_task_arrays(
    plug_mesh: trimesh.Trimesh,
    plug_pieces,
    insertion_depth: float,
    config: ml_collections.ConfigDict,
    demo_file: str | None = None,
) -> dict:
    """One task's arrays of the "automate" reward (config: default_automate_config()): the
    plug's SDF grid (sdf_grid, sdf_origin, sdf_spacing) and surface samples (sdf_points) in the
    plug frame, and reversed demo fingertip paths (demo_paths) relative to the goal in the socket
    frame: the recorded disassembly `demo_file` (.npz) if given, else the planned ones."""
    grid, origin, spacing = sdf_grid(
        plug_mesh, plug_pieces, config.sdf_resolution, config.sdf_margin
    )
    points, _ = sample_surface(plug_mesh, config.sdf_points, np.random.default_rng(1))
    if demo_file:
        demos = recorded_demo_paths(disassembly_plan.load_disassembly(demo_file), config.num_demos)
    else:
        demos = planned_demo_paths(
            insertion_depth, config.num_demos, config.demo_seed, disassembly_plan.plan_config()
        )
    return dict(
        sdf_grid=grid,
        sdf_origin=origin,
        sdf_spacing=spacing,
        sdf_points=points.astype(np.float32),
        demo_paths=demos.astype(np.float32),
    )


# ----------------------------------------------------------------------------- SDF term


def sdf_grid(
    mesh: trimesh.Trimesh, pieces, resolution: int, margin: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance (m, negative inside) of `mesh` on a regular grid over its bounds plus
    `margin`: values (R, R, R), origin (3,), spacing (3,).

    Distance: exact to the mesh's triangles, among those of the 8 nearest dense surface samples
    of each grid point. Sign: inside any of the convex `pieces` ((V, 3) vertex arrays), which
    need no watertight mesh."""
    lo, hi = mesh.bounds[0] - margin, mesh.bounds[1] + margin
    spacing = (hi - lo) / (resolution - 1)
    axes = [lo[k] + spacing[k] * np.arange(resolution) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    count = int(np.clip(4.0 * mesh.area / (3e-4) ** 2, 20_000, 400_000))
    samples, faces = trimesh.sample.sample_surface(mesh, count, seed=seed)
    _, idx = cKDTree(samples).query(grid, k=8)
    tri = np.asarray(mesh.triangles)[faces[idx].ravel()]
    closest = trimesh.triangles.closest_point(tri, np.repeat(grid, 8, axis=0))
    dist = np.linalg.norm(closest - np.repeat(grid, 8, axis=0), axis=1).reshape(-1, 8).min(1)
    inside = np.zeros(len(grid), bool)
    for piece in pieces:
        hull = trimesh.convex.convex_hull(np.asarray(piece))
        inside |= (
            grid @ hull.face_normals.T - np.sum(hull.face_normals * hull.triangles[:, 0], axis=1)
            <= 0.0
        ).all(axis=1)
    values = np.where(inside, -dist, dist).reshape((resolution,) * 3)
    return values.astype(np.float32), lo.astype(np.float32), spacing.astype(np.float32)


def interpolate_sdf(
    grid: jax.Array, origin: jax.Array, spacing: jax.Array, points: jax.Array
) -> jax.Array:
    """Trilinear SDF at points (N, 3) in the grid's frame -> (N,); grid (R, R, R), origin (3,),
    spacing (3,). Outside the grid: the value at the nearest point of its box plus the distance
    to it."""
    size = jnp.asarray(grid.shape, points.dtype)
    upper = origin + spacing * (size - 1.0)
    inner = jnp.clip(points, origin, upper)
    outside = jnp.linalg.norm(points - inner, axis=-1)
    u = (inner - origin) / spacing
    i0 = jnp.clip(jnp.floor(u), 0, size - 2).astype(jnp.int32)
    f = u - i0
    value = 0.0
    for corner in range(8):
        bits = jnp.array([(corner >> k) & 1 for k in range(3)], jnp.int32)
        idx = i0 + bits
        weight = jnp.prod(jnp.where(bits == 1, f, 1.0 - f), axis=-1)
        value = value + weight * grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    return value + outside


def sdf_reward(outside_distances: jax.Array, epsilon: float) -> jax.Array:
    """-log(mean outside distance + epsilon): SDF values (N,) of the plug's surface samples
    against the plug at the goal, negatives (inside) counting 0; a scalar."""
    return -jnp.log(jnp.mean(jnp.maximum(outside_distances, 0.0)) + epsilon)


# ----------------------------------------------------------------------------- imitation term


def nearest_demo_step(demos: jax.Array, position: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(demo index, step index) of the demo point nearest to position (3,); demos (D, L, 3)."""
    d2 = jnp.sum((demos - position) ** 2, axis=-1)
    flat = jnp.argmin(d2.reshape(-1))
    return flat // demos.shape[1], flat % demos.shape[1]


def imitation_reward(window: jax.Array, demos: jax.Array, gamma: float) -> jax.Array:
    """(1 - tanh(soft-DTW)) x (1 - s / L) of a window of fingertip positions (W, 3), oldest
    first, against the nearest segment of the demos (D, L, 3), reversed (step L - 1 at the
    goal), all relative to the goal; a scalar.

    The segment runs on the demo nearest to the window's oldest point, from that point (step s)
    up to, not including, the point of the same demo nearest to the window's newest point (two
    copies of the start point when that is the start itself); soft-DTW with squared distances.
    """
    num_steps = demos.shape[1]
    traj, start = nearest_demo_step(demos, window[0])
    demo = demos[traj]
    ahead = jnp.arange(num_steps) >= start
    d2 = jnp.where(ahead, jnp.sum((demo - window[-1]) ** 2, axis=-1), jnp.inf)
    length = jnp.argmin(d2) - start
    # The demo from its start step on, its last point repeated past the end.
    segment = demo[jnp.clip(start + jnp.arange(num_steps), 0, num_steps - 1)]
    segment = segment.at[1].set(jnp.where(length == 0, segment[0], segment[1]))
    length = jnp.maximum(length, 1) + (length == 0)
    prefixes = soft_dtw.soft_dtw_prefixes(soft_dtw.squared_distances(window, segment), gamma)
    value = prefixes[length - 1]
    return (1.0 - jnp.tanh(value)) * (1.0 - start / num_steps)


def envelope_mask(demos: jax.Array, position: jax.Array, tolerance: float) -> jax.Array:
    """1 where position (3,) lies within `tolerance` of the demos' xy range at the demo step
    nearest to it, else 0; demos (D, L, 3)."""
    _, step = nearest_demo_step(demos, position)
    at_step = demos[:, step, :2]
    lo, hi = at_step.min(axis=0) - tolerance, at_step.max(axis=0) + tolerance
    return jnp.all((position[:2] > lo) & (position[:2] < hi)).astype(jnp.float32)


def push_window(window: jax.Array, position: jax.Array) -> jax.Array:
    """The window (W, 3) with its oldest position dropped and `position` (3,) appended."""
    return jnp.concatenate([window[1:], position[None]], axis=0)


def planned_demo_paths(
    insertion_depth: float, num: int, seed: int, disassembly_cfg: ml_collections.ConfigDict
) -> np.ndarray:
    """Reversed fingertip paths (num, L, 3) of the scripted disassembly plan, relative to the
    assembled fingertip: the waypoints (envs/disassembly_plan.py) a recorded demo follows, without
    the controller's lag. Step 0 is the far end, step L - 1 the goal."""
    start = jnp.zeros(3)
    quat = jnp.array([1.0, 0.0, 0.0, 0.0])
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    steps = jnp.arange(-1, disassembly_cfg.steps - 1, dtype=jnp.float32)

    def path(key):
        plan = disassembly_plan.sample_plan(
            key, start, quat, jnp.float32(insertion_depth), disassembly_cfg
        )
        return jax.vmap(lambda t: disassembly_plan.waypoint(plan, t, disassembly_cfg)[0])(steps)

    return np.asarray(jax.vmap(path)(keys))[:, ::-1]


def recorded_demo_paths(data: dict, num: int) -> np.ndarray:
    """Reversed fingertip paths (num, T, 3) of recorded disassembly demos
    (envs.disassembly_plan.load_disassembly), in the socket frame relative to each demo's first
    (assembled) fingertip position; demos repeat when fewer than `num` were recorded."""
    pos = np.asarray(data["fingertip_pos"], np.float64)
    socket_quat = np.asarray(data["socket_pose"], np.float64)[:, 3:]
    pick = np.arange(num) % len(pos)
    rel = pos[pick] - pos[pick, :1]
    w, u = socket_quat[pick, :1, None], -socket_quat[pick, None, 1:]  # conjugate
    t = 2.0 * np.cross(u, rel)
    local = rel + w * t + np.cross(u, t)
    return local[:, ::-1].astype(np.float32)


# ----------------------------------------------------------------------------- the reward


def automate_reward(
    config: ml_collections.ConfigDict,
    task,
    plug_pos: jax.Array,
    plug_quat: jax.Array,
    socket_pos: jax.Array,
    socket_quat: jax.Array,
    tip: jax.Array,
    window: jax.Array,
    curriculum_band: jax.Array,
    contact,
    is_plug: jax.Array,
    is_socket: jax.Array,
    success: jax.Array,
    last_step: jax.Array,
) -> tuple[jax.Array, dict, dict]:
    """AutoMate's reward of one step (config: default_automate_config()): the fingertip window
    (W, 3) moved on by `tip` (3,), the unscaled terms (sdf, imitation, interpenetration) and the
    scaled ones (sdf, imitation, success).

    task: the task's automate_task_arrays (attributes sdf_grid, sdf_origin, sdf_spacing,
    sdf_points, demo_paths); plug and socket poses in the world; tip: the fingertip relative to
    the goal fingertip in socket axes; contact: the physics' contacts (dist, includemargin,
    geom); is_plug, is_socket (G,) over geoms; success: latched; last_step: 1 at the episode's
    last step.
    """
    # The plug's samples at its pose, in the frame of the plug placed at the goal (the socket
    # frame: the assembled plug pose is the identity there).
    world = plug_pos + pose.quat_rotate(plug_quat[None], task.sdf_points)
    local = pose.quat_rotate(pose.quat_conj(socket_quat)[None], world - socket_pos)
    sdf = sdf_reward(
        interpolate_sdf(task.sdf_grid, task.sdf_origin, task.sdf_spacing, local),
        config.sdf_epsilon,
    )
    window = push_window(window, tip)
    imitation = imitation_reward(window, task.demo_paths, config.gamma)
    penetration = contact_penetration(
        contact.dist, contact.includemargin, contact.geom, is_plug, is_socket
    )
    scale = interpenetration_scale(penetration, config.interpen_threshold)
    if config.envelope_tolerance > 0:
        scale = scale * envelope_mask(task.demo_paths, tip, config.envelope_tolerance)
    scale = scale * curriculum_reward_scale(curriculum_band)
    terms = {"sdf": sdf, "imitation": imitation, "interpenetration": penetration}
    scaled = {
        "sdf": config.sdf_scale * sdf * scale,
        "imitation": config.imitation_scale * imitation * scale,
        "success": success_bonus(success, last_step, config.success_bonus),
    }
    return window, terms, scaled


# ----------------------------------------------------------------------------- scales, bonus


def constraint_depth(dist: jax.Array, includemargin: jax.Array) -> jax.Array:
    """How deep each contact (any shape) penetrates, m >= 0: its constraint's depth,
    includemargin - dist (an eroded socket piece's margin is negative, so its depth counts
    from the eroded surface)."""
    return jnp.maximum(includemargin - dist, 0.0)


def contact_penetration(
    dist: jax.Array,
    includemargin: jax.Array,
    geom: jax.Array,
    is_plug: jax.Array,
    is_socket: jax.Array,
) -> jax.Array:
    """Deepest plug-socket penetration (m, >= 0) among contacts: dist (C,), includemargin (C,),
    geom (C, 2) geom ids; is_plug, is_socket (G,) booleans over geoms; each contact's depth
    as constraint_depth."""
    g0, g1 = geom[:, 0], geom[:, 1]
    pair = (is_plug[g0] & is_socket[g1]) | (is_socket[g0] & is_plug[g1])
    return jnp.max(jnp.where(pair, constraint_depth(dist, includemargin), 0.0), initial=0.0)


def interpenetration_scale(penetration: jax.Array, threshold: float) -> jax.Array:
    """1 - tanh(penetration / threshold) up to the threshold, 0 beyond it."""
    return jnp.where(penetration > threshold, 0.0, 1.0 - jnp.tanh(penetration / threshold))


def success_bonus(success: jax.Array, last_step: jax.Array, bonus: float) -> jax.Array:
    """`bonus` at the last step of an episode whose latched success holds, else 0."""
    return bonus * success * last_step


def first_success(success: jax.Array, previous: jax.Array) -> jax.Array:
    """1 at the step the latched success first holds (previous latched value 0), else 0."""
    return success * (1.0 - previous)


# ----------------------------------------------------------------------------- curriculum


def curriculum_update(
    band: jax.Array, success_rate: jax.Array, config: ml_collections.ConfigDict
) -> jax.Array:
    """AutoMate's rule on the start-height band (..., 2) = (lo, hi) fractions: lo rises by
    1/steps when success_rate (...) exceeds raise_above, falls by half that below
    lower_below, and stays within [0, hi]."""
    band = jnp.asarray(band, jnp.float32)
    lo, hi = band[..., 0], band[..., 1]
    step = 1.0 / config.steps
    delta = jnp.where(
        success_rate > config.raise_above,
        step,
        jnp.where(success_rate < config.lower_below, -0.5 * step, 0.0),
    )
    return jnp.stack([jnp.clip(lo + delta, 0.0, hi), hi], axis=-1)


@dataclasses.dataclass(frozen=True)
class Curriculum:
    """The curriculum an env offers its trainer: each member's band starts at `initial_band`
    and moves by `update` with that member's training success."""

    config: ml_collections.ConfigDict

    @property
    def initial_band(self) -> tuple[float, float]:
        return tuple(float(x) for x in self.config.band)

    def update(self, band: jax.Array, success_rate: jax.Array) -> jax.Array:
        return curriculum_update(band, success_rate, self.config)


def curriculum_reward_scale(band: jax.Array) -> jax.Array:
    """AutoMate's reward scale of a curriculum stage: 1 + lo, from 1 (easiest) to 2."""
    return 1.0 + band[..., 0]


def curriculum_start_height(
    rng: jax.Array, band: jax.Array, insertion_depth: jax.Array, freespace: float
) -> jax.Array:
    """Start height (m above the assembled pose), uniform in the band scaled to
    [0, insertion depth + freespace]."""
    fraction = jax.random.uniform(rng, (), minval=band[0], maxval=band[1])
    return fraction * (insertion_depth + freespace)
