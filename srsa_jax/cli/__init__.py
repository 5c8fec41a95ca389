"""The `srsa` command. Each subcommand lives in its own module with `register(subparsers)`."""

import argparse
import importlib
import os
import sys
from pathlib import Path

from srsa_jax import compile_cache
from srsa_jax.errors import SrsaError

# Modules under srsa_jax/cli/ that add subcommands, in the order `srsa --help` lists them.
SUBCOMMAND_MODULES = (
    "tasks",
    "render",
    "disassembly",
    "train",
    "evaluate",
    "features",
    "predictor",
    "retrieve",
    "library",
    "transfer_matrix",
    "adapt",
    "continual",
    "cluster",
)


def _add_distributed_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "several hosts", "jax.distributed for one run over several processes (docs/multi-gpu.md)"
    )
    group.add_argument(
        "--distributed",
        action="store_true",
        help="initialise jax.distributed first (also SRSA_DISTRIBUTED=1)",
    )
    group.add_argument("--coordinator", default=None, help="host:port of process 0")
    group.add_argument("--num-processes", default=None, help="number of processes")
    group.add_argument("--process-id", default=None, help="this process's index, 0..N-1")
    group.add_argument("--local-device-ids", default=None, help="GPUs this process uses, e.g. 0,1")


def _maybe_initialize_distributed(args) -> None:
    from srsa_jax import distributed

    if not distributed.enabled(args.distributed):
        return
    settings = distributed.settings_from(
        args.coordinator, args.num_processes, args.process_id, args.local_device_ids
    )
    print(f"srsa: {distributed.initialize(settings).describe()}", file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="srsa", description=__doc__)
    parser.add_argument(
        "--max-hole-opening",
        type=float,
        metavar="MM",
        default=None,
        help="accept AutoMate tasks whose convex pieces open the hole by up to MM (default 0.2; "
        "inf: any); also $SRSA_MAX_HOLE_OPENING_MM",
    )
    _add_distributed_flags(parser)
    subparsers = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(f"srsa_jax.cli.{name}")
        except ModuleNotFoundError as err:
            if err.name == f"srsa_jax.cli.{name}":
                continue
            raise
        module.register(subparsers)
    return parser


def absolute_paths(args: argparse.Namespace) -> argparse.Namespace:
    """Every Path argument (or list of them) made absolute against the working directory, once,
    here: code below may hand them to orbax (which refuses relative paths) or to Ray workers
    (which run elsewhere)."""
    for name, value in vars(args).items():
        if isinstance(value, Path):
            setattr(args, name, value.expanduser().absolute())
        elif isinstance(value, list) and value and all(isinstance(v, Path) for v in value):
            setattr(args, name, [v.expanduser().absolute() for v in value])
    return args


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = absolute_paths(parser.parse_args(argv))
    if args.max_hole_opening is not None:
        from srsa_jax.tasks.automate import MAX_HOLE_OPENING_ENV

        os.environ[MAX_HOLE_OPENING_ENV] = repr(args.max_hole_opening)
    try:
        _maybe_initialize_distributed(args)
        compile_cache.enable()
        return int(args.func(args) or 0)
    except SrsaError as err:
        print(f"srsa: error: {err}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `srsa tasks list | head`
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print("srsa: interrupted; everything written so far is kept and resumable", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
