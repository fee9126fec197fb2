"""Every ``--help`` shows the real defaults, generated from the parser (never typed in a help
text, where it could drift from the code)."""

from __future__ import annotations

import argparse
import re
from collections.abc import Iterator

import pytest

from hil.cli import CliParser, build_parser, default_text, main, shows_default


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
             ) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def _flat(text: str) -> str:
    return re.sub(r"\s+", " ", text)


PARSERS = list(_parsers(build_parser()))


def test_the_walk_reaches_the_verbs() -> None:
    paths = {" ".join(p) for p, _ in PARSERS}
    assert {"train", "bus scan", "demo", "episodes show", "calibrate wizard"} <= paths
    assert all(isinstance(p, CliParser) for _, p in PARSERS)


@pytest.mark.parametrize(("path", "parser"), PARSERS, ids=[" ".join(p) or "fkdrl"
                                                            for p, _ in PARSERS])
def test_help_shows_each_default_once_from_the_code(path: tuple[str, ...],
                                                    parser: argparse.ArgumentParser) -> None:
    text = _flat(parser.format_help())
    for action in parser._actions:
        if not shows_default(action):
            continue
        flag = action.option_strings[0] if action.option_strings else action.dest
        assert f"(default: {default_text(action)})" in text or \
            f"default: {default_text(action)}" in text, f"{flag} hides its default"
        # The default is the parser's, appended by the formatter: a help text that types its
        # own would say it twice, and drift the day the code changes.
        typed = re.compile(rf"\(default\)|default:?\s+{re.escape(default_text(action))}\b")
        assert not typed.search(action.help or ""), \
            f"{' '.join(path)} {flag}: the help text types its default: {action.help!r}"


def test_defaults_set_by_the_verb_are_the_ones_shown(capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    # demo runs 10 episodes (its set_defaults), although the shared loop options say 1.
    assert main(["demo", "--help"]) == 0
    text = _flat(capsys.readouterr().out)
    assert re.search(r"--episodes EPISODES episodes to run \(default: 10\)", text), text
    assert main(["train", "--help"]) == 0
    text = _flat(capsys.readouterr().out)
    assert "(default: fkg-td3)" in text and "(default: fast)" in text


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert re.fullmatch(r"fkdrl \S+\n", capsys.readouterr().out)


def test_a_default_id_list_reads_as_ranges() -> None:
    action = argparse.Action(["--ids"], "ids", default=[*range(0, 254), 300, 302, 303])
    assert default_text(action) == "0-253,300,302-303"
    assert default_text(argparse.Action(["--x"], "x", default=[0.5, 1.0])) == "0.5,1.0"
