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
from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES, default_config, presets
from srsa_jax.config import add_override_option, apply_overrides
from srsa_jax.io import atomic_write_json
from srsa_jax.library import SkillLibrary
from srsa_jax.specialists import build_library_population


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

    from envs import default_config as env_default_config
    from envs import make_env
    from srsa_jax.tasks.registry import task_set

    config = apply_overrides(
        default_config(), [f"{k}={v!r}" for k, v in presets()[args.preset].items()]
    )
    config = apply_overrides(config, list(args.set))
    config.total_env_steps = int(round(args.epochs * PAPER_EPOCH_SAMPLES))
    if args.minutes:
        config.time_limit_s = args.minutes * 60
    env_config = apply_overrides(env_default_config(), list(args.env_set))
    ids = task_set(args.tasks)
    t0 = time.time()
    print(f"building the env of {len(ids)} tasks (minutes for a large set)", flush=True)
    env = make_env(ids, env_config)
    print(f"env built in {time.time() - t0:.0f} s", flush=True)
    library = SkillLibrary(args.library)
    report = build_library_population(
        library,
        ids,
        env,
        config,
        members=args.members,
        seed=args.seed,
        task_set=args.tasks,
        env_config=env_config.to_dict(),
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
        "envs_per_member": config.num_envs,
        "gpu_minutes": round(wall / 60, 2),
        "epochs": report.epochs,
        "eval_episodes": config.eval.episodes,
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
