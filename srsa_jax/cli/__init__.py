"""The `srsa` command. Each subcommand lives in its own module with `register(subparsers)`."""

import argparse
import importlib
import sys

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
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="srsa", description=__doc__)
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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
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
