"""`srsa predictor train`: fit the transfer-success predictor F on a measured transfer matrix,
fine-tuning the feature encoders, and report retrieval on the held-out targets."""

import argparse
from pathlib import Path

from srsa_jax.config import add_override_option, apply_overrides


def register(subparsers) -> None:
    parser = subparsers.add_parser("predictor", help="the transfer-success predictor F")
    commands = parser.add_subparsers(dest="predictor_command", required=True)
    train = commands.add_parser("train", help="train F on a transfer matrix")
    train.add_argument("--matrix", required=True, type=Path, help="transfer matrix .npz")
    train.add_argument(
        "--split", default="random:0.1:seed0",
        help="targets held out: random:FRACTION:seedN or test:ID,ID (default random:0.1:seed0)",
    )  # fmt: skip
    train.add_argument("--features", required=True, type=Path, help="from srsa features train")
    train.add_argument("--out", type=Path, default=None, help="default: <features>/predictor")
    train.add_argument("--dataset", type=Path, default=None, help="default: the encoders' one")
    train.add_argument("--automate-dir", default=None)
    add_override_option(train, "--set", "predictor config", "epochs=20")
    train.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    import numpy as np

    from srsa_jax import retrieval
    from srsa_jax.features import data, pipeline, predictor, store

    config = apply_overrides(predictor.default_config(), args.set)
    encoders, description = store.load_encoders(args.features)
    encoders_id = description["encoders_id"]
    matrix = data.load_transfer_matrix(args.matrix)
    split = data.parse_split(args.split, matrix.target_ids)
    task_ids = sorted({*matrix.source_ids, *matrix.target_ids})
    dataset = args.dataset or description["data"].get("dataset_dir")
    task_data, _, _ = pipeline.load_task_data(
        task_ids, dataset, encoders.config, encoders.state_norm, encoders.action_norm,
        args.automate_dir,
    )  # fmt: skip
    print(
        f"training F on {len(split.train)} train targets x {len(matrix.source_ids)} sources "
        f"({len(split.test)} test targets held out: {', '.join(split.test)})"
    )
    from srsa_jax.cli.features import print_progress

    result = pipeline.train_transfer_predictor(
        encoders, task_data, matrix, split, config,
        on_chunk=lambda chunk, n, loss: print_progress("transfer_bce", chunk, n, loss),
    )  # fmt: skip
    print(f"transfer BCE first {result.losses[0].mean():.4f}  last {result.losses[-1].mean():.4f}")

    base = pipeline.encode_tasks(encoders, task_data)
    by_id = {r.task_id: r for r in base}
    evaluations: dict[str, list] = {m: [] for m in retrieval.METHODS}
    seed_zero_samples = None
    for seed in range(config.num_seeds):
        params = predictor.seed_params(result.params, seed)
        samples = pipeline.srsa_feature_samples(
            params["encoders"], task_data, encoders.config, config
        )
        seed_zero_samples = samples if seed == 0 else seed_zero_samples
        features = {t: by_id[t].with_srsa_samples(samples[k]) for k, t in enumerate(task_ids)}
        trained = retrieval.TrainedPredictor(params["predictor"], config.hidden)
        for method in retrieval.METHODS:
            if method != "srsa" and seed > 0:
                continue  # the baselines do not depend on F's seed
            evaluations[method].append(
                retrieval.evaluate_retrieval(method, matrix, split, features, predictor=trained)
            )

    print(f"\nmean zero-shot success on the {len(split.test)} test targets of the retrieved skill")
    print(f"{'method':10s} {'retrieved':>10s} {'oracle':>8s}")
    summary = {}
    for method, runs in evaluations.items():
        values = [r.mean_success for r in runs]
        summary[method] = {
            "mean_success": float(np.mean(values)),
            "std_over_seeds": float(np.std(values)),
            "mean_oracle": runs[0].mean_oracle,
            "per_target": runs[0].per_target,
        }
        spread = f" +-{np.std(values):.3f}" if len(values) > 1 else ""
        print(f"{method:10s} {np.mean(values):10.3f}{spread} {runs[0].mean_oracle:8.3f}")

    out = args.out or Path(args.features) / "predictor"
    predictor_id = store.save_predictor(
        out,
        result,
        {
            "encoders_id": encoders_id,
            "features_dir": str(Path(args.features).absolute()),
            "matrix": str(Path(args.matrix).absolute()),
            "split": {"spec": args.split, "train": list(split.train), "test": list(split.test)},
            "evaluation": summary,
        },
    )
    store.write_feature_cache(args.features, base, encoders_id)
    records = [by_id[t].with_srsa_samples(seed_zero_samples[k]) for k, t in enumerate(task_ids)]
    store.write_feature_cache(out, records, encoders_id, predictor_id)
    print(f"\npredictor {predictor_id} written to {out}")
    return 0
