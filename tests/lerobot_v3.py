"""The checks of a LeRobotDataset v3.0 folder that the export tests share: the files, columns,
lengths and metadata the format has (lerobot/datasets/utils.py: meta/info.json,
meta/stats.json, meta/tasks.parquet, meta/episodes/chunk-000/file-000.parquet,
data/chunk-000/file-000.parquet), pinned from LeRobot 0.6.1's code:

* ``meta/tasks.parquet``: ``LeRobotDatasetMetadata.save_episode_tasks``
  (``src/lerobot/datasets/dataset_metadata.py``) writes ``pandas.DataFrame({"task_index": ...},
  index=pandas.Index(tasks, name="task"))`` with ``to_parquet``: columns ``task_index`` and
  ``task``, pandas metadata ``index_columns == ["task"]``.
* ``meta/stats.json``: ``recompute_stats`` (``src/lerobot/datasets/dataset_tools.py``) reads
  each episode's rows of the data file, computes ``compute_episode_stats``
  (``compute_stats.py``: one ``RunningQuantileStats`` update over the values promoted to at
  least float32; std ``sqrt(max(0, E[x^2] - E[x]^2))``; quantiles q01 q10 q50 q90 q99 from a
  5000-bin histogram spanning ``min - 1e-10 .. max + 1e-10``, interpolated within the bin;
  fewer than 2 frames: quantiles = mean) and ``aggregate_stats`` (count-weighted mean, parallel
  variance, count-weighted mean of the quantiles). :func:`recompute_stats` below is that,
  written here from LeRobot's code.
* Video features (``dtype: video``) are not columns of the data file; their frames are in
  ``videos/<key>/chunk-000/file-000.mp4``, the episodes one after the other, and an episode's
  rows ``videos/<key>/from_timestamp`` .. ``to_timestamp`` say where it lies there. The loader
  (``DatasetReader._query_videos``, ``src/lerobot/datasets/dataset_reader.py``) asks for the
  frames at ``from_timestamp + timestamp`` and ``decode_video_frames_pyav``
  (``video_utils.py``) returns, for each, the decoded frame nearest in time, refusing one
  further than the dataset's ``tolerance_s`` (1e-4 s by default): :func:`lerobot_decode_pyav`.
  Image stats (``compute_episode_stats``): over ``sample_indices(length)`` frames, RGB,
  downsampled by ``auto_downsample_height_width``, per channel, divided by 255, shaped
  ``(3, 1, 1)``, count = frames sampled: :func:`lerobot_image_stats`.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILES)
META_KEYS = {"index", "episode_index", "task_index", "frame_index", "timestamp"}
"""Features recompute_stats leaves as they are (it recomputes the others)."""


def _lerobot_quantile(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    cum = np.cumsum(hist)
    i = int(np.searchsorted(cum, target))
    if i == 0:
        return float(edges[0])
    if i >= len(cum):
        return float(edges[-1])
    if cum[i] == cum[i - 1]:
        return float(edges[i])
    return float(edges[i] + (target - cum[i - 1]) / (cum[i] - cum[i - 1]) * (edges[i + 1] - edges[i]))


def lerobot_episode_stats(data: np.ndarray) -> dict[str, np.ndarray]:
    """compute_episode_stats of one numeric feature ``(T, ...)``, as LeRobot 0.6.1 does it."""
    x = data.reshape(len(data), -1)
    x = x.astype(np.result_type(x.dtype, np.float32), copy=False)
    lo, hi = np.min(x, axis=0), np.max(x, axis=0)
    if len(x) < 2:
        mean = np.mean(x, axis=0)
        return {"min": lo, "max": hi, "mean": mean, "std": np.std(x, axis=0),
                "count": np.array([len(x)]), **{k: mean.copy() for k in QUANTILES}}
    mean = np.mean(x, axis=0)
    std = np.sqrt(np.maximum(0, np.mean(x**2, axis=0) - mean**2))
    out = {"min": lo, "max": hi, "mean": mean, "std": std, "count": np.array([len(x)])}
    per_dim = []
    for i in range(x.shape[1]):
        edges = np.linspace(lo[i] - 1e-10, hi[i] + 1e-10, 5001)
        per_dim.append((np.histogram(x[:, i], bins=edges)[0], edges))
    for key, q in QUANTILES.items():
        out[key] = np.array([_lerobot_quantile(h, e, q * len(x)) for h, e in per_dim])
    return out


def lerobot_aggregate(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """aggregate_feature_stats over episodes, as LeRobot 0.6.1 does it."""
    counts = np.stack([p["count"] for p in parts])  # (E, 1)
    total = counts.sum(axis=0)
    means = np.stack([p["mean"] for p in parts])
    mean = (means * counts).sum(axis=0) / total
    var = ((np.stack([p["std"] ** 2 for p in parts]) + (means - mean) ** 2) * counts).sum(
        axis=0) / total
    out = {"min": np.min(np.stack([p["min"] for p in parts]), axis=0),
           "max": np.max(np.stack([p["max"] for p in parts]), axis=0),
           "mean": mean, "std": np.sqrt(var), "count": total}
    for key in QUANTILES:
        out[key] = (np.stack([p[key] for p in parts]) * counts).sum(axis=0) / total
    return out


def recompute_stats(ds: Path) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot 0.6.1's ``recompute_stats`` of the numeric non-meta features of ``ds``."""
    info = json.loads((ds / "meta" / "info.json").read_text())
    keys = [k for k, ft in info["features"].items()
            if ft["dtype"] not in ("image", "video", "string") and k not in META_KEYS]
    parts: dict[str, list[dict[str, np.ndarray]]] = {k: [] for k in keys}
    for path in sorted((ds / "data").glob("*/*.parquet")):
        table = pq.read_table(path)
        episodes = table.column("episode_index").to_numpy()
        for ep in sorted(set(episodes.tolist())):
            rows = np.flatnonzero(episodes == ep)
            for k in keys:
                # as pandas gives them to LeRobot: a vector feature's rows stacked
                values = table.column(k).take(rows).to_numpy(zero_copy_only=False)
                if pa.types.is_fixed_size_list(table.schema.field(k).type):
                    values = np.stack(values)
                parts[k].append(lerobot_episode_stats(np.asarray(values)))
    return {k: lerobot_aggregate(v) for k, v in parts.items()}


def check_stats(ds: Path, atol: float = 1e-5) -> None:
    """stats.json has every stat, quantiles included, for every feature, and agrees with
    LeRobot's recompute_stats to ``atol``."""
    stats = json.loads((ds / "meta" / "stats.json").read_text())
    info = json.loads((ds / "meta" / "info.json").read_text())
    for key in info["features"]:
        assert set(stats[key]) == set(STAT_KEYS), (key, sorted(stats[key]))
    for key, theirs in recompute_stats(ds).items():
        for stat, value in theirs.items():
            np.testing.assert_allclose(stats[key][stat], value, atol=atol, rtol=0,
                                       err_msg=f"{key}/{stat}")


VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def lerobot_decode_pyav(video: Path, timestamps: list[float],
                        tolerance_s: float = 1e-4) -> np.ndarray:
    """The frames LeRobot 0.6.1's pyav backend returns for ``timestamps`` (s), as
    ``(N, H, W, 3)`` RGB uint8 (it returns them channel-first, /255)."""
    import av

    first, last = min(timestamps), max(timestamps)
    frames, times = [], []
    with av.open(str(video)) as container:
        stream = container.streams.video[0]
        container.seek(round(first / stream.time_base) - 1, backward=True, any_frame=False,
                       stream=stream)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            ts = float(frame.pts * stream.time_base)
            frames.append(frame.to_ndarray(format="rgb24"))
            times.append(ts)
            if ts >= last:
                break
    dist = np.abs(np.asarray(timestamps)[:, None] - np.asarray(times)[None, :])
    nearest = dist.argmin(axis=1)
    assert (dist.min(axis=1) < tolerance_s).all(), (
        f"query timestamps further than {tolerance_s} s from any frame: "
        f"{np.asarray(timestamps)[dist.min(axis=1) >= tolerance_s]}")
    return np.stack([frames[i] for i in nearest])


def lerobot_image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """compute_episode_stats of a video feature from an episode's frames ``(T, H, W, 3)`` RGB
    uint8, as LeRobot 0.6.1 does it."""
    t = len(images)
    least = min(100, t)
    n = max(least, min(int(t ** 0.75), 10_000))
    idx = np.round(np.linspace(0, t - 1, n)).astype(int).tolist()
    chw = images[idx].transpose(0, 3, 1, 2)
    _, _, h, w = chw.shape
    if max(w, h) >= 300:
        step = int(w / 150) if w > h else int(h / 150)
        chw = chw[:, :, ::step, ::step]
    pixels = chw.transpose(0, 2, 3, 1).reshape(-1, 3)
    stats = lerobot_episode_stats(pixels)
    out = {k: (v / 255.0).reshape(3, 1, 1) for k, v in stats.items() if k != "count"}
    out["count"] = np.array([len(idx)])
    return out


def check_v3_layout(ds: Path, lengths: list[int], joints: list[str], fps: int,
                    video_keys: tuple[str, ...] = ()) -> dict[str, Any]:
    """The files, columns, lengths and metadata a LeRobotDataset v3.0 has; returns info.json."""
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == fps
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (VIDEO_PATH if video_keys else None)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (
        len(lengths), sum(lengths), 1)
    assert info["splits"] == {"train": f"0:{len(lengths)}"}
    feats = info["features"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key]["shape"] == [1]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [len(joints)],
                                          "names": joints}
    assert feats["action"]["names"] == joints
    assert [k for k, ft in feats.items() if ft["dtype"] == "video"] == list(video_keys)
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet")
    assert set(data.column_names) == set(feats) - set(video_keys)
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
    for key in video_keys:
        ft = feats[key]
        assert ft["names"] == ["height", "width", "channels"] and ft["shape"][2] == 3
        assert ft["info"]["video.fps"] == fps and ft["info"]["has_audio"] is False
        assert (ft["info"]["video.height"], ft["info"]["video.width"]) == tuple(ft["shape"][:2])
        assert (ds / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)).is_file()
        assert eps[f"videos/{key}/chunk_index"] == [0] * len(lengths)
        assert eps[f"videos/{key}/file_index"] == [0] * len(lengths)
        np.testing.assert_allclose(eps[f"videos/{key}/from_timestamp"], starts[:-1] / fps)
        np.testing.assert_allclose(eps[f"videos/{key}/to_timestamp"], starts[1:] / fps)
    for i, (a, b) in enumerate(itertools.pairwise(starts)):
        assert d["episode_index"][a:b] == [i] * (b - a)
        assert d["frame_index"][a:b] == list(range(b - a))
        np.testing.assert_allclose(d["timestamp"][a:b], np.arange(b - a) / fps, atol=1e-6)
        assert d["next.done"][a:b] == [False] * (b - a - 1) + [True]
        assert eps["stats/observation.state/count"][i] == [b - a]
    tasks = pq.read_table(ds / "meta" / "tasks.parquet")
    assert tasks.column_names == ["task_index", "task"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    assert tasks.to_pydict()["task_index"] == [0]
    stats = json.loads((ds / "meta" / "stats.json").read_text())
    state = np.asarray(d["observation.state"], dtype=np.float64)
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(axis=0), atol=1e-6)
    # (no check of std against numpy's: LeRobot's sqrt(E[x^2] - E[x]^2) in float32 is not 0
    # for a constant joint, 4.8e-4 rad for one at 0.3; check_stats checks it as LeRobot has it)
    assert stats["observation.state"]["count"] == [sum(lengths)]
    for key in QUANTILES:
        assert eps[f"stats/observation.state/{key}"][0] is not None
    check_stats(ds)
    return info
