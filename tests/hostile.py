"""The hostile values and files of ``tests/test_hostile_verbs.py``, the watchdog that ends a case
that hangs, and the snapshots that show whether a case changed a file it must not.

Every generator takes a :class:`random.Random` (seeded by the test module), so a case is made
again byte for byte from its seed and name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import random
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# -- numbers as a command line gives them ----------------------------------------------------

NEVER_NUMBERS = ("nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e309", "-1e309",
                 "9" * 40, "-" + "9" * 40, "1" * 5000, "abc", "", " ", "1e", "0x10", "--1",
                 "1,5", "None", "true", "1e308", "-1e308", "\u221e", "1/2")
"""Values no numeric option of fkdrl takes: not numbers, not finite, or past every bound."""
MAYBE_NUMBERS = ("0", "-0", "-1", "1", "0.5", "1e-320", "2147483648", "\uff11", "1_0",
                 " 5", "2.0")
"""Values an option may take or refuse, depending on its range."""


def numbers(rng: random.Random, never: int = 5, maybe: int = 2) -> list[tuple[str, bool]]:
    """``never`` values from :data:`NEVER_NUMBERS` (``True``: must be refused) and ``maybe``
    from :data:`MAYBE_NUMBERS` (``False``: refused or taken)."""
    return ([(v, True) for v in rng.sample(NEVER_NUMBERS, never)]
            + [(v, False) for v in rng.sample(MAYBE_NUMBERS, maybe)])


WRONG_VALUES: tuple[Any, ...] = ([], {}, "x", -1, 0, 1e308, -1e308, None, True, [[[[1]]]],
                                 {"a": {"b": {"c": 1}}}, "9" * 3000, 2**70, 0.5, ["a", 1])
"""JSON and YAML values of the wrong type, sign or size for a field."""


# -- damaged files -----------------------------------------------------------------------------


@dataclass(frozen=True)
class Damage:
    """One way to damage a file: ``make(valid bytes, rng) -> bytes``; ``refuse``: the verb
    must refuse the result (``False``: it may also take it, as a truncated file that is
    still valid)."""

    name: str
    make: Callable[[bytes, random.Random], bytes]
    refuse: bool = True


def _truncated(raw: bytes, rng: random.Random) -> bytes:
    return raw[:rng.randrange(1, max(2, len(raw) - 1))]


def _flipped(raw: bytes, rng: random.Random) -> bytes:
    """Bytes of the middle of ``raw`` overwritten with random ones (a bad sector)."""
    out = bytearray(raw)
    start = rng.randrange(len(out) // 4, max(len(out) // 4 + 1, 3 * len(out) // 4))
    for i in range(start, min(len(out), start + max(8, len(out) // 50))):
        out[i] = rng.randrange(256)
    return bytes(out)


def _non_utf8(raw: bytes, rng: random.Random) -> bytes:
    cut = rng.randrange(0, max(1, len(raw)))
    return raw[:cut] + b"\xff\xfe\xc3\x28" + raw[cut:]


BINARY_DAMAGE = (
    Damage("empty", lambda raw, rng: b""),
    Damage("truncated", _truncated),
    Damage("random-bytes", lambda raw, rng: rng.randbytes(rng.randrange(1, 4096))),
    # Bytes flipped inside a tensor's or a column's data may leave a file that reads.
    Damage("flipped", _flipped, refuse=False),
    Damage("text", lambda raw, rng: b"this is not the file you are looking for\n"),
    Damage("json", lambda raw, rng: b'{"format": "fkdrl", "version": 1}'),
    Damage("zeros-16MiB", lambda raw, rng: bytes(16 << 20)),
)
"""Damage to a binary file (Parquet, ONNX, torch weights)."""


def _json_of(raw: bytes) -> Any:
    return json.loads(raw.decode("utf-8"))


def _dump(data: Any) -> bytes:
    return json.dumps(data).encode()


def _top_keys(raw: bytes) -> list[str]:
    data = _json_of(raw)
    return sorted(data) if isinstance(data, dict) else []


def _wrong_field(raw: bytes, rng: random.Random) -> bytes:
    data = _json_of(raw)
    if isinstance(data, dict) and data:
        data[rng.choice(sorted(data))] = rng.choice(WRONG_VALUES)
    return _dump(data)


def _deep_field(raw: bytes, rng: random.Random) -> bytes:
    """A field of the object, several levels down, replaced with a wrong value."""
    data = _json_of(raw)
    node = data
    for _ in range(4):
        keys = sorted(node) if isinstance(node, dict) else []
        if not keys:
            break
        key = rng.choice(keys)
        if not isinstance(node[key], dict) or rng.random() < 0.3:
            node[key] = rng.choice(WRONG_VALUES)
            break
        node = node[key]
    return _dump(data)


def _dup_key(raw: bytes, rng: random.Random) -> bytes:
    keys = _top_keys(raw)
    if not keys:
        return b'{"a": 1, "a": 2}'
    key = rng.choice(keys)
    data = _json_of(raw)
    text = json.dumps(data)
    return (text[:-1] + f", {json.dumps(key)}: {json.dumps(rng.choice(WRONG_VALUES))}}}").encode()


def _nan_field(raw: bytes, rng: random.Random) -> bytes:
    keys = _top_keys(raw)
    text = json.dumps(_json_of(raw))
    if not keys:
        return b"NaN"
    key = rng.choice(keys)
    return (text[:-1] + f', "{key}": {rng.choice(["NaN", "Infinity", "-Infinity"])}}}').encode()


def _huge_int_field(raw: bytes, rng: random.Random) -> bytes:
    """A 5,000-digit number where a field was (Python refuses to read ints past 4,300
    digits: a ``ValueError`` that is no ``JSONDecodeError``)."""
    keys = _top_keys(raw)
    text = json.dumps(_json_of(raw))
    digits = "7" * rng.randrange(4400, 6000)
    if not keys:
        return digits.encode()
    return (text[:-1] + f', "{rng.choice(keys)}": {digits}}}').encode()


JSON_DAMAGE = (
    *BINARY_DAMAGE[:4],
    Damage("non-utf8", _non_utf8),
    Damage("utf8-bom", lambda raw, rng: b"\xef\xbb\xbf" + raw, refuse=False),
    Damage("whitespace", lambda raw, rng: b"   \n\t  "),
    Damage("null", lambda raw, rng: b"null"),
    Damage("list", lambda raw, rng: b"[1, 2, 3]"),
    Damage("string", lambda raw, rng: b'"run"'),
    Damage("number", lambda raw, rng: b"42"),
    Damage("nested-lists", lambda raw, rng: b"[" * 200_000 + b"]" * 200_000),
    Damage("nested-objects", lambda raw, rng: b'{"a":' * 100_000 + b"1" + b"}" * 100_000),
    Damage("nested-unclosed", lambda raw, rng: b"[" * rng.randrange(50_000, 300_000)),
    Damage("huge-int", _huge_int_field),
    Damage("nan", _nan_field),
    Damage("dup-key", _dup_key),
    Damage("wrong-field", _wrong_field, refuse=False),
    Damage("wrong-deep-field", _deep_field, refuse=False),
    # Past every bound of a file of a few kB (a LeRobot calibration's 1 MiB), within that of
    # a file that may grow (a long run's run.json, 64 MiB).
    Damage("oversized", lambda raw, rng: raw + b" " * (2 << 20), refuse=False),
    Damage("long-string", lambda raw, rng: _dump({"x": "y" * (2 << 20)}), refuse=False),
)
"""Damage to a JSON file. ``wrong-field`` and ``oversized`` may leave a file a verb can use
(a field it does not read; JSON with trailing blanks)."""

YAML_DAMAGE = (
    Damage("truncated", _truncated, refuse=False),  # YAML cut anywhere may still be YAML
    BINARY_DAMAGE[2],
    Damage("flipped", _flipped, refuse=False),
    Damage("non-utf8", _non_utf8),
    Damage("tag-python", lambda raw, rng: b'runner: !!python/object/apply:os.system ["touch '
           b'PWNED"]\n'),
    Damage("tag-custom", lambda raw, rng: b"runner: !robot {rate_hz: 5}\n"),
    Damage("tag-binary", lambda raw, rng: b"runner: {rate_hz: !!binary aGVsbG8=}\n"),
    Damage("tag-set", lambda raw, rng: b"runner: !!set {a, b}\n"),
    Damage("alias", lambda raw, rng: b"a: &x {rate_hz: 5}\nrunner: *x\n"),
    Damage("alias-bomb", lambda raw, rng: b"".join(
        [b"a0: &a0 [x, x, x, x, x, x, x, x, x]\n"]
        + [f"a{i}: &a{i} [*a{i-1}, *a{i-1}, *a{i-1}, *a{i-1}, *a{i-1}, *a{i-1}, *a{i-1}, "
           f"*a{i-1}, *a{i-1}]\n".encode() for i in range(1, 10)]
        + [b"runner: {observe_pose: *a9}\n"])),
    Damage("merge-key", lambda raw, rng: b"base: &b {rate_hz: 5}\nrunner: {<<: *b}\n"),
    Damage("dup-key", lambda raw, rng: b"runner: {rate_hz: 100}\nrunner: {rate_hz: 5}\n"),
    Damage("dup-field", lambda raw, rng: b"runner:\n  rate_hz: 100\n  rate_hz: 5\n"),
    Damage("two-documents", lambda raw, rng: b"runner: {rate_hz: 100}\n---\nbus: {}\n"),
    Damage("flow-nested", lambda raw, rng: b"runner: " + b"[" * 100_000 + b"]" * 100_000),
    Damage("block-nested", lambda raw, rng: b"".join(
        f"{'  ' * i}k{i}:\n".encode() for i in range(3000)) + b"  " * 3000 + b"v\n"),
    Damage("huge-int", lambda raw, rng: b"bus: {retries: " + b"7" * 5000 + b"}\n"),
    Damage("list-key", lambda raw, rng: b"runner: {[1, 2]: 3}\n"),
    Damage("null-key", lambda raw, rng: b"runner: {~: 3}\n"),
    Damage("timestamp", lambda raw, rng: b"runner: {rate_hz: 2001-12-14}\n"),
    Damage("sexagesimal", lambda raw, rng: b"runner: {rate_hz: 1:30}\n", refuse=False),
    Damage("top-list", lambda raw, rng: b"- runner\n- bus\n"),
    Damage("top-scalar", lambda raw, rng: b"just a string\n"),
    Damage("empty", lambda raw, rng: b"", refuse=False),
    Damage("comments-only", lambda raw, rng: b"# nothing here\n", refuse=False),
    # A robot file has no size bound (a run config has: its own case).
    Damage("oversized", lambda raw, rng: raw + b"#" + b" " * (3 << 20) + b"\n", refuse=False),
    Damage("many-nodes", lambda raw, rng: b"runner: {observe_pose: ["
           + b", ".join([b"0"] * 50_000) + b"]}\n"),
    Damage("unknown-section", lambda raw, rng: b"runnr: {rate_hz: 100}\n"),
    Damage("tabs", lambda raw, rng: b"runner:\n\trate_hz: 100\n"),
)
"""Damage to a YAML file (a run config, a robot file)."""

CSV_DAMAGE = (
    *BINARY_DAMAGE[:4],
    Damage("non-utf8", _non_utf8),
    Damage("header-only", lambda raw, rng: raw.split(b"\n", 1)[0] + b"\n", refuse=False),
    Damage("nul", lambda raw, rng: raw.replace(b",", b",\x00", 3)),
    Damage("huge-field", lambda raw, rng: raw.split(b"\n", 1)[0] + b"\n" + b"1" * 300_000
           + b"\n"),
    Damage("ragged", lambda raw, rng: raw + b"1,2\n3,4,5,6,7,8,9,10,11,12,13\n"),
    Damage("nan-cells", lambda raw, rng: raw + b",".join([b"nan"] * 7) + b"\n", refuse=False),
    Damage("text-cells", lambda raw, rng: raw + b",".join([b"x"] * 7) + b"\n"),
)
"""Damage to a CSV file (a run's metrics.csv)."""


def damaged(path: Path, damage: Damage, rng: random.Random) -> None:
    """Replace ``path`` (a new inode: a hard-linked original stays whole) by its damage."""
    raw = path.read_bytes() if path.is_file() else b"{}"
    out = damage.make(raw, rng)
    with contextlib.suppress(FileNotFoundError):
        path.unlink()
    path.write_bytes(out)


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy of the folder ``src`` whose files are hard links of the originals: a verb that
    writes into one of them changes the original too, which the snapshot of the originals
    then shows."""
    import shutil

    shutil.copytree(src, dst, copy_function=os.link)
    return dst


# -- what a case may not change ----------------------------------------------------------------


def tree_state(*roots: Path) -> dict[str, tuple[int, int, int]]:
    """Every path under ``roots`` with its ``(inode, mtime_ns, size)``: a write into a file
    changes its mtime, a file replaced is another inode. (Not the ctime: a hard link made or
    dropped by a case's copy changes it without a write.)"""
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                st = p.lstat()
                out[str(p)] = (st.st_ino, st.st_mtime_ns if p.is_file() else 0, st.st_size)
    return out


def digest(path: Path) -> str | None:
    """sha256 of a file (``None``: not a file)."""
    if not path.is_file():
        return None
    return hashlib.sha256(path.read_bytes()).hexdigest()


def state_diff(before: dict[str, tuple[int, int, int]],
               after: dict[str, tuple[int, int, int]]) -> list[str]:
    changed = [f"changed {p}" for p in before if p in after and before[p] != after[p]]
    gone = [f"removed {p}" for p in before if p not in after]
    new = [f"added {p}" for p in after if p not in before]
    return changed + gone + new


# -- the watchdog ------------------------------------------------------------------------------


class Hung(BaseException):
    """Raised in the main thread by :func:`watchdog` when a case runs past its time (a
    BaseException, so no ``except Exception`` of the code under test takes it)."""


@contextlib.contextmanager
def watchdog(seconds: float) -> Iterator[None]:
    """Raise :class:`Hung` in the main thread after ``seconds`` (SIGALRM; a C call in
    progress is interrupted when it returns to Python)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def fire(signum: int, frame: object) -> None:
        del signum, frame
        raise Hung(f"no end within {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


class Reached(BaseException):
    """Raised by a stand-in for the costly part of a verb (a session on the arm, the study's
    workers): the verb took every input and got that far."""
