"""The MJCF builder: one task's MuJoCo scene (table, Panda, socket as a mocap body, free plug).

Contacts are filtered with contype/conaffinity so only plug piece x (socket pieces, pads, table)
pairs exist. `SceneLayout` fixes the piece slots and vertex counts of a whole task set, so every
task compiles to models of one shape: spare slots hold a small cube parked 10 m away, and short
pieces are padded with interior points (the hull is unchanged). Physics options are the env
config's `sim_dt` and `physics` (`default_physics_config`); docs/physics.md says why each is set.
"""

import copy
import dataclasses
from collections.abc import Sequence
from pathlib import Path

import ml_collections
import mujoco
import numpy as np
import trimesh
from mujoco import mjx

from envs import panda
from srsa_jax.errors import SrsaError
from srsa_jax.tasks.base import Task

PLUG_BODY = "plug"
SOCKET_BODY = "socket"
TABLE_GEOM = "table"
PARK_DISTANCE = 10.0  # m, where spare piece slots wait
INTERFERENCE_FLOOR = 1e-6  # m; path interference below it is round-off (procedural: <= 1e-9)
_SPARE_HALF = 0.002  # m, half side of the spare cube
# raised when the scene's physics changes, so that measurements keyed on it are redone
# (2: the table has the plug contacts' solref and solimp)
SCENE_VERSION = "2"
SIM_DT = 1.0 / 240.0  # s, the physics timestep: 4 substeps of a 60 Hz policy step


def default_physics_config() -> ml_collections.ConfigDict:
    """Solver and contact options of the scene (docs/physics.md: how each was chosen)."""
    cfg = ml_collections.ConfigDict()
    cfg.solver = "newton"  # newton | cg
    cfg.iterations = 8  # fewer let seated plugs of many-piece AutoMate tasks blow up
    cfg.ls_iterations = 8
    cfg.cone = "pyramidal"  # pyramidal | elliptic
    # The Newton iterations' line search (envs/solver.py): "zoom" is mjx.solve's, "exact" moves
    # to the exact minimiser along each step, "auto" takes exact on a GPU and zoom elsewhere.
    cfg.line_search = "auto"  # auto | zoom | exact
    # Under jax.vmap the Newton loop runs until the batch's slowest env stops. compact_after > 0:
    # every env makes up to that many iterations, then the unfinished ones finish in sub-batches
    # of ceil(compact_fraction * batch) envs; each env's iterations are the same. 0: off.
    cfg.compact_after = 3
    cfg.compact_fraction = 0.125
    cfg.impratio = 1.0
    # A pyramidal cone's rows carry the friction: MuJoCo scales their regulariser by
    # 2 mu^2 / impratio, so high-friction contacts are soft. A task of friction mu above this
    # gets impratio (mu / it)^2, the regulariser of friction `stiffness_friction`; tasks at or
    # below it are unchanged. 0: off.
    cfg.stiffness_friction = 0.5
    cfg.integrator = "implicitfast"
    cfg.contact_solref = (0.01, 1.0)  # timeconst, dampratio of plug contacts
    cfg.contact_solimp = (0.99, 0.999, 0.001, 0.5, 2.0)
    cfg.margin = 0.0
    # Each socket piece nearer the plug's straight insertion path than the task's clearance (a
    # convex decomposition's hulls bulge into the gap) is eroded by the difference, so the
    # socket keeps the real part's clearance along the path (`piece_clearances`). Off: the
    # pieces as decomposed.
    cfg.restore_clearance = True
    # Contacts kept per step (the deepest), whatever the number of candidate piece pairs: bounds
    # the constraint solver's size for task sets with many pieces (-1: keep all).
    cfg.max_contact_points = 32
    # Plug-piece x socket-piece pairs that go to the exact (SAT) collision each substep: those
    # closest to touching along a face axis (envs.collision), this many per plug piece slot.
    # max_mesh_pairs > -1 sets the number outright; both off (-1, 0): every pair.
    cfg.mesh_pairs_per_plug_piece = 4
    cfg.max_mesh_pairs = -1
    # Under jax.vmap over envs, the SAT runs only on the kept pairs that touch, gathered over the
    # batch into this many slots per env; a substep whose batch has more touching pairs runs the
    # SAT in more rounds. Slots cost SAT work whether filled or not. <= 0: every kept pair.
    cfg.sat_pairs_per_env = 1.0
    # The face-axis gap, in turn, is worked out only for the pairs whose bounding spheres come
    # within their margin, gathered the same way into this many slots per env. <= 0: every pair.
    cfg.gap_pairs_per_env = 8.0
    cfg.table_friction = 0.3
    cfg.pad_friction = 2.0
    cfg.plug_damping = 0.0  # free-joint damping of the plug
    # Free-joint armature of the plug (kg, kg m^2): a light plug's tiny rotational inertia,
    # against the weld and stiff contacts, makes its rotation blow up in float32.
    cfg.plug_armature = 1e-4
    # "weld": the plug is held by a soft weld equality between hand and plug at the grasp pose
    # (pads do not collide); "friction": the pads squeeze the plug and friction holds it.
    cfg.grasp = "weld"
    cfg.weld_solref = (0.01, 1.0)
    cfg.weld_solimp = (0.95, 0.99, 0.001, 0.5, 2.0)
    return cfg


def default_scene_config() -> ml_collections.ConfigDict:
    """The part of the env config (envs.insertion.default_config) a scene reads."""
    cfg = ml_collections.ConfigDict()
    cfg.sim_dt = SIM_DT
    cfg.physics = default_physics_config()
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
    """The scene of `task` as an MjSpec. `config` is the env config (sim_dt, physics; None:
    `default_scene_config()`).

    mesh_files: optional {mesh name: file path}; when given, meshes reference these files
    (for export) instead of carrying their vertices inline.
    """
    config = config if config is not None else default_scene_config()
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
    solref = [float(v) for v in phys.contact_solref]
    solimp = [float(v) for v in phys.contact_solimp]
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
        # the plug contacts' stiffness: MuJoCo averages a contact's two solref and solimp, so
        # the defaults here (0.02 s; 0.9, 0.95) made plug-table contacts ~25x softer
        solref=solref,
        solimp=solimp,
        material="grid",
    )
    world.add_camera(name="overview", pos=[1.1, -0.6, 0.5], xyaxes=[0.5, 0.87, 0, -0.3, 0.17, 0.94])

    friction = [float(task.friction), 0.005, 0.0001]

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
