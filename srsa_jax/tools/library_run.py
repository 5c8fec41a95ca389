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

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import compile_cache
from srsa_jax.config import add_override_option
from srsa_jax.library import SkillLibrary
from srsa_jax.specialists import build_task_set, record_stage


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
    record_stage(
        library,
        report,
        started=started,
        record_path=args.json,
        command="python -m srsa_jax.tools.library_run "
        + " ".join(sys.argv[1:] if argv is None else argv),
        tasks=args.tasks,
        preset=args.preset,
        print_fn=lambda line: print(line, flush=True),
    )
    if report.paused:
        print(f"paused at {report.epochs:.0f} epochs; no record written yet", flush=True)


if __name__ == "__main__":
    main()
