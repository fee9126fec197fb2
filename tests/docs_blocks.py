"""The examples of README.md and docs/*.md, as tests/test_docs.py runs and checks them.

A fenced code block is an *example* when it is a Python block (```` ```python ````) or has an
``fkdrl`` command line in it (a shell block of other programs alone, ``pip``, ``make``,
``pytest`` or ``bench/`` scripts, is not; in a shell block with an ``fkdrl`` command every line
is a command to run). The suite runs every example (from a folder outside the clone) unless the
line just before its fence marks it, visibly in the source and invisibly on the rendered
page::

    <!-- docs-test: hardware (needs a real arm on /dev/ttyUSB0) -->
    <!-- docs-test: slow (trains for 6 minutes) -->
    <!-- docs-test: repo (bench/ scripts and make targets of the clone) -->
    <!-- docs-test: network (installs from the package index) -->
    <!-- docs-test: synopsis (placeholders in capitals, options in brackets) -->
    <!-- docs-test: output (what the command prints) -->
    <!-- docs-test: continues -->
    <!-- docs-test: given `fkdrl run ... --out runs/run-1` -->

``hardware``, ``slow``, ``repo``, ``network``, ``synopsis`` and ``output`` say why the block
is not run and need that reason in brackets; their ``fkdrl`` commands are still checked by
the real argument parser (every option, and a whole command line through parsing and the
up-front checks where it has no placeholder), their Python blocks by running their imports. ``slow`` blocks run
for real under ``--run-slow``. ``continues`` joins a Python block to the page's previous one.
``given`` names ``fkdrl`` commands (each in backticks) that make what the block works on;
they run before it, in the same folder.
"""

from __future__ import annotations

import ast
import re
import shlex
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
"""The clone: the pages are read from it, their examples never run in it."""

KINDS_WITH_REASON = ("hardware", "slow", "repo", "network", "synopsis", "output")
KINDS = (*KINDS_WITH_REASON, "continues", "given")
MARK = re.compile(r"^\s*<!--\s*docs-test:\s*(?P<kind>[a-z]+)\s*(?P<rest>.*?)\s*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>[\w+-]*)\s*$")
SHELL_LANGS = ("sh", "bash", "shell", "console")
PYTHON_LANGS = ("python", "py")

# Tokens that stand for something the reader fills in: a command holding one is checked
# option by option, never parsed whole or run.
PLACEHOLDER = re.compile(r"^(\.\.\.|…)$|…|^[\[({]|[\])}]$|\||^[A-Z][A-Z0-9_]*(\.[a-z]+)?$"
                         r"|^[A-Z][A-Z0-9_]*=[A-Z]+$|=[A-Z][A-Z0-9_]*$")
# The top folders of the clone that hold tracked files: a relative path into one of them in
# an example is a path that exists only in the clone (run elsewhere, it names nothing).
CLONE_FOLDERS = ("policies", "calibration", "hil", "firmware_protocol", "tests", "bench",
                 "docs")


@dataclass
class Block:
    """One fenced block: its page, the line of its opening fence (1-based), language, body
    lines and the mark before it (``kind``, the rest of the mark's text)."""

    page: Path
    line: int
    lang: str
    body: list[str]
    kind: str | None = None
    note: str = ""
    joined: list[Block] = field(default_factory=list)

    @property
    def id(self) -> str:
        return f"{page_name(self.page)}:{self.line}"

    @property
    def is_python(self) -> bool:
        return self.lang in PYTHON_LANGS

    @property
    def code(self) -> str:
        """The Python source, with the blocks this one continues before it."""
        return "\n".join(line for b in [*self.joined, self] for line in b.body) + "\n"

    @property
    def reason(self) -> str:
        m = re.match(r"^\((.+)\)$", self.note)
        return m.group(1).strip() if m else ""

    @property
    def given(self) -> list[list[str]]:
        """The ``given`` commands, as argument lists after ``fkdrl``."""
        return [fkdrl_argv(c) or [] for c in re.findall(r"`([^`]+)`", self.note)] \
            if self.kind == "given" else []


def page_name(page: Path) -> str:
    """The page's name in messages: its path in the clone."""
    return str(page.relative_to(ROOT)) if page.is_relative_to(ROOT) else page.name


def pages() -> list[Path]:
    """README.md and every page of docs/ (docs/testing.md too, once it exists)."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def read_blocks(page: Path) -> tuple[list[Block], list[str]]:
    """The page's fenced blocks, and the problems of its marks (a mark of an unknown kind,
    without its reason, or not just before a fence)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    blocks: list[Block] = []
    problems: list[str] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        mark = MARK.match(lines[i])
        if mark and not (i + 1 < len(lines) and FENCE.match(lines[i + 1])):
            problems.append(f"{page_name(page)}:{i + 1}: a docs-test mark that is not "
                            "on the line just before a code fence")
        if not m:
            i += 1
            continue
        start, body = i, []
        i += 1
        while i < len(lines) and not re.match(r"^\s*```\s*$", lines[i]):
            body.append(lines[i][len(m.group("indent")):] if lines[i].startswith(
                m.group("indent")) else lines[i].lstrip())
            i += 1
        block = Block(page, start + 1, m.group("lang"), body)
        before = MARK.match(lines[start - 1]) if start else None
        if before:
            block.kind, block.note = before.group("kind"), before.group("rest")
            at = f"{block.id}: docs-test: {block.kind}"
            if block.kind not in KINDS:
                problems.append(f"{at}: unknown kind (known: {', '.join(KINDS)})")
            elif block.kind in KINDS_WITH_REASON and not block.reason:
                problems.append(f"{at}: say why in brackets, e.g. "
                                f"'docs-test: {block.kind} (needs a real arm)'")
            elif block.kind == "given" and not block.given:
                problems.append(f"{at}: name the commands it needs in backticks")
            elif block.kind == "continues":
                previous = [b for b in blocks if b.is_python]
                if not block.is_python or not previous:
                    problems.append(f"{at}: only a Python block continues an earlier "
                                    "Python block of its page")
                else:
                    block.joined = [*previous[-1].joined, previous[-1]]
        blocks.append(block)
        i += 1
    return blocks, problems


def logical_lines(body: list[str]) -> list[str]:
    """The block's lines with backslash continuations joined."""
    out: list[str] = []
    pending = ""
    for line in body:
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        out.append(pending + line)
        pending = ""
    if pending:
        out.append(pending)
    return [line for line in out if line.strip()]


def fkdrl_argv(line: str) -> list[str] | None:
    """The arguments after ``fkdrl`` of a command line (``$ `` prompt, ``nice -n 19``, a path
    to the executable and a trailing ``# comment`` allowed), else ``None``."""
    text = line.strip()
    if text.startswith("$ "):
        text = text[2:]
    try:
        words = shlex.split(text, comments=True)
    except ValueError:
        words = text.split()
    while words[:1] == ["nice"]:
        words = words[3:] if words[1:2] == ["-n"] else words[1:]
    if not words or words[0].rsplit("/", 1)[-1] != "fkdrl" or len(words) < 2:
        return None
    verb = words[1]
    if not (verb.startswith("-") or re.fullmatch(r"[a-z][a-z-]*([/|][a-z][a-z-]*)*", verb)):
        return None  # "fkdrl: error: ...", "fkdrl demo: arm4 on the mock robot" (output)
    return words[1:]


def block_commands(block: Block) -> tuple[list[list[str]], list[str]]:
    """``(fkdrl commands, other command lines)`` of a block. With a ``$`` prompt only the
    prompted lines are commands (the rest is output); in a shell block every line is one;
    in a block without a language only the ``fkdrl`` lines are."""
    lines = logical_lines(block.body)
    if any(line.startswith("$ ") for line in lines):
        lines = [line for line in lines if line.startswith("$ ")]
    elif block.lang not in SHELL_LANGS:
        lines = [line for line in lines if fkdrl_argv(line) is not None]
    fk: list[list[str]] = []
    other: list[str] = []
    for line in lines:
        if line.lstrip().startswith("#"):
            continue
        argv = fkdrl_argv(line)
        if argv is None:
            other.append(line.strip())
        else:
            fk.append(argv)
    return fk, other


def is_example(block: Block) -> bool:
    return block.is_python or bool(block_commands(block)[0])


def concrete(argv: list[str], made: frozenset[str] = frozenset()) -> bool:
    """Whether a command has no placeholder (``...``, ``[--opt]``, ``DIR``, ``--seed S``);
    ``made``: paths a ``given`` command wrote, which are no placeholders (``runs/run-…``)."""
    return not any(PLACEHOLDER.search(word) for word in argv
                   if not any(word == m or word.startswith(m + "/") for m in made))


def given_outputs(block: Block) -> frozenset[str]:
    """What the block's ``given`` commands write (their ``--out``)."""
    return frozenset(argv[i + 1] for argv in block.given for i in range(len(argv) - 1)
                     if argv[i] == "--out")


def runnable(block: Block) -> bool:
    """Whether the suite runs the block: unmarked (or ``given``) Python, or ``fkdrl``
    commands only, none with a placeholder."""
    if block.kind not in (None, "given", "continues"):
        return False
    if block.is_python:
        return True
    fk, other = block_commands(block)
    made = given_outputs(block)
    return bool(fk) and not other and all(concrete(a, made) for a in fk)


def inline_commands(page: Path) -> list[tuple[str, str]]:
    """``(where, text)`` of every inline code span of the page's prose that is an ``fkdrl``
    command (spans may wrap lines; a table's ``\\|`` is a ``|``)."""
    text = page.read_text(encoding="utf-8")
    prose = re.sub(r"(?ms)^\s*```.*?^\s*```\s*$", lambda m: "\n" * m.group(0).count("\n"),
                   text)
    out = []
    for m in re.finditer(r"`([^`]+)`", prose):
        span = m.group(1).replace("\\|", "|").replace("\n", " ")
        if re.match(r"^\s*(\S*/)?fkdrl\s+[a-z-]", span):
            line = prose.count("\n", 0, m.start()) + 1
            out.append((f"{page_name(page)}:{line}", span))
    return out


def python_strings(code: str) -> list[str]:
    """The string constants of a Python block (where a path would be)."""
    return [n.value for n in ast.walk(ast.parse(code))
            if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def python_imports(code: str) -> str:
    """The block's top-level imports alone, as a program."""
    tree = ast.parse(code)
    return "\n".join(ast.unparse(n) for n in tree.body
                     if isinstance(n, ast.Import | ast.ImportFrom)) + "\n"


def clone_paths(argv: list[str], made: set[str]) -> list[str]:
    """The words of a command that are relative paths to files of the clone
    (``policies/shipped/arm4.onnx``, ``calibration/shipped/arm4-mock.json``) that no earlier
    command of its block made; ``made`` gains what this one writes (``--out``)."""
    out = []
    for i, word in enumerate(argv):
        value = word.split("=", 1)[-1]
        if i and argv[i - 1] == "--out":
            made.add(value)
            continue
        first = value.split("/", 1)[0]
        if "/" not in value or value.startswith(("/", "~", ".")) or first not in CLONE_FOLDERS:
            continue
        if (ROOT / value).exists() and value not in made:
            out.append(value)
    return out
