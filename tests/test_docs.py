"""Docs that cannot rot: every example of README.md and docs/*.md runs, or says why not.

The convention (a mark on the line before a code fence) is in ``tests/docs_blocks.py``. An
unmarked example runs here, from a temporary folder outside the clone, with the installed
package (``python -m hil`` stands for ``fkdrl``): a wrong import, a renamed option or a path
that exists only in the clone fails. An absolute ``/tmp/...`` path of an example is taken
inside that folder. A marked one is checked without running: every ``fkdrl`` option by the
real parser, a whole command line through parsing and the up-front checks (``fkdrl train``'s
settings and budget too) where it has no placeholder, a Python block's imports by running
them; ``slow`` examples run for real under ``--run-slow``. Inline ``fkdrl`` commands of the
prose are checked option by option.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from docs_blocks import (
    KINDS_WITH_REASON,
    ROOT,
    Block,
    block_commands,
    clone_paths,
    concrete,
    fkdrl_argv,
    inline_commands,
    is_example,
    page_name,
    pages,
    python_imports,
    python_strings,
    read_blocks,
    runnable,
)

from hil.cli import CliError, build_parser

PAGES = pages()
EXAMPLES = [b for page in PAGES for b in read_blocks(page)[0] if is_example(b)]
RUN = [b for b in EXAMPLES if runnable(b)]
CHECKED = [b for b in EXAMPLES if not runnable(b)]
SLOW_PAGES = sorted({b.page for b in EXAMPLES if b.kind == "slow"})
COMMAND_TIMEOUT_S = 300.0
"""Per command run here; the whole file runs in about two minutes on two idle cores."""


def _ids(blocks: list[Block]) -> list[str]:
    return [b.id for b in blocks]


def _env(tmp: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(MPLBACKEND="Agg", FKDRL_LOG_DIR=str(tmp / "crash-logs"))
    env.pop("PYTHONPATH", None)  # the installed package, not the clone's folders
    return env


def _in_tmp(argv: list[str], tmp: Path) -> list[str]:
    return [str(tmp) + w[4:] if w.startswith("/tmp/") else w for w in argv]


def _run_fkdrl(argv: list[str], cwd: Path, where: str, timeout: float | None) -> None:
    assert not cwd.resolve().is_relative_to(ROOT), f"{cwd} is inside the clone"
    proc = subprocess.run([sys.executable, "-m", "hil", *_in_tmp(argv, cwd)], cwd=cwd,
                          env=_env(cwd), capture_output=True, text=True, timeout=timeout,
                          check=False)
    assert proc.returncode == 0 and "internal error" not in proc.stderr, (
        f"{where}: `fkdrl {' '.join(argv)}` exited {proc.returncode} from a folder outside "
        f"the clone:\n{proc.stderr[-3000:]}")


def _run_python(code: str, cwd: Path, where: str, timeout: float | None) -> None:
    assert not cwd.resolve().is_relative_to(ROOT), f"{cwd} is inside the clone"
    script = cwd / "example.py"
    script.write_text(code, encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], cwd=cwd, env=_env(cwd),
                          capture_output=True, text=True, timeout=timeout, check=False)
    assert proc.returncode == 0, (f"{where}: the Python example failed from a folder outside "
                                  f"the clone:\n{proc.stderr[-3000:]}")


def _run_block(block: Block, cwd: Path, timeout: float | None) -> None:
    for argv in block.given:
        _run_fkdrl(argv, cwd, f"{block.id} (given)", timeout)
    if block.is_python:
        _run_python(block.code, cwd, block.id, timeout)
        return
    for argv in block_commands(block)[0]:
        _run_fkdrl(argv, cwd, block.id, timeout)


# -- the marks ---------------------------------------------------------------------------


def test_every_example_runs_or_says_why_not() -> None:
    problems = [p for page in PAGES for p in read_blocks(page)[1]]
    for b in EXAMPLES:
        if b.kind is not None or runnable(b):
            continue
        fk, other = block_commands(b)
        if other:
            why = f"commands the suite does not run: {'; '.join(other)[:200]}"
        else:
            why = "a command with a placeholder: " + next(
                " ".join(a) for a in fk if not concrete(a))[:200]
        problems.append(f"{b.id}: not run and not marked ({why}); make it run, or mark the "
                        "line before its fence: <!-- docs-test: KIND (why) -->, KIND one of "
                        f"{', '.join(KINDS_WITH_REASON)} (tests/docs_blocks.py)")
    assert not problems, "\n".join(problems)


def test_the_scan_finds_the_examples() -> None:
    # A parser that found nothing would pass every other test here.
    assert len(RUN) >= 5 and len(CHECKED) >= 20
    assert any(b.page.name == "README.md" and b.is_python for b in RUN)


# -- run for real ------------------------------------------------------------------------


@pytest.mark.parametrize("block", RUN, ids=_ids(RUN))
def test_example_runs_outside_the_clone(block: Block, tmp_path: Path) -> None:
    _run_block(block, tmp_path, COMMAND_TIMEOUT_S)


@pytest.mark.slow
@pytest.mark.parametrize("page", SLOW_PAGES, ids=[p.name for p in SLOW_PAGES])
def test_slow_examples_run_outside_the_clone(page: Path, tmp_path: Path) -> None:
    """A page's slow examples, in order, in one folder (a later one may use what an earlier
    one trained, as its reader would); those with placeholders are left to the parser."""
    ran = 0
    for block in (b for b in EXAMPLES if b.page == page and b.kind == "slow"):
        fk, other = block_commands(block)
        if block.is_python or (fk and not other and all(concrete(a) for a in fk)):
            _run_block(block, tmp_path, None)
            ran += 1
    if not ran:
        pytest.skip("every slow example of the page holds placeholders: checked by the parser")


CHEAP = (("robots",), ("fk",), ("policies", "list"), ("calibrate", "show"), ("bus", "ports"),
         ("--help",), ("--version",))
"""Verbs whose inline commands of the prose run here for real: they take a second or two."""


def test_cheap_inline_commands_run(tmp_path: Path) -> None:
    ran: list[list[str]] = []
    for page in PAGES:
        for where, text in inline_commands(page):
            argv = fkdrl_argv(text)
            # A verb named in passing (`fkdrl robots check`) is not a command to run.
            if argv and argv not in ran and concrete(argv) and \
                    any(tuple(argv[:len(c)]) == c for c in CHEAP) and parse_problem(argv) is None:
                _run_fkdrl(argv, tmp_path, where, COMMAND_TIMEOUT_S)
                ran.append(argv)
    assert len(ran) >= 3, ran


# -- checked without running ---------------------------------------------------------------


PARSER = build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def option_problems(argv: list[str], parser: argparse.ArgumentParser = PARSER,
                    prefix: str = "fkdrl") -> list[str]:
    """Whether the verb exists and every ``--option`` is one of its own (alternatives as in
    ``fkdrl run/demo`` or ``ls|show`` each checked)."""
    words = list(argv)
    while words and (choices := _subcommands(parser)) and not words[0].startswith("-"):
        alternatives = re.split(r"[/|]", words[0])
        unknown = [a for a in alternatives if a not in choices]
        if unknown:
            return [f"`{prefix} {unknown[0]}`: no such command (known: {', '.join(choices)})"]
        if len(alternatives) > 1:
            return [p for a in alternatives
                    for p in option_problems(words[1:], choices[a], f"{prefix} {a}")]
        parser, prefix, words = choices[words[0]], f"{prefix} {words[0]}", words[1:]
    known = set(parser._option_string_actions)
    options = {o for w in words for o in re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", w)}
    return [f"`{prefix}` has no option {o}" for o in sorted(options - known)]


def parse_problem(argv: list[str]) -> str | None:
    """What the parser and the verb's up-front checks refuse in a whole command line."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as done:
            return err.getvalue().strip() or None if done.code else None
    try:
        check = getattr(args, "check_args", None)
        if check is not None:
            check(args)
        if getattr(args, "command", None) == "train" and not getattr(args, "resume", False):
            from hil.cli.train import train_config

            train_config(args)
    except CliError as refused:
        return str(refused)
    return None


def _command_problems(block: Block, argvs: list[list[str]]) -> list[str]:
    problems: list[str] = []
    for argv in argvs:
        text = f"fkdrl {' '.join(argv)}"[:160]
        problems += [f"{block.id}: {text}: {p}" for p in option_problems(argv)]
        if concrete(argv) and not problems:
            why = parse_problem(argv)
            if why:
                problems.append(f"{block.id}: {text}: {why}")
    return problems


@pytest.mark.parametrize("block", CHECKED, ids=_ids(CHECKED))
def test_example_not_run_is_checked(block: Block, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # relative outputs are checked where they would be written
    if block.is_python:
        _run_python(python_imports(block.code), tmp_path, f"{block.id} (its imports)",
                    COMMAND_TIMEOUT_S)
        return
    problems = _command_problems(block, block_commands(block)[0])
    assert not problems, "\n".join(problems)


def test_no_example_names_a_path_of_the_clone() -> None:
    problems = []
    for b in EXAMPLES:
        made: set[str] = set()
        for argv in [*b.given, *block_commands(b)[0]]:
            problems += [f"{b.id}: fkdrl {argv[0]} ... {p}" for p in clone_paths(argv, made)]
        if b.is_python:
            problems += [f"{b.id}: Python {p!r}" for p in clone_paths(python_strings(b.code),
                                                                      made)]
    for page in PAGES:
        for where, text in inline_commands(page):
            argv = fkdrl_argv(text) or []
            problems += [f"{where}: `{text}`: {p}" for p in clone_paths(argv, set())]
    assert not problems, ("paths that exist only inside the clone (a shipped file has a "
                          "shipped: name):\n" + "\n".join(problems))


@pytest.mark.parametrize("page", PAGES, ids=[page_name(p) for p in PAGES])
def test_inline_commands_name_real_options(page: Path) -> None:
    problems = []
    for where, text in inline_commands(page):
        argv = fkdrl_argv(text)
        if argv is not None:
            problems += [f"{where}: `{text}`: {p}" for p in option_problems(argv)]
    assert not problems, "\n".join(problems)


# -- the convention itself -----------------------------------------------------------------

PAGE = """\
```python
x = 1
```
<!-- docs-test: continues -->
```python
print(x)
```
```
fkdrl robots list
```
```
fkdrl episodes diagnose DIR [--json]
```
<!-- docs-test: hardware -->
```sh
fkdrl bus scan --port /dev/ttyUSB0 --protocol feetech
```
<!-- docs-test: hardware (a real arm) -->

text, then a fence two lines on
```
$ fkdrl demo
fkdrl: error: fkdrl demo needs pybullet
fkdrl demo: arm4 on the mock robot
```
<!-- docs-test: given `fkdrl run --robot arm4 --port simservo://arm4 --policy arm4 --out runs/run-…` -->
```
fkdrl episodes ls runs/run-…
```
```sh
make test
```
"""


def test_the_convention_on_a_page(tmp_path: Path) -> None:
    page = tmp_path / "page.md"
    page.write_text(PAGE, encoding="utf-8")
    blocks, problems = read_blocks(page)
    assert [b.line for b in blocks] == [1, 5, 8, 11, 15, 21, 27, 30]
    first, joined, robots, synopsis, unreasoned, prompted, given, _ = blocks
    assert runnable(first) and runnable(joined) and joined.code == "x = 1\nprint(x)\n"
    assert runnable(robots) and block_commands(robots)[0] == [["robots", "list"]]
    assert not runnable(synopsis) and synopsis.kind is None  # unmarked and not run: refused
    assert problems == ["page.md:15: docs-test: hardware: say why in brackets, e.g. "
                        "'docs-test: hardware (needs a real arm)'",
                        "page.md:18: a docs-test mark that is not on the line just before a "
                        "code fence"]
    assert not runnable(unreasoned)
    assert block_commands(prompted) == ([["demo"]], [])  # output lines are no commands
    assert runnable(given) and given.given[0][-1] == "runs/run-…"
    assert [b.line for b in blocks if is_example(b)] == [1, 5, 8, 11, 15, 21, 27]


def test_options_and_paths_are_checked() -> None:
    assert option_problems(["run", "--robot", "arm4", "--polcy", "arm4"]) == [
        "`fkdrl run` has no option --polcy"]
    assert option_problems(["calibrate", "servos"])[0].startswith(
        "`fkdrl calibrate servos`: no such command")
    assert option_problems(["run/demo", "--correction", "dls"]) == []
    assert option_problems(["episodes", "ls|show", "--nope"]) == [
        "`fkdrl episodes ls` has no option --nope", "`fkdrl episodes show` has no option --nope"]
    assert parse_problem(["fk", "--robot", "arm4", "--q", "0,0,0,0"]) is None
    assert "--q" in (parse_problem(["fk", "--robot", "arm4"]) or "")
    refused = parse_problem(["train", "--robot", "arm4", "--steps", "100", "--set",
                             "table_regg=1", "--out", "r"])
    assert refused is not None and "table_regg" in refused
    made: set[str] = set()
    assert clone_paths(["eval", "--policy", "policies/shipped/arm4.onnx"], made) == [
        "policies/shipped/arm4.onnx"]
    assert clone_paths(["export", "--run", "r", "--out", "policies/shipped/arm4.onnx"],
                       made) == []
    assert clone_paths(["eval", "--policy", "policies/shipped/arm4.onnx"], made) == []
