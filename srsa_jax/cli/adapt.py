"""`srsa adapt`: retrieve a library skill for a target task and fine-tune it there (PPO + SIL)."""

import argparse
import json
from pathlib import Path

from srsa_jax.config import add_override_option


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "adapt",
        help="retrieve a skill for a target task and fine-tune it (SRSA, ablations, AutoMate)",
    )
    parser.add_argument("--target", required=True, help="the target task id")
    parser.add_argument("--library", type=Path, default=Path("library"))
    parser.add_argument(
        "--retrieval",
        default="srsa",
        help="srsa | geometry | forward | behavior | signature | l1 | l2 | "
        "cosine | none (random init)",
    )
    parser.add_argument("--no-sil", action="store_true", help="PPO only (SRSA-noSIL)")
    parser.add_argument(
        "--from-scratch",
        action="store_true",
        help="random initialisation (with --no-sil: the AutoMate baseline)",
    )
    parser.add_argument("--preset", default="gpu", help="learner preset (gpu, cpu-smoke)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reward", choices=("dense", "sparse"), default="dense")
    parser.add_argument(
        "--epochs",
        type=int,
        default=0,
        help="fine-tuning epochs (learner iterations); 0: the preset's length",
    )
    parser.add_argument(
        "--zero-shot-episodes",
        type=int,
        default=0,
        help="evaluate the retrieved policy on the target first (epoch 0)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="output directory (default runs/adapt/<target>-<variant>-s<seed>)",
    )
    parser.add_argument(
        "--features", type=Path, default=None, help="trained feature encoders (srsa features train)"
    )
    parser.add_argument(
        "--predictor",
        type=Path,
        default=None,
        help="trained transfer predictor F (srsa predictor train), for srsa",
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="disassembly paths of tasks not yet encoded (<DIR>/<id>.npz)",
    )
    parser.add_argument("--automate-dir", default=None)
    add_override_option(parser, "--set", "learner config")
    add_override_option(parser, "--env-set", "env config")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    from srsa_jax import adapt

    cfg = adapt.default_config()
    cfg.retrieval = args.retrieval
    cfg.sil = not args.no_sil
    cfg.from_scratch = bool(args.from_scratch)
    cfg.preset = args.preset
    cfg.seed = args.seed
    cfg.reward_mode = args.reward
    cfg.epochs = args.epochs
    cfg.zero_shot_episodes = args.zero_shot_episodes
    cfg.learner_overrides = tuple(args.set)
    cfg.env_overrides = tuple(args.env_set)
    return cfg


def run(args: argparse.Namespace) -> int:
    from srsa_jax import adapt
    from srsa_jax.errors import SrsaError
    from srsa_jax.library import SkillLibrary

    cfg = config_from_args(args)
    method = adapt.retrieval_method(cfg)
    retriever = None
    if method != adapt.NO_RETRIEVAL:
        if args.features is None:
            raise SrsaError(
                f"--retrieval {method} needs --features DIR (srsa features train); "
                "or use --retrieval none"
            )
        retriever = adapt.store_retriever(
            method, args.features, args.predictor, args.dataset, args.automate_dir
        )
    variant = adapt.variant_name(cfg)
    out = args.out or Path("runs") / "adapt" / f"{args.target}-{variant}-s{args.seed}"
    library = SkillLibrary(args.library).require_existing()
    result = adapt.adapt(args.target, library, cfg, out, retriever=retriever)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
        return 0
    source = result.source_id or "(random init)"
    print(
        f"{variant} on {args.target}: source {source}, zero-shot "
        f"{'-' if result.zero_shot_success is None else f'{result.zero_shot_success:.3f}'}, "
        f"final eval success {result.final_eval_success}, best {result.best_success}, "
        f"{result.epochs} epochs; summary in {Path(out) / adapt.SUMMARY_FILE}"
    )
    return 0
