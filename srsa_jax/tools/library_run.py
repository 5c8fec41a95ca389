"""`make library-population`: a task set's specialists trained as populations into a library,
and results/<set>/library.json (card, commit, date, GPU minutes, epochs, per task its
deterministic success).

    python -m srsa_jax.tools.library_run --tasks procedural --epochs 200 --library library \
        --json results/procedural/library.json
"""

import argparse
import sys
import time

import srsa_jax  # noqa: F401  (XLA flags before jax starts a backend)
from srsa_jax import provenance
from srsa_jax.config import add_override_option
from srsa_jax.io import atomic_write_json
from srsa_jax.library import SkillLibrary
from srsa_jax.specialists import build_task_set


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="procedural", help="task set or comma-separated ids")
    parser.add_argument("--library", default="library")
    parser.add_argument("--epochs", type=float, default=1000, help="paper epochs a specialist")
    parser.add_argument("--members", type=int, help="tasks per population (default: all)")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--minutes", type=float, help="wall-clock budget of each population")
    add_override_option(parser, "--set", "learner config")
    add_override_option(parser, "--env-set", "env config")
    parser.add_argument("--json", help="write the record here")
    args = parser.parse_args(argv)

    from srsa_jax.tasks.registry import task_set

    t0 = time.time()
    report = build_task_set(
        SkillLibrary(args.library),
        task_set(args.tasks),
        preset=args.preset,
        overrides=args.set,
        env_overrides=args.env_set,
        epochs=args.epochs,
        time_limit_s=(args.minutes or 0) * 60,
        members=args.members,
        seed=args.seed,
        task_set=args.tasks,
        print_fn=lambda line: print(line, flush=True),
    )
    wall = time.time() - t0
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
        "populations": report.populations,
        "fraction_at_0.8": sum(r >= 0.8 for r in rates) / max(1, len(rates)),
        "mean_success": sum(rates) / max(1, len(rates)),
        "success": report.success,
    }
    print({k: v for k, v in record.items() if k not in ("success", "populations")}, flush=True)
    if args.json:
        atomic_write_json(args.json, record)


if __name__ == "__main__":
    main()
