"""`srsa features`: train the task-feature encoders on a task set and encode tasks with them."""

import argparse
import re
from pathlib import Path

from srsa_jax.config import add_override_option, apply_overrides
from srsa_jax.paths import cache_dir


def default_features_dir(task_set: str) -> Path:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", task_set)[:80] or "tasks"
    return cache_dir() / "features" / name


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "features",
        help="train task-feature encoders (geometry, dynamics, actions) and encode tasks",
    )
    commands = parser.add_subparsers(dest="features_command", required=True)

    train = commands.add_parser("train", help="train every feature network on a task set")
    train.add_argument("--tasks", required=True, help="task set name or comma-separated ids")
    train.add_argument(
        "--dataset", required=True, type=Path, help="disassembly paths, <DIR>/<task_id>.npz"
    )
    train.add_argument(
        "--out", type=Path, default=None, help="default: $SRSA_CACHE/features/<tasks>"
    )
    train.add_argument("--automate-dir", default=None, help="the AutoMate directory")
    add_override_option(train, "--set", "feature config", "geometry.epochs=500")
    train.set_defaults(func=run_train)

    encode = commands.add_parser(
        "encode", help="encode tasks with trained (frozen) encoders into the feature cache"
    )
    encode.add_argument("--features", required=True, type=Path, help="from srsa features train")
    encode.add_argument("--tasks", required=True, help="task set name or comma-separated ids")
    encode.add_argument("--dataset", type=Path, default=None, help="default: the training one")
    encode.add_argument("--predictor", type=Path, default=None, help="also srsa samples under F")
    encode.add_argument("--automate-dir", default=None)
    encode.set_defaults(func=run_encode)


def run_train(args: argparse.Namespace) -> int:
    from srsa_jax.features import pipeline, store
    from srsa_jax.tasks import task_set

    config = apply_overrides(pipeline.default_config(), args.set)
    task_ids = task_set(args.tasks, args.automate_dir)
    out = args.out or default_features_dir(args.tasks)
    print(f"loading {len(task_ids)} tasks: point clouds and disassembly paths from {args.dataset}")
    task_data, state_norm, action_norm = pipeline.load_task_data(
        task_ids, args.dataset, config, automate_dir=args.automate_dir
    )
    encoders, losses = pipeline.train_feature_encoders(
        task_data, state_norm, action_norm, config, progress=print_progress
    )
    description = pipeline.describe_task_data(task_data, args.dataset.absolute())
    description["task_set"] = args.tasks
    encoders_id = store.save_encoders(out, encoders, losses, description)
    records = pipeline.encode_tasks(encoders, task_data)
    store.write_feature_cache(out, records, encoders_id)
    for name, curve in losses.items():
        print(f"{name:18s} first {float(curve[0]):.5g}  last {float(curve[-1]):.5g}")
    print(f"encoders {encoders_id} and {len(records)} task features written to {out}")
    return 0


def print_progress(name: str, chunk: int, num_chunks: int, loss) -> None:
    every = max(1, num_chunks // 20)
    if chunk % every == 0 or chunk == num_chunks - 1:
        print(f"  {name:18s} chunk {chunk + 1:5d}/{num_chunks}  loss {float(loss.mean()):.5g}")


def run_encode(args: argparse.Namespace) -> int:
    from srsa_jax.features import store
    from srsa_jax.tasks import task_set

    task_ids = task_set(args.tasks, args.automate_dir)
    records = store.features_for_tasks(
        args.features,
        task_ids,
        dataset_dir=args.dataset,
        predictor_dir=args.predictor,
        automate_dir=args.automate_dir,
    )
    print(f"{len(records)} tasks encoded (cache: {args.features / store.FEATURES_DIR})")
    return 0
