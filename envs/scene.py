"""MuJoCo scene of one task: table, Panda, the socket as a mocap body and the plug as a free body.

Contacts are filtered with contype/conaffinity so that only the pairs that matter exist (MJX pays
every candidate pair's full contact count): the plug's pieces have contype 1 and conaffinity 0, and
everything it may touch (socket pieces, finger pads, table) has contype 0 and conaffinity 1. So the
candidate pairs are plug piece x (socket pieces + 2 pads + table) and nothing else.

Many tasks, one structure: `SceneLayout` fixes the number of plug and socket piece slots and the
vertex count of every slot for a whole task set. A task with fewer pieces fills the spare slots with
a small cube parked 10 m away (plug spares above the plug, socket spares below the socket, so spares
never meet anything); a piece with fewer vertices is padded with interior points (midpoints between
its centroid and its vertices), which leave the hull, and so every support function, unchanged.
Every task of a set then compiles to models whose arrays have the same shapes; envs/insertion.py
stacks the arrays that differ between tasks and picks one task's per env.

Physics options (see PHYSICS_NOTES for the measurements behind them) live in the env config
(`config.sim_dt`, `config.physics`), defaulted here by `default_physics_config()`.
"""

import copy
import dataclasses
import functools
import math
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import mujoco
import numpy as np
import trimesh
from flax import struct
from mujoco import mjx

# Private MJX pieces used by batched_collision (pinned mujoco-mjx; see the section below).
from mujoco.mjx._src import collision_convex as _mjx_cc
from mujoco.mjx._src import collision_driver as _mjx_cd
from mujoco.mjx._src import math as _mjx_math
from mujoco.mjx._src import support as _mjx_support
from mujoco.mjx._src.collision_types import ConvexInfo as _ConvexInfo

from envs import panda
from srsa_jax.errors import SrsaError
from srsa_jax.tasks.base import Task

PLUG_BODY = "plug"
SOCKET_BODY = "socket"
TABLE_GEOM = "table"
PARK_DISTANCE = 10.0  # m, where spare piece slots wait
INTERFERENCE_FLOOR = 1e-6  # m; path interference below it is round-off (procedural: <= 1e-9)
_SPARE_HALF = 0.002  # m, half side of the spare cube

PHYSICS_NOTES = """How the physics options were chosen (2026-12-13, 2-core CPU shared with others).

Proxy runs in MuJoCo C (float64; same scene, same impedance controller and scripted insertion,
8 episodes a setting, round8-w12-d15-c0.50-f0.5 and round8-w8-d10-c0.30-f1), then the MJX env:
- sim_dt 1/120 (2 substeps at 60 Hz): the weld grasp let the plug sag 3-6 cm out of place under
  the controller's pushes; 0/8 inserted. sim_dt 1/240 (4 substeps): 8/8 inserted. Kept 1/240.
- Newton iterations at 1/240 (with the plug armature below): 1 -> 3/8 episodes blew up (qvel
  > 1e3) and 3/8 lost the plug; 2 (ls 4) -> 2/8 lost it; 4 (ls 8) -> 0/8. Kept 4 / 8.
- Plug free-joint armature 1e-4: without it a 20 g plug (rotational inertia ~2e-7 kg m^2) spun
  up to 447 rad/s within 3 policy steps in float32 MJX and 2/8 C episodes blew up at 4 iterations.
- Contact solimp (0.99, 0.999, 1 mm): penetration stays under 0.2 mm at the controller's 5 N
  pushes (measured min contact distance -0.1 mm); the default (0.9, 0.95) let 2/8 drift at 2 iter.
- Cone pyramidal, impratio 1, margin 0, eulerdamp off, implicitfast: the cheap MJX defaults; no
  tunnelling seen: the controller's top speed is one 5 mm action step per 1/60 s (0.3 m/s), 1.25 mm
  a substep, under the 3-4 mm walls of the procedural sockets.
- max_contact_points 32: bounds the constraint rows whatever the task set's piece pairs (48 for
  the procedural set, 4 contacts each).
- allow_path_interference (2026-12-15): with the plug on its straight insertion path, MuJoCo finds
  plug-socket penetration of up to 0.20 mm on 94 of the 100 AutoMate tasks (the decomposition's
  residual overlap; 0 on every procedural task). With stiff contacts that is a press fit: on
  01029 (0.16 mm) the scripted insertion stopped on the hole's mouth in 4/4 episodes; with the
  socket pieces' MJX margin at -0.16 mm, 4/4 went in.
- restore_clearance (2026-12-18, replaces the above): one erosion for all pieces left the piece
  that set it with no clearance at all. On 01053 (one of 10 socket pieces 0.13 mm into the path,
  the others 0.67 mm or more from it; clearance 0.59 mm) 4/8 scripted plugs stopped on that
  piece's top face at the mouth, 0.04-0.2 mm off the axis; a further 0.1 mm for all pieces still
  left 3/8 short. Eroding each piece to the task's clearance: 8/8 in (`python -m envs.diagnose`).
- Newton iterations 8 (2026-12-18): at 4, seated plugs of many-piece AutoMate tasks blew up
  under the scripted 5 N push (01053, 10 x 10 pieces: 2 of 8 thrown out of the hole at up to
  286 rad/s; 00470, 14 x 31: 3/8 NaN, 2 tilted over at 500-600 rad/s, and the socket erosion
  alone left 4 of 8 blown up); at 8 both 8/8 in and at rest (peak spin under 1.1 rad/s). The
  solver stops at its tolerance, so easy steps cost the same: the 117 procedural rates were all
  unchanged (8 episodes each, 240 s vs 222 s), random actions on the 2-core CPU 4,022 vs 3,356
  physics steps/s (batch 128; this machine's noise is about that size).
- stiffness_friction 0.5 (2026-12-18): MJX (as MuJoCo) regularises a pyramidal contact's rows by
  2 mu^2 / impratio times the normal's, so contacts soften with friction. `python -m
  envs.diagnose --tasks procedural --episodes 8 --batch 117` (the scripted insertion's episodes)
  found the deepest plug-socket penetration at the end by task friction: 0.03-0.11 mm up to
  mu 0.8, 0.46 at 1, 0.57 at 2, 4.5 at 5 and 16.7 mm at 10 (14 of 16 friction-10 tasks over 1
  mm; one plug ended 99 mm down, through socket and table, and the one-sided success test
  counted it in). Per-task impratio (mu / mu_ref)^2 for mu > mu_ref: at mu_ref 0.71 (the
  normal's regulariser) the friction-10 maximum was 1.61 mm; at 0.5 (AutoMate's friction, so
  its 100 tasks keep their physics bit for bit) 0.95 mm, every friction class <= 0.37 mm but
  friction 10. Elliptic cones instead: 0.48 mm at most, but 1.5x slower on the CPU (2,058 vs
  3,087 physics steps/s, batch 128; the table 378 s vs 227-345 s) and new physics for every
  task. Kept pyramidal with mu_ref 0.5. The stiffer walls cost tight high-friction tasks: the
  117-task scripted rate went from 98.9% to 94.6% (>= 0.3 mm clearance: 100% to 99.2%).
- line_search auto (2026-12-20): the exact line search (envs/solver.py) gave 1.86x the env's
  physics steps/s on an H200 (1,205,933 against 646,794 at batch 8192, one call), the same
  accelerations as mjx.solve within 1e-3 (tests/test_env.py), and with it the procedural
  scripted table kept 116 of 117 rates (the borderline lshape-w22-d25-c0.20-f0.8, which moves
  with float rounding, 7/8 -> 6/8; >= 0.3 mm class 659/664 as before); the seated many-piece
  AutoMate plugs held (00470, 01053, 00110, 00320 and 00410 8/8 inserted, peak spin 1.1 rad/s
  at most). On the 2-core CPU it is no faster (the solver alone 33.7 against 32.9 ms on 256
  states), so "auto" keeps MJX's zoom there and the CPU tables stand as they are.
- compact_after 3 (2026-12-21): under jax.vmap the Newton loop ran until the batch's slowest
  env stopped (a mean of 2 iterations needed, the batch's max 5-8); now every env makes up to 3
  and the unfinished ones finish in sub-batches (envs/solver.py). Same iterations per env, so
  the same physics up to float rounding; the env 1.24x faster on the 2-core CPU (batch 128,
  5,950 against 4,787 physics steps/s in one process). Not yet measured on a GPU.
"""


def default_physics_config() -> ml_collections.ConfigDict:
    """Solver options of the scene; `sim_dt` (the timestep) sits in the env config."""
    cfg = ml_collections.ConfigDict()
    cfg.solver = "newton"  # newton | cg
    cfg.iterations = 8  # 4 let many-piece AutoMate plugs blow up once seated (PHYSICS_NOTES)
    cfg.ls_iterations = 8  # 2 is 1.3x faster on the CPU but blows up seated 00470 plugs (docs)
    cfg.cone = "pyramidal"  # pyramidal | elliptic
    # The Newton iterations' line search (envs/solver.py): "zoom" is mjx.solve as it is,
    # "exact" moves to the exact minimiser along each step (1.86x on an H200, no faster on the
    # CPU), "auto" takes exact on a GPU and zoom elsewhere (PHYSICS_NOTES).
    cfg.line_search = "auto"  # auto | zoom | exact
    # Under jax.vmap the Newton loop runs until the batch's slowest env stops (a mean of 2
    # iterations needed, the batch's max 5-8: docs/benchmarks.md). compact_after > 0: every env
    # makes up to that many, then the unfinished ones finish in sub-batches of
    # ceil(compact_fraction * batch) envs; each env's iterations are the same (envs/solver.py).
    # 3: the env 1.24x faster on the 2-core CPU at batch 128 (PHYSICS_NOTES). 0: off.
    cfg.compact_after = 3
    cfg.compact_fraction = 0.125
    cfg.impratio = 1.0
    # A pyramidal cone's contact rows carry the friction: MuJoCo scales their regulariser by
    # 2 mu^2 / impratio, so a contact of friction 10 is 400x softer than one of 0.5 (plugs of
    # friction-5 and -10 tasks sank up to 17 mm through the socket floor under the scripted
    # 5 N push, one 99 mm). A task of friction mu above this gets impratio (mu / it)^2, which
    # gives its contacts the regulariser of friction `stiffness_friction` (0.5: AutoMate's
    # friction, on which the options above were tuned; tasks at or below it are unchanged).
    # 0: off.
    cfg.stiffness_friction = 0.5
    cfg.integrator = "implicitfast"
    cfg.contact_solref = (0.01, 1.0)  # timeconst, dampratio of plug contacts
    cfg.contact_solimp = (0.99, 0.999, 0.001, 0.5, 2.0)
    cfg.margin = 0.0
    # Each socket piece nearer the plug's straight insertion path than the task's clearance (a
    # convex decomposition's hulls bulge into the gap, on AutoMate parts up to 0.2 mm past the
    # plug's surface) is eroded by the difference: its plug contacts push only beyond that
    # depth, so the socket keeps at least the real part's clearance along the path
    # (`piece_clearances`; nothing changes on the procedural set). Off: the pieces as decomposed.
    cfg.restore_clearance = True
    # Contacts kept per step (the deepest), whatever the number of candidate piece pairs: bounds
    # the constraint solver's size for task sets with many pieces (-1: keep all).
    cfg.max_contact_points = 32
    # Plug-piece x socket-piece pairs that go to the exact (SAT) collision each substep: those
    # closest to touching along a face axis (`_face_separation`). By default 4 per plug piece
    # slot (16 of the procedural set's 48 pairs): a scripted or random rollout had at most 7
    # pairs within their margin on the procedural set and 15 on AutoMate 01053 (10 x 10
    # pieces), so a pair with a contact is never left out there. max_mesh_pairs > -1 sets the
    # number outright; both off (-1, 0): every pair.
    cfg.mesh_pairs_per_plug_piece = 4
    cfg.max_mesh_pairs = -1
    # Under jax.vmap over envs, the SAT runs only on the kept pairs that touch along every face
    # axis (within the margin), gathered over the whole batch into this many slots per env
    # (`_gathered`); a substep whose batch has more touching pairs runs the SAT in
    # more rounds. <= 0: every kept pair, always. Slots cost SAT work whether filled or not, and
    # 1.22 pairs an env touch under the scripted insertion, 0.36 under random actions
    # (envs.pair_count), so 1 (2026-12-18, 2-core CPU: random actions at batch 128 4,409 physics
    # steps/s against 2,872 at 4; the scripted table of the 117 procedural tasks 222 s against
    # 287, every rate the same).
    cfg.sat_pairs_per_env = 1.0
    # The face-axis gap, in turn, is worked out only for the pairs whose bounding spheres come
    # within their margin (the others cannot touch), gathered over the batch the same way into
    # this many slots per env (the sphere gap stands for the others). <= 0: every pair.
    cfg.gap_pairs_per_env = 8.0
    cfg.table_friction = 0.3
    cfg.pad_friction = 2.0
    cfg.plug_damping = 0.0  # free-joint damping of the plug
    # Free-joint armature of the plug (kg, kg m^2). A 20 g plug has ~2e-7 kg m^2 of rotational
    # inertia; against the weld and stiff contacts that made its rotation blow up in float32 MJX
    # (447 rad/s within 3 policy steps); 1e-4 slows its rotation and adds 0.1 g to its mass.
    cfg.plug_armature = 1e-4
    # "weld": the plug is held by a soft weld equality between hand and plug at the grasp pose
    # (pads do not collide); "friction": the pads squeeze the plug and friction holds it.
    cfg.grasp = "weld"
    cfg.weld_solref = (0.01, 1.0)
    cfg.weld_solimp = (0.95, 0.99, 0.001, 0.5, 2.0)
    return cfg


@dataclasses.dataclass(frozen=True)
class SceneLayout:
    """Shared piece structure of a task set: slot counts and vertices per slot."""

    plug_vertices: tuple[int, ...]  # vertex count of each plug piece slot
    socket_vertices: tuple[int, ...]

    @property
    def num_plug_pieces(self) -> int:
        return len(self.plug_vertices)

    @property
    def num_socket_pieces(self) -> int:
        return len(self.socket_vertices)


def layout_for(tasks: Sequence[Task]) -> SceneLayout:
    """The smallest layout that holds every task of `tasks`."""
    if not tasks:
        raise SrsaError("layout_for: no tasks given; pass at least one task")

    def slots(pieces_per_task):
        n = max(len(p) for p in pieces_per_task)
        counts = []
        for k in range(n):
            counts.append(max([len(p[k]) for p in pieces_per_task if k < len(p)] + [8]))
        return tuple(counts)

    return SceneLayout(
        plug_vertices=slots([t.plug_pieces for t in tasks]),
        socket_vertices=slots([t.socket_pieces for t in tasks]),
    )


def _pad_vertices(vertices: np.ndarray, count: int) -> np.ndarray:
    """(V, 3) -> (count, 3) with interior points appended; the hull is unchanged."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) > count:
        raise SrsaError(
            f"piece has {len(vertices)} vertices, slot holds {count}; rebuild the layout"
        )
    centroid = vertices.mean(axis=0)
    extra = count - len(vertices)
    reps = np.resize(np.arange(len(vertices)), extra)
    interior = 0.5 * (centroid + vertices[reps])
    return np.concatenate([vertices, interior], axis=0)


def _spare_piece(offset_z: float) -> np.ndarray:
    h = _SPARE_HALF
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    return corners + np.array([0.0, 0.0, offset_z])


def slot_pieces(pieces: Sequence[np.ndarray], counts: Sequence[int], park_z: float) -> list:
    """Pieces padded to the layout's slots; spare slots hold a parked cube."""
    out = []
    for k, count in enumerate(counts):
        piece = pieces[k] if k < len(pieces) else _spare_piece(park_z)
        out.append(_pad_vertices(piece, count))
    return out


def exact_mesh_pairs(phys: ml_collections.ConfigDict, layout: SceneLayout) -> int:
    """Plug x socket piece pairs a substep sends to the exact collision test (-1: all of them).
    The per-plug-piece rule needs max_contact_points > -1 (else MJX keeps every contact and the
    contact array's size would change with the cap)."""
    pairs = layout.num_plug_pieces * layout.num_socket_pieces
    contacts = int(phys.max_contact_points)
    if int(phys.max_mesh_pairs) > -1:
        chosen = int(phys.max_mesh_pairs)
        # mjx sizes the contact array from all candidate pairs, capped by max_contact_points;
        # the broad phase must still deliver that many.
        if not 0 <= contacts <= 4 * chosen:
            raise SrsaError(
                f"physics.max_mesh_pairs={chosen} needs 0 <= max_contact_points <= "
                f"4 * max_mesh_pairs (got {contacts}); raise one or unset both"
            )
    elif int(phys.mesh_pairs_per_plug_piece) > 0 and contacts > -1:
        per_piece = int(phys.mesh_pairs_per_plug_piece) * layout.num_plug_pieces
        chosen = max(per_piece, -(-contacts // 4))
    else:
        return -1
    return chosen if chosen < pairs else -1


def _plug_inertia(task: Task) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass and full inertia (xx yy zz xy xz yz) of the plug at task.plug_mass."""
    mesh = task.plug_mesh
    if mesh.is_volume and mesh.mass > 0:
        com = np.asarray(mesh.center_mass)
        inertia = np.asarray(mesh.moment_inertia) * (task.plug_mass / mesh.mass)
    else:  # a solid box of the mesh's extents
        com = np.asarray(mesh.bounds.mean(axis=0))
        ex = np.asarray(mesh.extents)
        inertia = np.diag(task.plug_mass / 12.0 * (ex[[1, 0, 0]] ** 2 + ex[[2, 2, 1]] ** 2))
    full = np.array(
        [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2], inertia[1, 2]]
    )
    return com, full


def _enum(name: str, table: dict):
    if name not in table:
        raise SrsaError(f"physics option {name!r} unknown; use one of {sorted(table)}")
    return table[name]


def build_spec(
    task: Task,
    config: ml_collections.ConfigDict | None = None,
    layout: SceneLayout | None = None,
    mesh_files: dict | None = None,
) -> mujoco.MjSpec:
    """The scene of `task` as an MjSpec. `config` is the env config (sim_dt, physics).

    mesh_files: optional {mesh name: file path}; when given, meshes reference these files
    (for export) instead of carrying their vertices inline.
    """
    if config is None:
        from envs.insertion import default_config

        config = default_config()
    phys = config.physics
    layout = layout or layout_for([task])
    spec = panda.load_panda_spec()
    spec.modelname = f"srsa_{task.id}"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE

    opt = spec.option
    opt.timestep = float(config.sim_dt)
    opt.iterations = int(phys.iterations)
    opt.ls_iterations = int(phys.ls_iterations)
    opt.impratio = float(phys.impratio)
    if float(phys.stiffness_friction) > 0 and phys.cone == "pyramidal":
        opt.impratio = max(opt.impratio, (float(task.friction) / phys.stiffness_friction) ** 2)
    opt.solver = _enum(
        phys.solver, {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
    )
    opt.cone = _enum(
        phys.cone,
        {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC},
    )
    opt.integrator = _enum(
        phys.integrator,
        {
            "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
            "euler": mujoco.mjtIntegrator.mjINT_EULER,
        },
    )
    opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
    opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    if int(phys.max_contact_points) > -1:
        spec.add_numeric(name="max_contact_points", data=[float(phys.max_contact_points)])
    exact_pairs = exact_mesh_pairs(phys, layout)
    if exact_pairs > -1:
        spec.add_numeric(name="max_mesh_pairs", data=[float(exact_pairs)])
    for name in ("sat_pairs_per_env", "gap_pairs_per_env"):
        if float(phys[name]) > 0:
            spec.add_numeric(name=name, data=[float(phys[name])])

    if phys.grasp not in ("weld", "friction"):
        raise SrsaError(f"physics.grasp={phys.grasp!r}; use 'weld' or 'friction'")
    for pad in panda.PAD_GEOMS:
        g = spec.geom(pad)
        g.contype, g.conaffinity = 0, (1 if phys.grasp == "friction" else 0)
        g.friction = [float(phys.pad_friction), 0.005, 0.0001]

    world = spec.worldbody
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.55, 0.6, 0.65],
        rgb2=[0.45, 0.5, 0.55],
        width=256,
        height=256,
    )
    spec.add_material(name="grid", texrepeat=[8, 8], textures=["", "grid"])
    world.add_light(pos=[0.5, 0.0, 1.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    world.add_geom(
        name=TABLE_GEOM,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[1.0, 1.0, 0.01],
        contype=0,
        conaffinity=1,
        friction=[float(phys.table_friction), 0.005, 0.0001],
        material="grid",
    )
    world.add_camera(name="overview", pos=[1.1, -0.6, 0.5], xyaxes=[0.5, 0.87, 0, -0.3, 0.17, 0.94])

    friction = [float(task.friction), 0.005, 0.0001]
    solref = [float(v) for v in phys.contact_solref]
    solimp = [float(v) for v in phys.contact_solimp]

    socket = world.add_body(name=SOCKET_BODY, mocap=True, pos=[0.5, 0.0, 0.0])
    # plug pieces collide with socket pieces (contype 1 -> conaffinity 1), never among themselves
    contact = dict(friction=friction, solref=solref, solimp=solimp, margin=float(phys.margin))
    socket_slots = slot_pieces(task.socket_pieces, layout.socket_vertices, -PARK_DISTANCE)
    _add_piece_geoms(spec, socket, "socket_piece", socket_slots, mesh_files, contact,
                     contype=0, conaffinity=1, rgba=[0.35, 0.45, 0.8, 1.0])  # fmt: skip
    socket.add_site(name="socket_origin", size=[0.003, 0, 0], group=2)

    com, inertia = _plug_inertia(task)
    plug = world.add_body(
        name=PLUG_BODY,
        pos=[0.5, 0.0, 0.1],
        mass=float(task.plug_mass),
        ipos=com.tolist(),
        fullinertia=inertia.tolist(),
        explicitinertial=True,
    )
    free = plug.add_freejoint(name="plug_free")
    free.damping = [float(phys.plug_damping), 0.0, 0.0]
    free.armature = float(phys.plug_armature)
    plug_slots = slot_pieces(task.plug_pieces, layout.plug_vertices, PARK_DISTANCE)
    _add_piece_geoms(spec, plug, "plug_piece", plug_slots, mesh_files, contact,
                     contype=1, conaffinity=0, rgba=[0.9, 0.55, 0.2, 1.0])  # fmt: skip
    plug.add_site(name="plug_origin", size=[0.003, 0, 0], group=2)
    if phys.grasp == "weld":
        _add_grasp_weld(spec, task, phys)
    return spec


def _add_piece_geoms(spec, body, prefix, slots, mesh_files, contact, contype, conaffinity, rgba):
    """One mesh geom per convex piece slot, named prefix0, prefix1, ..."""
    for k, verts in enumerate(slots):
        name = f"{prefix}{k}"
        _add_mesh(spec, name, verts, mesh_files)
        body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=name,
            contype=contype,
            conaffinity=conaffinity,
            rgba=rgba,
            **contact,
        )


def _add_grasp_weld(spec: mujoco.MjSpec, task: Task, phys) -> None:
    """Weld plug to hand at the grasp: plug in hand = T(fingertip offset) * grasp^-1."""
    gpos = np.asarray(task.grasp_pose[:3], dtype=np.float64)
    gquat = np.asarray(task.grasp_pose[3:], dtype=np.float64)
    gquat = gquat / np.linalg.norm(gquat)
    inv_quat = gquat * np.array([1.0, -1.0, -1.0, -1.0])
    inv_pos = -_rotate(inv_quat, gpos)
    rel_pos = np.array([0.0, 0.0, panda.FINGERTIP_OFFSET]) + inv_pos
    eq = spec.add_equality(
        name="grasp",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=panda.HAND_BODY,
        name2=PLUG_BODY,
    )
    # data: anchor, relpose pos and quat (plug in hand), torquescale. Anchor 0: with this
    # relpose the weld's error is zero exactly at the grasp (checked with mj_forward).
    anchor = np.zeros(3)
    data = np.zeros(len(eq.data))
    data[:11] = np.concatenate([anchor, rel_pos, inv_quat, [1.0]])
    eq.data = data
    eq.solref = [float(v) for v in phys.weld_solref]
    eq.solimp = [float(v) for v in phys.weld_solimp]


def _rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    w, u = q[0], q[1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _add_mesh(spec: mujoco.MjSpec, name: str, vertices: np.ndarray, mesh_files: dict | None):
    if mesh_files is not None and name in mesh_files:
        spec.add_mesh(name=name, file=str(mesh_files[name]))
    else:
        spec.add_mesh(name=name, uservert=np.asarray(vertices, dtype=np.float64).ravel().tolist())


def build_scene(
    task: Task, config: ml_collections.ConfigDict | None = None, layout: SceneLayout | None = None
) -> mujoco.MjModel:
    """Compiled MuJoCo model of `task`'s scene (see build_spec)."""
    try:
        return build_spec(task, config, layout).compile()
    except ValueError as err:
        raise SrsaError(f"task {task.id}: scene does not compile ({err})") from err


def _path_contacts(mj_model: mujoco.MjModel, lifts: np.ndarray):
    """Yields, at each lift (m) of the plug above fully inserted at its assembled orientation
    (the identity in the socket frame), MuJoCo's plug-socket contacts: (socket geom, dist)."""
    d = mujoco.MjData(mj_model)
    plug = mj_model.body(PLUG_BODY)
    socket = mj_model.body(SOCKET_BODY)
    qpos = int(mj_model.jnt_qposadr[plug.jntadr[0]])
    mocap = int(mj_model.body_mocapid[socket.id])
    for lift in lifts:
        d.qpos[qpos : qpos + 7] = [*(d.mocap_pos[mocap] + [0.0, 0.0, lift]), *d.mocap_quat[mocap]]
        mujoco.mj_kinematics(mj_model, d)
        mujoco.mj_collision(mj_model, d)
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            bodies = (int(mj_model.geom_bodyid[g1]), int(mj_model.geom_bodyid[g2]))
            if set(bodies) == {plug.id, socket.id}:
                yield (g1 if bodies[0] == socket.id else g2), float(c.dist)


def path_interference(mj_model: mujoco.MjModel, task: Task, lifts: int = 64) -> float:
    """Deepest plug-socket penetration (m, >= 0) with the plug at its assembled orientation at
    `lifts` heights from fully inserted to `task.insertion_depth` above, by MuJoCo's own
    collision of the scene's convex pieces.

    Real parts slide along that path with clearance; convex pieces that overlap on it (coacd's
    hulls and the carving's tolerance on AutoMate parts, up to ~0.2 mm) make a press fit of it,
    which stiff contacts and friction turn into a wall at the hole's mouth.
    """
    path = _path_contacts(mj_model, np.linspace(0.0, float(task.insertion_depth), lifts))
    deepest = max((-dist for _, dist in path), default=0.0)
    return deepest if deepest > INTERFERENCE_FLOOR else 0.0


def piece_clearances(mj_model: mujoco.MjModel, task: Task, lifts: int = 64) -> np.ndarray:
    """Per socket piece of the task (in slot order): its least distance (m; negative: overlap)
    to the plug at its assembled orientation at `lifts` heights from `task.clearance` above
    fully inserted to `task.insertion_depth` above, by MuJoCo's collision with a margin of
    twice the clearance; pieces never that near read twice the clearance.

    The path starts one clearance up so the seat, which the assembled plug touches by design,
    keeps its distance there (the clearance).
    """
    m = copy.deepcopy(mj_model)
    reach = 2.0 * float(task.clearance)
    socket_geoms = [m.geom(f"socket_piece{k}").id for k in range(len(task.socket_pieces))]
    m.geom_margin[socket_geoms] = reach
    slot = {g: k for k, g in enumerate(socket_geoms)}
    nearest = np.full(len(socket_geoms), reach)
    path = np.linspace(float(task.clearance), float(task.insertion_depth), lifts)
    for geom, dist in _path_contacts(m, path):
        if geom in slot:
            nearest[slot[geom]] = min(nearest[slot[geom]], dist)
    return nearest


def clearance_erosion(mj_model: mujoco.MjModel, task: Task, num_slots: int) -> np.ndarray:
    """(num_slots,) m each socket piece slot is eroded so it keeps the task's clearance from
    the insertion path (`piece_clearances`); 0 for spare slots and below INTERFERENCE_FLOOR."""
    erosion = np.zeros(num_slots)
    short = float(task.clearance) - piece_clearances(mj_model, task)
    erosion[: len(short)] = np.where(short > INTERFERENCE_FLOOR, short, 0.0)
    return erosion


def erode_socket(model: mjx.Model, socket_geoms: Sequence[int], depths: np.ndarray) -> mjx.Model:
    """`model` whose contacts with socket piece k (geom `socket_geoms[k]`) start pushing at
    `depths[k]` m of penetration, not 0.

    MJX subtracts a contact's margin (the sum of its geoms') from its distance wherever the
    constraint uses it, so a margin of -depth on a socket piece (the plug's other contacts,
    with the table, keep theirs) acts as though the piece were eroded by `depth`. MJX refuses
    nonzero mesh margins when it converts a model, so the margin is set on the converted one.
    """
    if not np.any(depths):
        return model
    margin = np.array(model.geom_margin)
    margin[list(socket_geoms)] -= depths
    return model.replace(geom_margin=margin)


def export_scene(task: Task, out_dir, config: ml_collections.ConfigDict | None = None) -> Path:
    """Writes `<out_dir>/<task id>.xml` and its piece meshes (OBJ) under `<out_dir>/meshes`.

    Open it with `python -m mujoco.viewer --mjcf=<path>`. Returns the XML path.
    """
    out_dir = Path(out_dir)
    mesh_dir = out_dir / "meshes"
    mesh_dir.mkdir(parents=True, exist_ok=True)
    layout = layout_for([task])
    files = {}
    for prefix, pieces, counts, park in (
        ("plug_piece", task.plug_pieces, layout.plug_vertices, PARK_DISTANCE),
        ("socket_piece", task.socket_pieces, layout.socket_vertices, -PARK_DISTANCE),
    ):
        for k, verts in enumerate(slot_pieces(pieces, counts, park)):
            # task-unique names: several tasks exported to one folder keep their own meshes
            path = mesh_dir / f"{task.id}-{prefix}{k}.obj"
            hull = trimesh.convex.convex_hull(verts)
            path.write_text(trimesh.exchange.obj.export_obj(hull, include_normals=False))
            files[f"{prefix}{k}"] = Path("meshes") / path.name
    spec = build_spec(task, config, layout, mesh_files=files)
    spec.meshdir = str(out_dir.resolve())
    spec.compile()  # fail here, not in the viewer
    # Mesh paths relative to the XML, so the folder can move.
    xml = spec.to_xml().replace(f'meshdir="{spec.meshdir}"', 'meshdir="."')
    xml_path = out_dir / f"{task.id}.xml"
    xml_path.write_text(xml)
    return xml_path


# ----------------------------------------------------------------------------- batched collision
#
# MJX groups candidate pairs by (geom types, mesh ids) and compiles one collision function per
# group, so P plug pieces x S socket pieces cost P*S compiled mesh-mesh functions (48 for the
# procedural set: tens of minutes of CPU compile). The meshes of one body share one padded convex
# shape (ModelBank in envs/insertion.py), so all mesh-mesh pairs of a condim (socket piece x plug
# piece) can run as ONE vmapped call on hull data gathered per side, and all plane-mesh pairs as
# another. With more pairs than `exact_mesh_pairs`, a broad phase keeps the pairs with the
# smallest face-axis gap (cheap: faces x vertices; the SAT's edge x edge axes are its cost) and
# only those run the SAT; a pair whose gap exceeds its margin has no active contact. Under
# jax.vmap over envs, only the kept pairs that touch run it, gathered over the batch
# (`_gathered`), and the face-axis gap itself is worked out only for the pairs whose bounding
# spheres are near, gathered the same way. Other pairs (pads-plug boxes in the friction grasp)
# use MJX's own functions. Same contacts, same order of parameters as mjx.collision, one
# compiled function per kind.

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
    turns a sum over a size-3 axis into a YNNPACK reduce that took 5.6x as long as these
    elementwise terms in the edge test (2-core CPU, 128 pairs of 40 x 18 edges), and on every
    backend it stays full float32 (a matmul may run in TF32 on a GPU)."""
    return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1] + x[..., 2] * y[..., 2]


def _pair_dots(x: jax.Array, y: jax.Array) -> jax.Array:
    """[M, N] dot products of x [M, 3] with y [N, 3]."""
    return _dot3(x[:, None, :], y[None, :, :])


def _unit(x: jax.Array) -> jax.Array:
    """x [..., 3] over its length; zero stays zero."""
    n = jnp.sqrt(_dot3(x, x))[..., None]
    return x / jnp.where(n == 0.0, 1e-6, n)


def _best_edge_axis(centroid1, edges1, edges2, edge_normals1, edge_normals2):
    """The edge x edge separating axis of two hulls (one frame) with the largest separation.

    The same test as MJX's `_sat_gaussmap` (Gauss-map arcs crossing, degenerate axes out, axis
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
    degenerate = _dot3(axis, axis) < 1e-6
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
    dot = jax.vmap(functools.partial(jnp.dot, precision=jax.lax.Precision.HIGH), (None, 0))
    face_sep = jax.vmap(lambda axis: dot(axis, verts1).max() - dot(axis, verts2).min())(axes)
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
    dist = jnp.where(face_separating, 1.0, dist)

    edge_sep, edge_axis, edge_pts = _best_edge_axis(
        centroid1, edges1, edges2, edge_normals1, edge_normals2
    )
    deepest = dist.max()
    edge_wins = jnp.where(
        deepest < 0.0, edge_sep > deepest - 1e-6, (edge_sep < 0) & ~jnp.isinf(edge_sep)
    )
    edge_wins = edge_wins & ~face_separating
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
            "convex shape; build the models through envs.insertion.ModelBank"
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


def fwd_position(m, d):
    """mjx.fwd_position with `batched_collision` in place of mjx.collision."""
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    d = mjx.camlight(m, d)
    d = mjx.tendon(m, d)
    d = mjx.crb(m, d)
    d = mjx.tendon_armature(m, d)
    d = mjx.factor_m(m, d)
    d = batched_collision(m, d)
    d = mjx.make_constraint(m, d)
    d = mjx.transmission(m, d)
    return d
