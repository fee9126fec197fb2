"""JSON from outside, read within stated bounds: the one reader of the files fkdrl's verbs take
back in (a run's ``config.json`` and ``lineage.json``, a recording's ``run.json``, a study's
``study.json`` and ``result.json``, ``improve.json``).

``json`` alone takes files it should not: it recurses per level of nesting (a file of 200,000
brackets is a ``RecursionError``), refuses a number of more than 4,300 digits with a
``ValueError`` that is no ``JSONDecodeError``, keeps the last of a key given twice without a
word, reads ``NaN`` and ``Infinity`` (no JSON), and reads whatever size it is given. Here every
one of those is a :class:`JSONFileError` (a ``ValueError``) with one line saying what: a
reader that catches it catches every way a file can be unreadable.
"""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Any

MAX_BYTES = 64 << 20
"""Largest file :func:`read_json` reads by default (64 MiB; the largest fkdrl writes, a long
run's ``run.json``, is a few MB)."""
MAX_DEPTH = 64
"""Deepest nesting of arrays and objects (fkdrl's files nest at most 6 deep)."""


class JSONFileError(ValueError):
    """A JSON text or file that cannot be taken; the message says why (one line)."""


_STRING = re.compile(r'"(?:[^"\\]|\\.)*"?')
_BRACKETS = bytes.maketrans(b"[{]}", b"\x01\x01\xff\xff")
_OTHERS = bytes(b for b in range(256) if b not in b"[{]}")


def _depth(text: str) -> int:
    """The deepest nesting of arrays and objects in ``text`` (brackets inside strings not
    counted), found without parsing it: the strings cut out, then a running sum of the
    brackets (at C speed: a 40 MB file takes a fraction of a second)."""
    import numpy as np

    bare = _STRING.sub("", text).encode("utf-8", "replace").translate(_BRACKETS, _OTHERS)
    if not bare:
        return 0
    steps = np.frombuffer(bare, dtype=np.int8).astype(np.int32)
    return int(np.cumsum(steps).max(initial=0))


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            shown = key if len(key) <= 40 else key[:37] + "..."
            raise JSONFileError(f"key {shown!r} is given twice in one object (json would keep "
                                "the last)")
        out[key] = value
    return out


def _constant(name: str) -> Any:
    raise JSONFileError(f"holds {name}, which is not JSON")


def loads(text: str | bytes, *, max_depth: int = MAX_DEPTH, allow_nan: bool = False) -> Any:
    """Parse ``text`` (bytes must be UTF-8), or :class:`JSONFileError`: not UTF-8, not JSON,
    nested deeper than ``max_depth``, a number too long to read, a key given twice, or (unless
    ``allow_nan``) ``NaN``/``Infinity``."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as err:
            raise JSONFileError(f"not UTF-8 text (byte {err.start} is "
                                f"0x{text[err.start]:02x})") from None
    if _depth(text) > max_depth:
        raise JSONFileError(f"nested deeper than {max_depth} levels (not a file fkdrl writes)")
    try:
        return json.loads(text, object_pairs_hook=_pairs,
                          parse_constant=None if allow_nan else _constant)
    except JSONFileError:
        raise
    except json.JSONDecodeError as err:
        raise JSONFileError(f"not valid JSON ({err})") from None
    except ValueError as err:  # a number of more than sys.get_int_max_str_digits() digits
        raise JSONFileError(f"holds a number too long to read ({str(err).split(':')[0]})"
                            ) from None
    except RecursionError:
        raise JSONFileError("nested too deep to read") from None


def read_json(path: str | Path, *, max_bytes: int = MAX_BYTES, max_depth: int = MAX_DEPTH,
              allow_nan: bool = False) -> Any:
    """:func:`loads` of the file ``path``, which must be a regular file of at most
    ``max_bytes`` (a FIFO or a device is refused before it is opened for reading, so nothing
    blocks on it); :class:`JSONFileError` names the file. A file that is missing or cannot
    be opened is the ``OSError`` it raises."""
    p = Path(path)
    st = os.stat(p)
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(21, "is a folder, not a file", str(p))
    if not stat.S_ISREG(st.st_mode):
        raise JSONFileError(f"{p}: not a regular file")
    if st.st_size > max_bytes:
        raise JSONFileError(f"{p}: {st.st_size} bytes, larger than the {max_bytes} a file "
                            "fkdrl reads back may be")
    with open(p, "rb") as fh:
        raw = fh.read(max_bytes + 1)
    if len(raw) > max_bytes:
        raise JSONFileError(f"{p}: larger than {max_bytes} bytes")
    try:
        return loads(raw, max_depth=max_depth, allow_nan=allow_nan)
    except JSONFileError as err:
        raise JSONFileError(f"{p}: {err}") from None


__all__ = ["MAX_BYTES", "MAX_DEPTH", "JSONFileError", "loads", "read_json"]
