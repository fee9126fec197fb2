"""Fixtures of the policies tests: a tiny planar robot for learning smoke tests."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import yaml

from policies.robot import RobotModel, load_robot

TINY = {
    "format": "fkdrl-robot/1",
    "name": "tiny2",
    "description": "2-link planar arm for learning smoke tests",
    "units": {"angle": "deg", "length": "m"},
    "dh": [{"alpha": 0, "a": 0, "d": 0.05}, {"alpha": 0, "a": 0.2, "d": 0}],
    "tool": {"alpha": 0, "a": 0.15, "d": 0, "theta": 0},
    "joints": [
        {"name": "j1", "lower": -90, "upper": 90, "max_speed": 180, "max_effort": 5},
        {"name": "j2", "lower": -120, "upper": 120, "max_speed": 180, "max_effort": 5},
    ],
    "home": [0, 0],
    "workspace": {"x": [0.1, 0.3], "y": [-0.1, 0.1]},
    "target": {"rule": "top_down", "tip_height": 0.03},
}


@pytest.fixture(scope="session")
def tiny_robot_path(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("robots") / "tiny2.yaml"
    path.write_text(yaml.safe_dump(TINY), encoding="utf-8")
    return str(path)


@pytest.fixture(scope="session")
def tiny_robot(tiny_robot_path: str) -> RobotModel:
    return load_robot(tiny_robot_path)


def set_parquet_cell(path: Path, row: int, column: str, value: Any) -> None:
    """Rewrite one cell of a Parquet episode file, keeping its schema and metadata: a valid
    file whose data is wrong (the damaged-recording tests)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    i = table.schema.get_field_index(column)
    cells = table.column(column).to_pylist()
    cells[row] = value
    table = table.set_column(i, table.schema.field(i), pa.array(cells, table.schema.field(i).type))
    pq.write_table(table, path)
