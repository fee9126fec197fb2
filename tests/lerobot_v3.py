"""The checks of a LeRobotDataset v3.0 folder that the export tests share: the files, columns,
lengths and metadata the format has (lerobot/datasets/utils.py: meta/info.json,
meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet,
data/chunk-000/file-000.parquet)."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq


def check_v3_layout(ds: Path, lengths: list[int], joints: list[str], fps: int) -> dict[str, Any]:
    """The files, columns, lengths and metadata a LeRobotDataset v3.0 has; returns info.json."""
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == fps
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        len(lengths), sum(lengths), 1)
    assert info["splits"] == {"train": f"0:{len(lengths)}"}
    feats = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key]["shape"] == [1]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [len(joints)],
                                          "names": joints}
    assert feats["action"]["names"] == joints
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet")
    assert set(data.column_names) == set(feats)
    assert data.num_rows == sum(lengths)
    assert data.schema.field("observation.state").type.list_size == len(joints)
    assert json.loads(data.schema.metadata[b"huggingface"])["info"]["features"]["action"][
        "length"] == len(joints)
    d = data.to_pydict()
    assert d["index"] == list(range(sum(lengths)))
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert eps["length"] == lengths and eps["episode_index"] == list(range(len(lengths)))
    starts = np.cumsum([0, *lengths])
    assert eps["dataset_from_index"] == starts[:-1].tolist()
    assert eps["dataset_to_index"] == starts[1:].tolist()
    for key in ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
                "meta/episodes/file_index"):
        assert eps[key] == [0] * len(lengths)
    for i, (a, b) in enumerate(itertools.pairwise(starts)):
        assert d["episode_index"][a:b] == [i] * (b - a)
        assert d["frame_index"][a:b] == list(range(b - a))
        np.testing.assert_allclose(d["timestamp"][a:b], np.arange(b - a) / fps, atol=1e-6)
        assert d["next.done"][a:b] == [False] * (b - a - 1) + [True]
        assert eps["stats/observation.state/count"][i] == [b - a]
    tasks = pq.read_table(ds / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.to_pydict()["task_index"] == [0]
    stats = json.loads((ds / "meta" / "stats.json").read_text())
    state = np.asarray(d["observation.state"], dtype=np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(stats["observation.state"]["std"], state.std(axis=0), atol=1e-6)
    assert stats["observation.state"]["count"] == [sum(lengths)]
    return info
