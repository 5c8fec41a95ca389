"""A task set's specialists trained as populations into a library, and results/<set>/library.json
(card, commit, date, GPU minutes, epochs, per task its deterministic success).

    python -m srsa_jax.tools.library_run --tasks procedural --epochs 200 --library library \
        --json results/procedural/library.json

In stages: `--pause-after M` saves the population M minutes after the command started and exits
without a record; the same command continues it, and the stage that finishes writes the record,
its GPU minutes summed over the stages (<library>/.work/stages.json). `--minutes M` instead stops
training M minutes after the start and evaluates what there is.
"""

import argparse
import sys
import time
from pathlib import Path

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import compile_cache, provenance
from srsa_jax.agents.population import plot_population
from srsa_jax.config import add_override_option
from srsa_jax.io import atomic_write_json, atomic_write_text, read_json
from srsa_jax.library import SkillLibrary
from srsa_jax.specialists import build_task_set


def main(argv=None) -> None:
    started = time.time()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="procedural", help="task set or comma-separated ids")
    parser.add_argument("--library", default="library")
    parser.add_argument("--epochs", type=float, default=1000, help="paper epochs a specialist")
    parser.add_argument("--members", type=int, help="tasks per population (default: all)")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--minutes",
        type=float,
        help="stop training this long after the start, then evaluate and write the record",
    )
    parser.add_argument(
        "--pause-after",
        type=float,
        metavar="MINUTES",
        help="save and exit this long after the start; run the same command again to continue",
    )
    add_override_option(parser, "--set", "learner config")
    add_override_option(parser, "--env-set", "env config")
    parser.add_argument("--json", help="write the record here")
    args = parser.parse_args(argv)
    compile_cache.enable()

    from srsa_jax.tasks.registry import task_set

    library = SkillLibrary(args.library)
    ledger = library.path / ".work" / "stages.json"
    stages = read_json(ledger)["stages"] if ledger.exists() else []
    report = build_task_set(
        library,
        task_set(args.tasks),
        preset=args.preset,
        overrides=args.set,
        env_overrides=args.env_set,
        epochs=args.epochs,
        members=args.members,
        seed=args.seed,
        task_set=args.tasks,
        print_fn=lambda line: print(line, flush=True),
        pause_at=started + args.pause_after * 60 if args.pause_after else None,
        finish_at=started + args.minutes * 60 if args.minutes else None,
    )
    stages.append({"wall_s": round(time.time() - started, 1), "epochs": report.epochs})
    if report.paused:
        atomic_write_json(ledger, {"stages": stages})
        print(f"paused at {report.epochs:.0f} epochs; no record written yet", flush=True)
        return
    wall = sum(stage["wall_s"] for stage in stages)
    rates = [r for r in report.success.values() if r is not None]
    record = {
        **provenance.stamp(),
        "command": "python -m srsa_jax.tools.library_run "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "tasks": args.tasks,
        "preset": args.preset,
        "envs_per_member": report.envs_per_member,
        "gpu_minutes": round(wall / 60, 2),
        "epochs": report.epochs,
        "eval_episodes": report.eval_episodes,
        "stages": stages,
        "populations": report.populations,
        "fraction_at_0.8": sum(r >= 0.8 for r in rates) / max(1, len(rates)),
        "mean_success": sum(rates) / max(1, len(rates)),
        "success": report.success,
    }
    print({k: v for k, v in record.items() if k not in ("success", "populations")}, flush=True)
    if args.json:
        path = Path(args.json).absolute()
        atomic_write_json(path, record)
        atomic_write_text(path.with_suffix(".md"), markdown(record))
        for number, population in enumerate(report.populations):
            suffix = "" if len(report.populations) == 1 else f"-{number}"
            plot_population(
                population["history"],
                population["tasks"],
                path.with_name(f"{path.stem}-curves{suffix}.png"),
            )
    ledger.unlink(missing_ok=True)


def markdown(record: dict) -> str:
    """The record as a summary line and a table of every task's success, worst first."""
    rows = sorted(record["success"].items(), key=lambda kv: (kv[1] is None, kv[1] or 0.0))
    lines = [
        f"# Library of {len(rows)} specialists ({record['tasks']})",
        "",
        f"{record['card']}, commit {record['commit']}, {record['date']}: `{record['command']}`",
        "",
        f"{record['epochs']:.0f} paper epochs a specialist ({record['envs_per_member']} envs x 32"
        f" steps), {record['gpu_minutes']} GPU minutes; deterministic success over "
        f"{record['eval_episodes']} episodes: mean {record['mean_success']:.3f}, "
        f"{record['fraction_at_0.8']:.0%} of tasks at >= 0.8.",
        "",
        "| task | success |",
        "|---|---|",
    ]
    lines += [f"| {task} | {'-' if rate is None else f'{rate:.3f}'} |" for task, rate in rows]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
