"""Configs are ml_collections.ConfigDicts from one `default_config()` per env and agent.

The CLI overrides any value with `--set dotted.key=value` (repeatable); values are parsed as
Python literals when they look like one, else kept as strings.
"""

import ast
from collections.abc import Iterable

from ml_collections import ConfigDict

from srsa_jax.errors import SrsaError


def parse_value(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def add_override_option(parser, flag: str, config: str, example: str = "") -> None:
    """Adds the repeatable `flag KEY=VALUE` option (a list, for `apply_overrides`) to an argparse
    parser; `config` names the config it overrides in the help, `example` shows one override."""
    example = f", e.g. {flag} {example}" if example else ""
    parser.add_argument(
        flag, action="append", default=[], metavar="KEY=VALUE",
        help=f"{config} override{example} (repeatable)",
    )  # fmt: skip


def apply_overrides(config: ConfigDict, overrides: Iterable[str]) -> ConfigDict:
    """Returns a copy of `config` with each `key.sub=value` applied; unknown keys are errors."""
    config = ConfigDict(config.to_dict())
    for item in overrides or ():
        if "=" not in item:
            raise SrsaError(f"override {item!r} is not of the form key=value (e.g. ppo.lr=3e-4)")
        key, raw = item.split("=", 1)
        node = config
        parts = key.strip().split(".")
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], ConfigDict):
                raise SrsaError(
                    f"unknown config key {key!r}; known: {', '.join(sorted(node.keys()))}"
                )
            node = node[part]
        leaf = parts[-1]
        if leaf not in node:
            raise SrsaError(f"unknown config key {key!r}; known: {', '.join(sorted(node.keys()))}")
        value = parse_value(raw)
        old = node[leaf]
        if isinstance(old, float) and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        node[leaf] = value
    return config
