"""`shaketable --help` and every subcommand's --help describe every option."""

import argparse

import pytest

from controller.cli import BENCH, COMMANDS, build_parser


def _sub(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return action.choices[name]


def _undocumented(parser: argparse.ArgumentParser) -> list[str]:
    missing = []
    for a in parser._actions:
        if isinstance(a, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if not (a.help and a.help.strip()) and a.help != argparse.SUPPRESS:
            missing.append("/".join(a.option_strings) or a.dest)
    return missing


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_of_every_subcommand_has_help(name):
    parser = _sub(build_parser([name]), name)
    assert parser.description
    assert _undocumented(parser) == []


@pytest.mark.parametrize("name", sorted(BENCH))
def test_every_bench_option_has_help(name):
    parser = _sub(_sub(build_parser(["bench", name]), "bench"), name)
    assert _undocumented(parser) == []


def test_top_level_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser(["--help"]).parse_args(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in [*COMMANDS, "bench"]:
        assert name in out
