"""Why a policy's insertions fail: `python -m srsa_jax.tools.diagnose --tasks IDS --episodes 8`.

Replays the episodes of the scripted table (`envs.scripted`, same seeds and batches: all tasks
in one env, or one env a task with `--per-task`; the scripted insertion unless told otherwise)
and names each episode's outcome from its final state: inserted (or inserted, then NaN or out
of the hole: the success is latched, the physics went on); NaN (the physics blew up); through
the socket (below the goal by more than the success test's sink tolerance); slipped (the
fingertip left its grasp pose on the plug); on the table; tilted; on the socket's rim
(off its axis or not yet in the hole); off its axis touching nothing; jammed inside the hole
short of the goal; or hovering above it. With it come the numbers behind the name (height
above the goal, lateral error, tilt, slip) and the plug's peak angular speed with the step it
came at: tens of rad/s within a step is a blow-up, the contact solver pushing the plug out of
a wedge. The contacts active at the end are counted by what they touch (plug-socket,
plug-table, plug-pad: the pads touch the plug only under the friction grasp) with the deepest
penetration.
"""

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np

import srsa_jax  # noqa: F401  (sets the XLA CPU flag; before any jax computation)
from envs import panda, pose, scene
from envs.insertion import SuccessTolerances, success_tolerances
from envs.scripted import EpisodeTrace, episode_batches, release_runners, runner
from srsa_jax.config import add_override_option

TILT_LIMIT_DEG = 5.0  # a plug tilted beyond this in the socket frame was knocked over
SLIP_LIMIT = 0.003  # m: a fingertip this far from its grasp pose on the plug lost its grasp
PAIR_KINDS = ("plug-socket", "plug-table", "plug-pad")


@dataclass(frozen=True)
class EpisodeDiagnosis:
    outcome: str
    height_mm: float  # plug above its assembled pose along the socket axis, at the end
    lateral_mm: float  # plug off the socket axis, at the end
    tilt_deg: float  # plug z axis against the socket's, at the end
    slip_mm: float  # fingertip from its grasp pose in the plug frame, at the end
    peak_angular_speed: float  # rad/s, over the episode
    peak_angular_step: int  # the policy step it came at
    peak_active_contacts: int  # over the episode (physics.max_contact_points caps it)
    contacts: dict  # {pair kind: [active count, deepest penetration mm]} at the end


def classify(
    success: bool,
    finite: bool,
    slip: float,
    contact_counts: dict,
    height: float,
    lateral: float,
    tilt_deg: float,
    depth: float,
    tolerances: SuccessTolerances,
) -> str:
    """The outcome's name from an episode's end: the first of the checks below that holds.
    A latched success whose plug is no longer inserted at the end (NaN, or out of the hole)
    says so. A plug more than the sink tolerance below the goal went through the socket. A plug
    touching the socket is on its rim while off the axis or not yet in the hole (within the
    depth tolerance of the mouth, `depth` above the goal), else jammed inside it; one touching
    nothing is off axis or hovering.

    contact_counts: {pair kind: active contacts}; slip, height, lateral, depth and the
    tolerances (floats) in m.
    """
    if success:
        if not finite:
            return "inserted, then nan"
        return "inserted" if tolerances.holds(height, lateral) else "inserted, then out"
    if not finite:
        return "nan"
    if height <= -tolerances.sink:
        return "through the socket"
    if slip > SLIP_LIMIT:
        return "slipped"
    if contact_counts.get("plug-table", 0) > 0:
        return "on table"
    if tilt_deg > TILT_LIMIT_DEG:
        return "tilted"
    off_axis = lateral >= tolerances.lateral
    if contact_counts.get("plug-socket", 0) > 0:
        return "on the rim" if off_axis or height > depth - tolerances.depth else "jammed"
    return "off axis" if off_axis else "hovering"


def geom_kinds(env) -> np.ndarray:
    """Per geom of the env's scene: 0 other, 1 plug, 2 socket, 3 table, 4 pad."""
    m = env.mj_model
    kinds = np.zeros(m.ngeom, np.int32)
    kinds[list(env.index.plug_geoms)] = 1
    kinds[list(env.index.socket_geoms)] = 2
    kinds[m.geom(scene.TABLE_GEOM).id] = 3
    kinds[[m.geom(name).id for name in panda.PAD_GEOMS]] = 4
    return kinds


def _pair_kind_index(kinds: np.ndarray, geom: np.ndarray) -> np.ndarray:
    """Per contact (geom [..., 2]): the index into PAIR_KINDS of its pair, -1 for others."""
    a, b = kinds[geom[..., 0]], kinds[geom[..., 1]]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    out = np.full(lo.shape, -1)
    for i, other in enumerate((2, 3, 4)):  # the plug (1) with socket, table, pad
        out[(lo == 1) & (hi == other)] = i
    return out


def diagnose_tasks(env, episodes: int, seed: int, batch_size: int, policy=None) -> dict:
    """{task id: [EpisodeDiagnosis] x episodes} of every task of `env`, one compile for all:
    the episodes and seeds of `envs.scripted.insertion_success_table` with the same batch, and
    its compiled rollout (`envs.scripted.runner`), so the outcomes agree with its rates."""
    run = runner(env, policy)
    rows = {t: [] for t in env.task_ids}
    for batch in episode_batches(env.num_tasks, episodes, batch_size):
        final, trace = run(batch.keys(seed), jnp.asarray(batch.task_indices))
        found = diagnose(env, final, trace)
        for k, r in zip(batch.task_indices[: batch.episodes], found, strict=False):
            rows[env.task_ids[k]].append(r)
    return rows


def diagnose(env, state, trace: EpisodeTrace) -> list:
    """EpisodeDiagnosis of each episode of a batch from its final `state` (B envs) and its
    `trace` ((T, B) each, as `envs.scripted.episode_trace` records it)."""
    d = state.pipeline_state
    plug_pos, plug_quat = jax.vmap(env.plug_pose)(d)
    s_quat = state.info["socket_quat"]
    rel_quat = pose.quat_mul(pose.quat_conj(s_quat), plug_quat)
    plug_z = pose.quat_rotate(
        rel_quat, jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), plug_pos.shape)
    )
    tilt = np.degrees(np.arccos(np.clip(np.asarray(plug_z[:, 2]), -1.0, 1.0)))
    height = np.asarray(state.metrics["plug_height"])  # the env's own, in the socket frame
    lateral = np.asarray(state.metrics["plug_lateral_error"])
    spin, active = np.asarray(trace.plug_spin), np.asarray(trace.active_contacts)
    finite = np.isfinite(np.asarray(d.qpos)).all(-1)
    task_index = np.asarray(state.info["task_index"])
    ft_pos = d.site_xpos[:, env.index.robot.fingertip_site]
    tip_in_plug = pose.quat_rotate(pose.quat_conj(plug_quat), ft_pos - plug_pos)
    slip = np.linalg.norm(np.asarray(tip_in_plug - env.task_data.grasp_pos[task_index]), axis=-1)

    contact = d._impl.contact
    kind = _pair_kind_index(geom_kinds(env), np.asarray(contact.geom))
    dist = np.asarray(contact.dist)
    is_active = dist < np.asarray(contact.includemargin)
    success = np.asarray(state.metrics["success"]) > 0
    td = env.task_data
    depth = np.asarray(td.insertion_depth)[task_index]
    tol = success_tolerances(env.config.success, depth, np.asarray(td.clearance)[task_index])
    depth_tol, lateral_tol, sink_tol = (np.asarray(t) for t in (tol.depth, tol.lateral, tol.sink))

    out = []
    for e in range(len(task_index)):
        contacts = {}
        for i, name in enumerate(PAIR_KINDS):
            sel = is_active[e] & (kind[e] == i)
            deepest = float(-dist[e][sel].min()) * 1000 if sel.any() else 0.0
            contacts[name] = [int(sel.sum()), round(deepest, 3)]
        peak_step = int(np.argmax(np.where(np.isfinite(spin[:, e]), spin[:, e], np.inf)))
        outcome = classify(
            bool(success[e]),
            bool(finite[e]),
            float(slip[e]),
            {k: v[0] for k, v in contacts.items()},
            float(height[e]),
            float(lateral[e]),
            float(tilt[e]),
            float(depth[e]),
            SuccessTolerances(float(depth_tol[e]), float(lateral_tol[e]), float(sink_tol[e])),
        )
        out.append(
            EpisodeDiagnosis(
                outcome=outcome,
                height_mm=round(float(height[e]) * 1000, 3),
                lateral_mm=round(float(lateral[e]) * 1000, 3),
                tilt_deg=round(float(tilt[e]), 2),
                slip_mm=round(float(slip[e]) * 1000, 3),
                peak_angular_speed=round(float(spin[peak_step, e]), 2),
                peak_angular_step=peak_step,
                peak_active_contacts=int(active[:, e].max()),
                contacts=contacts,
            )
        )
    return out


def format_task(task_id: str, rows: list) -> str:
    """A task's diagnosis as a markdown table, one row an episode, and its outcome counts."""
    lines = [
        f"### {task_id}",
        "",
        "| ep | outcome | height mm | lateral mm | tilt deg | slip mm | peak spin rad/s (step) | "
        "peak contacts | plug-socket | plug-table | plug-pad |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e, r in enumerate(rows):
        pairs = " | ".join(f"{n} ({p:.2f} mm)" for n, p in (r.contacts[k] for k in PAIR_KINDS))
        lines.append(
            f"| {e} | {r.outcome} | {r.height_mm:.2f} | {r.lateral_mm:.2f} | {r.tilt_deg:.1f} | "
            f"{r.slip_mm:.2f} | "
            f"{r.peak_angular_speed:.1f} ({r.peak_angular_step}) | {r.peak_active_contacts} | "
            f"{pairs} |"
        )
    counts = {}
    for r in rows:
        counts[r.outcome] = counts.get(r.outcome, 0) + 1
    lines += ["", ", ".join(f"{n} {k}" for k, n in counts.items())]
    return "\n".join(lines)


def main(argv=None) -> int:
    from envs.insertion import default_config, make_env
    from srsa_jax.config import apply_overrides
    from srsa_jax.io import atomic_write_text
    from srsa_jax.tasks import get_task, task_set

    parser = argparse.ArgumentParser(prog="python -m srsa_jax.tools.diagnose", description=__doc__)
    parser.add_argument("--tasks", required=True, help="task set or comma-separated ids")
    parser.add_argument("--episodes", type=int, default=16, help="as envs.scripted's")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=0, help="envs a call (0: all episodes)")
    parser.add_argument(
        "--per-task", action="store_true",
        help="one env and compile per task (AutoMate tasks on a CPU), as envs.scripted --per-task",
    )  # fmt: skip
    parser.add_argument("--automate-dir", default=None)
    parser.add_argument("--out", default=None, help="write the tables and a JSON file here")
    add_override_option(parser, "--set", "env config", "physics.max_contact_points=64")
    args = parser.parse_args(argv)
    config = apply_overrides(default_config(), args.set)
    ids = task_set(args.tasks, args.automate_dir)
    groups = [[t] for t in ids] if args.per_task else [ids]
    tables, result = [], {"episodes": args.episodes, "seed": args.seed, "overrides": args.set}
    t0 = time.perf_counter()
    for group in groups:
        env = make_env([get_task(t, args.automate_dir) for t in group], config)
        batch = args.batch or len(group) * args.episodes
        for task_id, rows in diagnose_tasks(env, args.episodes, args.seed, batch).items():
            tables.append(format_task(task_id, rows))
            result[task_id] = [asdict(r) for r in rows]
            print(tables[-1] + "\n", flush=True)
        release_runners()
        elapsed = time.perf_counter() - t0
        left = elapsed / len(tables) * (len(ids) - len(tables))
        print(
            f"{len(tables)}/{len(ids)} tasks: {elapsed:.0f} s, about {left:.0f} s left",
            file=sys.stderr,
        )
        if args.out:  # after each env, so a stopped per-task run keeps the tasks it finished
            atomic_write_text(args.out, "\n\n".join(tables) + "\n")
            atomic_write_text(args.out + ".json", json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tools.diagnose")
