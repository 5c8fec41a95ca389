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
    parser.add_argument("--target", help="the target task id (one run)")
    parser.add_argument(
        "--targets",
        help="a grid instead of one run: target ids a,b,c (or a task set), trained as one "
        "population of targets x --seeds x --methods x --rewards members",
    )
    parser.add_argument("--seeds", default="0", help="grid: seeds, comma-separated")
    parser.add_argument(
        "--methods",
        default="srsa,automate",
        help="grid: srsa, srsa-nosil, srsa-noretr, automate (comma-separated)",
    )
    parser.add_argument(
        "--rewards",
        default="dense",
        help="grid: dense, sparse, automate (comma-separated; one population takes dense or "
        "automate, each with sparse)",
    )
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
    parser.add_argument(
        "--reward",
        default="dense",
        help="dense | sparse | automate (AutoMate's reward with its curriculum)",
    )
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

    if args.targets:
        return run_grid(args)
    if not args.target:
        raise SrsaError("pass --target ID for one run, or --targets IDS for a grid")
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


def run_grid(args: argparse.Namespace) -> int:
    """The grid as one population at the paper's epoch (256 x 32 samples a member)."""
    from envs import make_env
    from envs.insertion import reward_config
    from srsa_jax import adapt
    from srsa_jax.adapt_grid import adapt_grid, env_reward, grid_cells
    from srsa_jax.agents.config import PAPER_EPOCH_SAMPLES, preset_config
    from srsa_jax.errors import SrsaError
    from srsa_jax.library import SkillLibrary
    from srsa_jax.tasks import task_set

    targets = task_set(args.targets, args.automate_dir)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    rewards = [r.strip() for r in args.rewards.split(",") if r.strip()]
    cells = grid_cells(targets, seeds, methods, rewards)
    env_config = reward_config(env_reward(rewards), args.env_set)
    preset = "paper" if args.preset == "gpu" else args.preset
    config = preset_config(preset, args.set)
    if args.epochs:
        config.total_env_steps = int(args.epochs) * PAPER_EPOCH_SAMPLES
    config.log_interval = 1  # one curve point per iteration
    retriever = None
    if any(m in ("srsa", "srsa-nosil") for m in methods):
        if args.features is None:
            raise SrsaError(
                "--methods srsa or srsa-nosil need --features DIR (and --predictor DIR for "
                "--retrieval srsa); or use --methods srsa-noretr,automate"
            )
        retriever = adapt.store_retriever(
            args.retrieval, args.features, args.predictor, args.dataset, args.automate_dir
        )
    library = SkillLibrary(args.library).require_existing()
    print(f"building the env of {len(targets)} targets; {len(cells)} members", flush=True)
    env = make_env(targets, env_config)
    out = args.out or Path("runs") / "adapt" / "grid"
    results = adapt_grid(
        library,
        cells,
        env,
        config,
        out,
        target_index={t: i for i, t in enumerate(targets)},
        retriever=retriever,
        retrieval_method=args.retrieval,
    )
    for r in results:
        print(f"{r.variant} {r.reward_mode} seed {r.seed} on {r.target_id}: {r.final_eval_success}")
    print(f"{len(results)} results in {Path(out) / 'grid.json'}")
    return 0
