"""Every subcommand's --help renders: no argparse escapes ("%%") left in descriptions."""

import argparse

from srsa_jax.cli import build_parser


def all_parsers(parser: argparse.ArgumentParser):
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from all_parsers(sub)


def test_help_texts_have_no_escaped_percent():
    parsers = list(all_parsers(build_parser()))
    assert len(parsers) > 10
    for parser in parsers:
        text = parser.format_help()
        assert "%%" not in text, parser.prog
    evaluate = next(p for p in parsers if p.prog.endswith(" eval"))
    assert "Wilson 95% interval" in " ".join(evaluate.format_help().split())
