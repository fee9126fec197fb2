"""The application layer (hil/app) is driven by the faces, never the other way: no module of
it imports the command line (hil.cli) or the web page (hil.ui), at the top or inside a
function."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

APP = Path(__file__).resolve().parents[2] / "hil" / "app"
FACES = ("hil.cli", "hil.ui")


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    return out


@pytest.mark.parametrize("path", sorted(APP.glob("*.py")), ids=lambda p: p.name)
def test_the_application_layer_imports_no_face(path: Path) -> None:
    bad = [(line, name) for line, name in _imports(path)
           if any(name == face or name.startswith(face + ".") for face in FACES)]
    assert not bad, f"hil/app/{path.name} imports a face: {bad}"
