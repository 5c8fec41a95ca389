"""`srsa tasks`: list, show and export the assembly tasks of the catalogue."""

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

from srsa_jax.errors import SrsaError
from srsa_jax.io import atomic_write_bytes, atomic_write_text
from srsa_jax.paths import cache_dir
from srsa_jax.tasks import procedural, registry
from srsa_jax.tasks.base import Task

BARE_LIFT = 0.05  # m, the bare scene's plug starts this far above its assembled pose


def register(subparsers) -> None:
    parser = subparsers.add_parser("tasks", help="list, show and export assembly tasks")
    commands = parser.add_subparsers(dest="tasks_command", required=True)

    listing = commands.add_parser("list", help="a table of task ids")
    listing.add_argument("--source", choices=registry.SOURCES, default=None)
    listing.add_argument("--automate-dir", default=None, help="the AutoMate directory")
    listing.set_defaults(func=run_list)

    show = commands.add_parser("show", help="the numbers of one task")
    show.add_argument("task_id")
    show.add_argument("--automate-dir", default=None)
    show.set_defaults(func=run_show)

    export = commands.add_parser(
        "export", help="an MJCF scene and meshes to open with `python -m mujoco.viewer`"
    )
    export.add_argument("task_id")
    export.add_argument("out_dir", type=Path)
    export.add_argument("--automate-dir", default=None)
    export.add_argument(
        "--bare", action="store_true", help="socket and free plug only, without the robot"
    )
    export.set_defaults(func=run_export)


def _format_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip()
             for row in [header, *rows]]  # fmt: skip
    return "\n".join(lines)


def _automate_cached_numbers(ids: list[str]) -> dict[str, dict]:
    """Depth, clearance and friction of AutoMate tasks already built, read from the importer's
    cache records (`<cache>/automate/<id>-<key>.json`, newest per id); nothing is built here, so
    tasks never built show "-". The numbers are for display only."""
    folder = cache_dir() / "automate"
    if not folder.is_dir():
        return {}
    numbers = {}
    for task_id in ids:
        records = sorted(folder.glob(f"{task_id}-*.json"), key=lambda p: p.stat().st_mtime)
        if not records:
            continue
        try:
            meta = json.loads(records[-1].read_text())
            numbers[task_id] = {
                k: float(meta[k]) for k in ("insertion_depth", "clearance", "friction")
            }
        except (OSError, ValueError, KeyError, TypeError):
            continue  # an unreadable record only costs the listing its numbers
    return numbers


def run_list(args: argparse.Namespace) -> int:
    header = ["id", "source", "shape", "depth_mm", "clearance_mm", "friction"]
    rows = []
    if args.source in (None, "procedural"):
        for spec in procedural.catalogue().values():
            g = spec.geometry
            rows.append([spec.task_id, "procedural", g.shape, f"{g.depth * 1e3:g}",
                         f"{spec.clearance * 1e3:.2f}", f"{spec.friction:g}"])  # fmt: skip
    if args.source in (None, "automate"):
        # Listing AutoMate ids reads folder names only; depths come from a cache when it has them.
        if args.source == "automate":
            ids = registry.list_task_ids("automate", args.automate_dir)
        else:
            procedural_ids = set(procedural.catalogue())
            ids = [
                i
                for i in registry.list_task_ids(None, args.automate_dir)
                if i not in procedural_ids
            ]
        numbers = _automate_cached_numbers(ids)
        for task_id in ids:
            known = numbers.get(task_id)
            if known is None:
                rows.append([task_id, "automate", "automate", "-", "-", "-"])
                continue
            rows.append([task_id, "automate", "automate", f"{known['insertion_depth'] * 1e3:.2f}",
                         f"{known['clearance'] * 1e3:.2f}", f"{known['friction']:g}"])  # fmt: skip
    print(_format_table(header, rows))
    print(f"{len(rows)} tasks")
    return 0


def run_show(args: argparse.Namespace) -> int:
    from srsa_jax.progress import Heartbeat

    with Heartbeat(f"building task {args.task_id}"):
        task = registry.get_task(args.task_id, args.automate_dir)
    summary = task.summary()
    width = max(len(k) for k in summary)
    for key, value in summary.items():
        if isinstance(value, list):
            value = " ".join(f"{float(v):g}" for v in value)
        print(f"{key.ljust(width)} : {value}")
    return 0


def run_export(args: argparse.Namespace) -> int:
    task = registry.get_task(args.task_id, args.automate_dir)
    out_dir = Path(args.out_dir)
    path = None if args.bare else _export_full_scene(task, out_dir)
    if path is None:
        path = export_bare_scene(task, out_dir)
    print(f"wrote {path}; open it with: python -m mujoco.viewer --mjcf={path}")
    return 0


def _export_full_scene(task: Task, out_dir: Path) -> Path | None:
    """The env's scene (Panda, plug, socket), or None while envs.scene cannot export one."""
    try:
        from envs import scene
    except ImportError:
        return None
    export_scene = getattr(scene, "export_scene", None)
    if export_scene is None:
        return None
    return Path(export_scene(task, out_dir))


def _plug_inertial(task: Task) -> str:
    """An <inertial> element at task.plug_mass from the plug mesh's shape."""
    mesh = task.plug_mesh
    com = np.asarray(mesh.center_mass)
    inertia = np.asarray(mesh.moment_inertia) * (task.plug_mass / float(mesh.volume))
    full = [inertia[0, 0], inertia[1, 1], inertia[2, 2], inertia[0, 1], inertia[0, 2],
            inertia[1, 2]]  # fmt: skip
    return (
        f'<inertial pos="{_floats(com)}" mass="{task.plug_mass:.9g}" '
        f'fullinertia="{_floats(full)}"/>'
    )


def _floats(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _write_obj(path: Path, mesh: trimesh.Trimesh) -> None:
    atomic_write_text(path, mesh.export(file_type="obj"))


def export_bare_scene(task: Task, out_dir: Path) -> Path:
    """`<out_dir>/<id>_bare.xml`: socket fixed, plug a free body BARE_LIFT above assembly.

    Collision geoms are the convex pieces (meshes/<part>_<k>.obj); the full meshes are drawn as
    visual-only geoms so that a viewer shows the real shapes.
    """
    mesh_dir = out_dir / "meshes"
    # Mesh files carry the task id: MuJoCo caches assets by file name, and several tasks may be
    # exported into one directory.
    stem = _file_stem(task.id)
    assets, socket_geoms, plug_geoms = [], [], []
    for part, pieces, geoms in (
        ("socket", task.socket_pieces, socket_geoms),
        ("plug", task.plug_pieces, plug_geoms),
    ):
        full_mesh = task.socket_mesh if part == "socket" else task.plug_mesh
        _write_obj(mesh_dir / f"{stem}_{part}.obj", full_mesh)
        assets.append(f'<mesh name="{part}" file="{stem}_{part}.obj"/>')
        geoms.append(
            f'<geom name="{part}_visual" type="mesh" mesh="{part}" contype="0" conaffinity="0" '
            f'group="1" rgba="{"0.55 0.6 0.7 1" if part == "socket" else "0.85 0.6 0.2 1"}"/>'
        )
        for k, piece in enumerate(pieces):
            name = f"{part}_{k}"
            _write_obj(mesh_dir / f"{stem}_{name}.obj", trimesh.convex.convex_hull(piece))
            assets.append(f'<mesh name="{name}" file="{stem}_{name}.obj"/>')
            geoms.append(
                f'<geom name="{name}" type="mesh" mesh="{name}" group="3"'
                f' friction="{task.friction:g} 0.005 0.0001" rgba="0.3 0.8 0.3 0.4"/>'
            )
    floor_size = max(0.1, 2 * float(np.abs(task.socket_mesh.bounds[:, :2]).max()))
    indent = "\n      "
    xml = f"""<mujoco model="srsa task {task.id} (bare)">
  <compiler meshdir="meshes" angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" cone="elliptic" impratio="10"/>
  <visual><global azimuth="135" elevation="-25"/></visual>
  <asset>
    {(chr(10) + "    ").join(assets)}
  </asset>
  <worldbody>
    <light pos="0 0 0.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="{floor_size:g} {floor_size:g} 0.01" rgba="0.9 0.9 0.9 1"
          contype="0" conaffinity="0"/>
    <body name="socket">
      <inertial pos="0 0 0" mass="1" diaginertia="0.001 0.001 0.001"/>
      {indent.join(socket_geoms)}
    </body>
    <body name="plug" pos="0 0 {BARE_LIFT:g}">
      <freejoint name="plug"/>
      {_plug_inertial(task)}
      {indent.join(plug_geoms)}
    </body>
  </worldbody>
</mujoco>
"""
    path = out_dir / f"{stem}_bare.xml"
    atomic_write_bytes(path, xml.encode())
    return path


def _file_stem(task_id: str) -> str:
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in task_id)
    if not stem:
        raise SrsaError(f"task id {task_id!r} gives no usable file name")
    return stem
