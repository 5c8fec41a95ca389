"""`srsa continual`: continual learning with skill-library expansion (seed Algorithm 2)."""

import argparse
from pathlib import Path

from srsa_jax.config import add_override_option


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "continual",
        help="grow a skill library batch by batch: retrieve, fine-tune, add (resumable)",
    )
    parser.add_argument("--initial", type=int, default=10, help="skills in the initial library")
    parser.add_argument("--batch", type=int, default=10, help="new tasks per batch")
    parser.add_argument("--tasks", default="automate", help="task set or ids a,b,c")
    parser.add_argument(
        "--library",
        type=Path,
        default=None,
        help="the library to grow (default <out>/library); initial tasks it "
        "already holds are not retrained",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("runs/continual"),
        help="work directory (state.json, runs, matrix pieces)",
    )
    parser.add_argument("--strategy", choices=("srsa", "automate"), default="srsa")
    parser.add_argument("--preset", default="gpu", help="learner preset (gpu, cpu-smoke)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--epochs", type=int, default=0, help="fine-tuning epochs per task; 0: the preset's length"
    )
    parser.add_argument("--order-seed", type=int, default=0, help="task order (-1: as given)")
    parser.add_argument("--max-batches", type=int, default=0)
    parser.add_argument(
        "--geometry-until",
        type=int,
        default=40,
        help="geometry retrieval while the library holds fewer skills",
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        required=False,
        default=None,
        help="disassembly paths of every task (<DIR>/<id>.npz), for features",
    )
    parser.add_argument(
        "--features",
        type=Path,
        default=None,
        help="feature encoders trained on the same task set (srsa features "
        "train); default: trained here into <out>/features",
    )
    add_override_option(parser, "--features-set", "feature config")
    parser.add_argument("--transfer-episodes", type=int, default=100)
    parser.add_argument("--automate-dir", default=None)
    add_override_option(parser, "--set", "learner config")
    add_override_option(parser, "--env-set", "env config")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from srsa_jax import adapt, continual, continual_run
    from srsa_jax.errors import SrsaError
    from srsa_jax.library import SkillLibrary
    from srsa_jax.tasks import task_set

    cfg = continual.default_config()
    cfg.initial, cfg.batch = args.initial, args.batch
    cfg.strategy = args.strategy
    cfg.order_seed = args.order_seed
    cfg.max_batches = args.max_batches
    cfg.geometry_until = args.geometry_until
    cfg.task_set = args.tasks
    cfg.transfer.episodes = args.transfer_episodes
    cfg.adapt.preset = args.preset
    cfg.adapt.seed = args.seed
    cfg.adapt.epochs = args.epochs
    cfg.adapt.learner_overrides = tuple(args.set)
    cfg.adapt.env_overrides = tuple(args.env_set)
    task_ids = task_set(args.tasks, args.automate_dir)
    features = None
    if args.strategy == "srsa":
        if args.dataset is None:
            raise SrsaError(
                "--strategy srsa needs --dataset DIR with every task's disassembly "
                "paths (srsa disassembly) for the task features"
            )
        from srsa_jax.config import apply_overrides
        from srsa_jax.features import pipeline

        features = adapt.PipelineFeatures(
            task_ids,
            args.dataset,
            apply_overrides(pipeline.default_config(), args.features_set),
            cache_dir=args.features or args.out / "features",
            automate_dir=args.automate_dir,
        )
    library = SkillLibrary(args.library) if args.library is not None else None
    result = continual_run.run_continual(
        task_ids, args.out, cfg, library=library, features=features
    )
    summary = continual.summarize(result, cfg.thresholds)
    print(f"{result.batches_done}/{len(result.plan.batches)} batches done in {args.out}")
    for batch, row in summary.items():
        cells = "  ".join(
            f"to {k}: {v['mean']:.0f}±{v['std']:.0f}"
            f"{' (' + str(v['censored']) + ' never)' if v['censored'] else ''}"
            for k, v in row.items()
        )
        print(f"batch {batch}: {cells}")
    return 0
