"""``pb = import_pybullet()``: pybullet without its build banner on stderr.

pybullet's C module prints ``pybullet build time: <date>`` on file descriptor 2 when it is
imported, so every simulated command (``fkdrl demo``, ``mock serve``, ``eval --env pybullet``)
began its stderr with a line that is neither an error nor the user's business. The import
runs with fd 2 sent to a temporary file; whatever else was written there meanwhile (a real
error of the import, another thread's output) is written back to stderr unchanged.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from collections.abc import Iterator
from types import ModuleType

BANNER = b"pybullet build time:"
"""How pybullet's import banner starts (``pybullet build time: Jan 29 2025 23:17:20``)."""


@contextlib.contextmanager
def _stderr_without(prefix: bytes) -> Iterator[None]:
    """Run the block with fd 2 captured, then pass on every line not starting with ``prefix``."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no fd 2 (closed, or a replaced stream)
        yield
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            kept = [line for line in sink.read().splitlines(keepends=True)
                    if not line.startswith(prefix)]
            if kept:
                os.write(2, b"".join(kept))


def import_pybullet() -> ModuleType:
    """The ``pybullet`` module, imported (once) without its build banner on stderr."""
    module = sys.modules.get("pybullet")
    if module is not None:
        return module
    with _stderr_without(BANNER):
        import pybullet
    return pybullet
