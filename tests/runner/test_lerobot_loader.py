"""LeRobot's own loader on a dataset that fkdrl made: ``fkdrl demo`` (the mock, with its
camera's frames recorded), ``fkdrl episodes export-lerobot``, then LeRobot's ``LeRobotDataset``
and ``recompute_stats`` (tests/runner/lerobot_load.py) in an interpreter where ``lerobot`` is
importable: this one, or the one ``FKDRL_LEROBOT_PYTHON`` names. LeRobot 0.6.1 needs Python
>= 3.12 and its own torch and torchvision, so the suite does not install it; where none can
be had the test skips, saying so. The same checks without LeRobot, on formulas pinned from its
source, are tests/hil/test_lerobot_dataset.py.

Checked: the camera frame LeRobot returns for each sampled dataset index equals the one the
recording stored for the tick that frame carries (PSNR >= 35 dB; the video is FFV1, lossless,
so equal), at ``frame_index / fps`` with the episode's frames lasting what the episode lasted
(within 1 %); the stats LeRobot reads from ``stats.json`` have q01..q99 for every feature,
and its ``recompute_stats`` gives ours to 1e-5."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.cli import main
from hil.recorder import read_video
from policies.episodes import frame_grid, load_run, video_file_name

CAMERA = "observation.images.camera"
QUANTILES = ("q01", "q10", "q50", "q90", "q99")
LOADER = Path(__file__).with_name("lerobot_load.py")


def _lerobot_python() -> str:
    given = os.environ.get("FKDRL_LEROBOT_PYTHON")
    if given:
        return given
    if importlib.util.find_spec("lerobot") is not None:
        return sys.executable
    pytest.skip("lerobot is not importable here and FKDRL_LEROBOT_PYTHON names no interpreter "
                "that has it (LeRobot 0.6.1 needs Python >= 3.12 with its torch and "
                "torchvision; docs/robots.md, LeRobot section, says how to make one)")


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def _stored_frames(recording: Path, fps: int) -> list[tuple[int, int, np.ndarray]]:
    """For every dataset frame, in order: (episode, tick, the RGB camera frame the recording
    stored for the tick that frame carries). Before an episode's first camera frame, that
    frame; where a tick noted none (dropped), the last one before it."""
    out = []
    for ep in load_run(recording).episodes:
        table = ep.table()
        t = table.column("t").to_pylist()
        noted = table.column("video_frame").to_pylist()
        images = list(read_video(recording / video_file_name(ep.index)))
        first = next(f for f in noted if f >= 0)
        held, last = [], first
        for f in noted:
            last = f if f >= 0 else last
            held.append(last)
        for k in frame_grid(t, fps).tick:
            out.append((ep.index, int(k), images[held[k]][..., ::-1]))
    return out


def test_lerobots_loader_returns_the_recorded_frames_times_and_stats(tmp_path: Path) -> None:
    python = _lerobot_python()
    pytest.importorskip("pybullet", reason="fkdrl demo needs the sim extra")
    demo = tmp_path / "demo"
    assert main(["demo", "--robot", "arm4", "--episodes", "2", "--clock", "sim",
                 "--out", str(demo)]) == 0
    recording = demo / "recording"
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(recording), "--out", str(ds)]) == 0
    info = json.loads((ds / "meta" / "info.json").read_text())
    fps = info["fps"]
    stored = _stored_frames(recording, fps)
    assert len(stored) == info["total_frames"]
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    # every episode's first and last frame, and 24 more spread over the dataset
    picks = sorted({*eps["dataset_from_index"], *(b - 1 for b in eps["dataset_to_index"]),
                    *np.linspace(0, len(stored) - 1, 24).round().astype(int).tolist()})
    out = tmp_path / "loaded"
    run = subprocess.run([python, str(LOADER), str(ds), str(out), *map(str, picks)],
                         capture_output=True, text=True, timeout=600,
                         env={**os.environ, "HF_HUB_OFFLINE": "1"})  # a local dataset only
    assert run.returncode == 0, run.stderr[-4000:]
    loaded = json.loads((out / "loaded.json").read_text())
    frames = np.load(out / "frames.npy")
    print(f"LeRobot {loaded['lerobot']} (Python {loaded['python']}, torch {loaded['torch']}, "
          f"video backend {loaded['video_backend']})")

    assert (loaded["length"], loaded["episodes"], loaded["fps"]) == (
        info["total_frames"], info["total_episodes"], fps)
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    worst = math.inf
    for i, item, frame in zip(picks, loaded["items"], frames, strict=True):
        assert item["index"] == i and item["frame_index"] == data["frame_index"][i]
        assert item["episode_index"] == data["episode_index"][i]
        assert item["timestamp"] == pytest.approx(item["frame_index"] / fps, abs=1e-6)
        np.testing.assert_allclose(item["observation.state"], data["observation.state"][i],
                                   atol=1e-6)
        psnr = _psnr(frame, stored[i][2])
        assert psnr >= 35.0, (i, stored[i][:2], psnr)
        worst = min(worst, psnr)
    print(f"{len(picks)} frames, lowest PSNR {worst} dB")
    # each episode lasts in the dataset what it lasted on the arm's clock (within 1 %)
    for ep in load_run(recording).episodes:
        t = ep.table().column("t").to_pylist()
        i = [k for k, (e, _, _) in enumerate(stored) if e == ep.index]
        dataset_s = (len(i) - 1) / fps
        assert abs(dataset_s - (t[-1] - t[0])) <= 0.01 * (t[-1] - t[0]), ep.index
    # stats: what LeRobot reads has every quantile; its recompute_stats gives ours
    ours = json.loads((ds / "meta" / "stats.json").read_text())
    for key in info["features"]:
        assert set(QUANTILES) <= set(loaded["stats_read"][key]), key
    assert set(loaded["stats_recomputed"]) >= {"observation.state", "action"}
    for key, stats in loaded["stats_recomputed"].items():
        for stat, value in stats.items():
            np.testing.assert_allclose(ours[key][stat], value, atol=1e-5, rtol=0,
                                       err_msg=f"{key}/{stat}")
