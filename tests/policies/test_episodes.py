"""The episode format on its own (no ``hil``): the typed row and the Arrow schema agree."""

from __future__ import annotations

import subprocess
import sys
import typing
from dataclasses import fields

import pyarrow as pa

from policies.episodes import (
    PHASES,
    Tick,
    episode_schema,
)

_ARROW_OF = {int: pa.int32(), float: pa.float64(), bool: pa.bool_(), str: pa.string()}


def test_typed_row_and_schema_agree() -> None:
    n = 5
    schema = episode_schema(n)
    hints = typing.get_type_hints(Tick)
    assert schema.names == [f.name for f in fields(Tick)] == list(Tick.COLUMNS)
    for f in fields(Tick):
        col = schema.field(f.name)
        hint = hints[f.name]
        args = typing.get_args(hint)
        nullable = type(None) in args
        assert col.nullable == nullable, f.name
        base = next(a for a in args if a is not type(None)) if nullable else hint
        if typing.get_origin(base) is list:
            (item,) = typing.get_args(base)
            assert isinstance(col.type, pa.FixedSizeListType), f.name
            assert col.type.value_type == _ARROW_OF[item], f.name
            assert col.type.list_size == (6 if f.name in ("p_e", "p_g") else n), f.name
        else:
            assert col.type == _ARROW_OF[base], f.name
    # Every phase the runner times has its column.
    assert [c for c in Tick.COLUMNS if c.startswith("t_")] == [f"t_{p}" for p in PHASES]


def test_the_format_imports_nothing_of_hil() -> None:
    code = ("import sys, policies.episodes; print(','.join(sorted(m for m in sys.modules if "
            "m.split('.')[0] in ('hil', 'calibration', 'torch', 'pybullet'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""
