"""`srsa transfer-matrix`: every library skill zero-shot on every target task, resumable."""

import argparse
import sys
from pathlib import Path

from srsa_jax.config import add_override_option
from srsa_jax.progress import format_duration


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "transfer-matrix",
        help="zero-shot success of every library skill on every target task (.npz, .csv, .png)",
    )
    parser.add_argument("--library", type=Path, default=Path("library"))
    parser.add_argument(
        "--targets",
        required=True,
        help="target task set (procedural, smoke, automate, ...) or ids a,b,c",
    )
    parser.add_argument(
        "--sources",
        default=None,
        help="comma-separated source task ids (default: every library entry)",
    )
    parser.add_argument("--episodes", type=int, default=1000, help="episodes per pair")
    parser.add_argument(
        "--out", type=Path, default=None, help="output directory (default runs/transfer/<targets>)"
    )
    parser.add_argument("--chunk", type=int, default=16384, help="env slots per chunk")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--fresh",
        action="store_true",
        help="discard a saved partial run in --out instead of resuming it",
    )
    add_override_option(parser, "--env-set", "env config")
    parser.add_argument(
        "--full-episodes",
        action="store_true",
        help="run every episode to its time limit (default: an episode ends at success, which "
        "latches, so the success rates are the same; the mean returns then end there too)",
    )
    parser.add_argument("--automate-dir", default=None)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from envs import make_env
    from envs.insertion import default_config as env_default_config
    from srsa_jax.config import apply_overrides
    from srsa_jax.library import SkillLibrary
    from srsa_jax.tasks import task_set
    from srsa_jax.transfer import transfer_matrix

    library = SkillLibrary(args.library).require_existing()
    target_ids = task_set(args.targets, args.automate_dir)
    out = args.out or Path("runs") / "transfer" / args.targets.replace(",", "_")[:80]
    env_config = apply_overrides(env_default_config(), args.env_set)
    sources = [s.strip() for s in args.sources.split(",") if s.strip()] if args.sources else None
    result = transfer_matrix(
        library,
        target_ids,
        args.episodes,
        args.seed,
        args.chunk,
        out,
        source_ids=sources,
        env_factory=lambda ids: make_env(list(ids), env_config),
        announce=f"transfer matrix of {len(target_ids)} targets",
        fresh=args.fresh,
        stop_at_success=not args.full_episodes,
    )
    for problem in result.problems:
        print(f"skipped source {problem.task_id}: {problem.reason}", file=sys.stderr)
    print(
        f"{len(result.source_ids)} sources x {len(result.target_ids)} targets x "
        f"{args.episodes} episodes: {result.episodes_run:,} episodes run in "
        f"{format_duration(result.wall_s)} ({result.episodes_per_s:,.0f} episodes/s)"
    )
    for kind, path in result.paths.items():
        print(f"{kind}: {path}")
    return 0
