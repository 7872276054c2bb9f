"""Every option of every subcommand says what it does in ``--help``."""
import argparse

import pytest

from warp_metaboly.cli import build_parser


def _parsers(p, path=("warp-metaboly",)):
    """(command path, parser) of ``p`` and every subcommand below it."""
    yield path, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _parsers(sub, path + (name,))


PARSERS = list(_parsers(build_parser()))


def test_every_subcommand_is_walked():
    names = {" ".join(path[1:]) for path, _ in PARSERS}
    assert {"run", "demo", "sweep", "plot", "check", "bench", "theory"} <= names


@pytest.mark.parametrize("path,parser", PARSERS, ids=[" ".join(p[1:]) or "top" for p, _ in PARSERS])
def test_every_option_has_help(path, parser):
    missing = [a.option_strings[0] if a.option_strings else a.dest
               for a in parser._actions
               if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))
               and not (a.help and a.help.strip() and a.help is not argparse.SUPPRESS)]
    assert not missing, f"{' '.join(path)}: options without help text: {', '.join(missing)}"
    parser.format_help()            # and the help renders (no bad % in a help string)
