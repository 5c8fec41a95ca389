"""The decomposition report: pieces and worst piece overlap along the insertion path, per task.

    python -m srsa_jax.tasks.report --source automate|procedural|all [--out FILE] [--workers N]
        [--ids 00014,00042]

Builds every task of the source (in worker processes; AutoMate builds fill the cache) and writes
a markdown table with numbers only (no mesh data).
"""

import argparse
import concurrent.futures
import multiprocessing
import os
import subprocess
import time
from pathlib import Path

import srsa_jax  # noqa: F401  (sets the XLA CPU flag before anything imports jax)
from srsa_jax.errors import SrsaError
from srsa_jax.paths import cache_dir
from srsa_jax.tasks.overlap import insertion_overlap_details

TOLERANCE_MM = 0.2


def task_row(
    source: str, task_id: str, automate_dir: str | None = None, cached_only: str = ""
) -> dict:
    """Build one task and measure it: a dict of the report's columns."""
    start = time.perf_counter()
    row = {"id": task_id, "source": source}
    if source == "automate":
        from srsa_jax.tasks.automate import build_automate_task, pieces_cached

        if cached_only and not pieces_cached(task_id, automate_dir):
            return {**row, "error": "not built: its convex pieces are not in the cache yet"}
        try:
            build = build_automate_task(task_id, automate_dir, cached_only=cached_only == "tasks")
        except SrsaError:
            return {**row, "error": "not built: the task is not in the cache yet"}
        task = build.task
        row.update(
            raw_overlap_mm=build.raw_overlap * 1e3,
            cuts=build.cuts,
            shrink_mm=build.max_shrink * 1e3,
            surface_loss_mm=build.surface_loss * 1e3,
            clearance_mm=task.clearance * 1e3,
            methods="/".join(build.methods),
            from_cache=build.from_cache,
            build_seconds=build.first_build_seconds,
        )
    else:
        from srsa_jax.tasks import registry

        task = registry.get_task(task_id)
        row.update(clearance_mm=task.clearance * 1e3)
    details = insertion_overlap_details(
        task.plug_pieces, task.socket_pieces, task.insertion_depth, n_samples=20
    )
    row.update(
        plug_pieces=len(task.plug_pieces),
        socket_pieces=len(task.socket_pieces),
        max_vertices=int(max(len(p) for p in task.plug_pieces + task.socket_pieces)),
        depth_mm=task.insertion_depth * 1e3,
        overlap_mm=max(details.worst, 0.0) * 1e3,
        opening_mm=task.hole_opening * 1e3,
        seconds=time.perf_counter() - start,
    )
    row["passed"] = bool(row["overlap_mm"] <= TOLERANCE_MM and row["opening_mm"] <= TOLERANCE_MM)
    return row


def _safe_row(source: str, task_id: str, automate_dir: str | None, cached_only: str) -> dict:
    try:
        return task_row(source, task_id, automate_dir, cached_only)
    except Exception as err:  # one broken task must not stop the report
        return {"id": task_id, "source": source, "error": f"{type(err).__name__}: {err}"}


def task_ids(
    source: str, automate_dir: str | None, only: list[str] | None = None
) -> list[tuple[str, str]]:
    if source == "automate":
        from srsa_jax.tasks.automate import list_automate_ids

        known = list_automate_ids(automate_dir)
        if only:
            unknown = sorted(set(only) - set(known))
            if unknown:
                raise SrsaError(
                    f"--ids: no AutoMate task {', '.join(unknown)}; `srsa tasks list --source "
                    "automate` lists them"
                )
            known = [i for i in known if i in only]
        return [("automate", i) for i in known]
    from srsa_jax.tasks import registry

    return [("procedural", i) for i in registry.list_task_ids(source="procedural")]


def build_rows(
    sources: list[str],
    workers: int,
    automate_dir: str | None,
    progress: bool = True,
    cached_only: str = "",
    only: list[str] | None = None,
) -> list[dict]:
    jobs = [job for source in sources for job in task_ids(source, automate_dir, only)]
    rows = []
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {pool.submit(_safe_row, s, i, automate_dir, cached_only): (s, i) for s, i in jobs}
        for n, future in enumerate(concurrent.futures.as_completed(futures), 1):
            row = future.result()
            rows.append(row)
            if progress:
                status = row.get("error") or (
                    f"overlap {row['overlap_mm']:.3f} mm, opening {row['opening_mm']:.3f} mm"
                )
                print(f"[{n}/{len(jobs)}] {row['source']} {row['id']}: {status}", flush=True)
    order = {job: k for k, job in enumerate(jobs)}
    return sorted(rows, key=lambda r: order[(r["source"], r["id"])])


def cache_size() -> str:
    path = cache_dir()
    try:
        out = subprocess.run(["du", "-sh", str(path)], capture_output=True, text=True, check=True)
        return out.stdout.split()[0]
    except (OSError, subprocess.CalledProcessError):
        total = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        return f"{total / 2**20:.1f}M"


def _fmt(value, digits=3) -> str:
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def render_markdown(rows: list[dict], sources: list[str], seconds: float, workers: int) -> str:
    lines = [
        "# Convex decomposition report",
        "",
        "Generated by `python -m srsa_jax.tasks.report` (numbers only; no mesh data). Overlap: the",
        "largest penetration depth between any plug piece and any socket piece, exact for convex",
        "pieces (separating axes), with the plug at its assembled pose and lifted along the",
        "insertion path (20 lifts from 0 to the insertion depth). Hole opening: how far real",
        "surface of either part that the coacd pieces covered lies outside every final piece,",
        "over the surface within 3 mm of the other part's insertion path (the fit: hole walls,",
        "floor and rim, the plug's sides and tip); surface loss: the same over the whole surface.",
        "Hulls that cross the path are rebuilt from the real surface samples they hold",
        "(srsa_jax.tasks.carve): split by the face of the other part's sweep, thickened away",
        f"from it, merged back while they stay clear. A task passes at or under {TOLERANCE_MM} mm",
        "of both overlap and hole opening. The overlap left would be a press fit in the physics;",
        "the env measures each socket piece's distance to the insertion path with MuJoCo's",
        "collision (envs.scene.piece_clearances) and erodes the pieces nearer than the task's",
        "clearance by the difference (physics.restore_clearance).",
        "",
    ]
    for source in sources:
        part = [r for r in rows if r["source"] == source]
        ok = [r for r in part if "error" not in r]
        passed = [r for r in ok if r["passed"]]
        errors = [r for r in part if "error" in r]
        lines += [f"## {source}", ""]
        lines.append(
            f"**{len(passed)} of {len(part)} tasks at or under {TOLERANCE_MM} mm** "
            f"(overlap and hole opening); {len(errors)} failed to build."
        )
        if source == "automate" and ok:
            raw_ok = sum(r["raw_overlap_mm"] <= TOLERANCE_MM for r in ok)
            depths = [r["depth_mm"] for r in ok]
            lines.append(
                f"Pieces straight from coacd (before hole opening) at or under {TOLERANCE_MM} mm: "
                f"{raw_ok} of {len(ok)}. Insertion depth {min(depths):.1f}-{max(depths):.1f} mm, "
                f"mean {sum(depths) / len(depths):.1f} mm."
            )
            plugs = [r["plug_pieces"] for r in ok]
            sockets = [r["socket_pieces"] for r in ok]
            lines.append(
                f"Pieces per task: plug {min(plugs)}-{max(plugs)} (mean "
                f"{sum(plugs) / len(plugs):.1f}), socket {min(sockets)}-{max(sockets)} (mean "
                f"{sum(sockets) / len(sockets):.1f}); plug x socket pairs at most "
                f"{max(a * b for a, b in zip(plugs, sockets, strict=True))}."
            )
        failing = sorted((r for r in ok if not r["passed"]), key=lambda r: -r["opening_mm"])
        if failing:
            worst = ", ".join(f"{r['id']} ({r['opening_mm']:.2f} mm)" for r in failing[:8])
            lines.append(
                f"Largest hole openings: {worst}. Those tasks keep the opened pieces (no piece "
                "overlap along the path), recorded in Task.hole_opening: their fit is looser than "
                "the real parts' by up to that much."
            )
        lines.append("")
        header = ["id", "plug pieces", "socket pieces", "max vertices", "insertion depth mm"]
        if source == "automate":
            header += ["clearance mm", "raw overlap mm"]
        header += ["worst overlap mm", "hole_opening mm"]
        if source == "automate":
            header += ["surface loss mm", "build s"]
        header += ["pass"]
        lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for r in part:
            if "error" in r:
                cells = [r["id"], "error: " + r["error"].replace("|", "/")[:120]]
                cells += [""] * (len(header) - 2)
            else:
                cells = [
                    r["id"],
                    r["plug_pieces"],
                    r["socket_pieces"],
                    r["max_vertices"],
                    _fmt(r["depth_mm"], 1),
                ]
                if source == "automate":
                    cells += [_fmt(r["clearance_mm"]), _fmt(r["raw_overlap_mm"])]
                cells += [_fmt(r["overlap_mm"]), _fmt(r["opening_mm"])]
                if source == "automate":
                    cells += [_fmt(r["surface_loss_mm"]), _fmt(r["build_seconds"], 0)]
                cells += ["pass" if r["passed"] else "FAIL"]
            lines.append("| " + " | ".join(str(c) for c in cells) + " |")
        lines.append("")
    built = sum(1 for r in rows if not r.get("from_cache", False))
    lines += [
        f"Build time: {seconds:.0f} s for {len(rows)} tasks with {workers} worker processes "
        f"({built} built, {len(rows) - built} from the cache) on {os.cpu_count()} CPU cores.",
        f"Cache size: {cache_size()} ({cache_dir()} on the machine that built it).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m srsa_jax.tasks.report", description=__doc__)
    parser.add_argument("--source", choices=("automate", "procedural", "all"), default="all")
    parser.add_argument("--out", default=None, help="markdown file to write (default: stdout)")
    parser.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2)))
    parser.add_argument("--automate-dir", default=None)
    parser.add_argument(
        "--cached-only",
        nargs="?",
        const="pieces",
        default="",
        choices=("pieces", "tasks"),
        help="skip AutoMate tasks whose convex pieces (or whole task) are not in the cache",
    )
    parser.add_argument(
        "--ids",
        default=None,
        help="comma-separated AutoMate ids to build and report (default: all of them)",
    )
    args = parser.parse_args(argv)
    only = [i.strip() for i in args.ids.split(",") if i.strip()] if args.ids else None
    sources = ["procedural", "automate"] if args.source == "all" else [args.source]
    start = time.perf_counter()
    rows = build_rows(
        sources, args.workers, args.automate_dir, cached_only=args.cached_only, only=only
    )
    text = render_markdown(rows, sources, time.perf_counter() - start, args.workers)
    if args.out:
        from srsa_jax.io import atomic_write_text

        atomic_write_text(Path(args.out), text)
        print(f"wrote {args.out}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    from srsa_jax.errors import run_cli

    run_cli(main, "python -m srsa_jax.tasks.report")
