"""``fkdrl episodes export-lerobot``: a recording as a LeRobotDataset v3.0, checked against the
layout, schema and metadata of that format (lerobot/datasets/utils.py)."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from lerobot_v3 import check_v3_layout, lerobot_decode_pyav, lerobot_image_stats

from hil.camera import Frame
from hil.cli import main
from hil.recorder import RunRecorder, read_video
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED, Tick, frame_grid, tick_timing

JOINTS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"]
P_G = [0.02, -0.18, 0.03, 0.1, 0.0, 3.14]


def _tick(episode: int, k: int, q: list[float] | None, *, end: bool = False,
          success: bool = False, t: float | None = None) -> Tick:
    p_e = [0.01 * k, -0.2, 0.05, 0.0, 0.0, 3.0] if q is not None else [np.nan] * 6
    return Tick(episode=episode, step=k // 3, tick=k, t=0.0101 * k if t is None else t,
                ticks=None if q is None else [2048] * 5, q=q, action_raw=[0.1 * k] * 5,
                command=[0.1 * k, 0.0, 0.0, 0.0, -0.1 * k], filter_flags=0, p_e=p_e, p_g=P_G,
                d=0.05, step_end=end, success=success)


def _recording(root: Path) -> Path:
    run = RunRecorder(root, 5, {"robot": {"name": "so101", "joints": JOINTS, "sha256": "0" * 64},
                                "runner": {"rate_hz": 100.0}})
    w = run.episode(0)
    for k in range(6):
        q = None if k == 2 else [0.01 * k, 0.2, 0.3, 1.0, -0.01 * k]  # one read failed
        w.append(_tick(0, k, q, end=k == 5, success=k == 5))
    w.close(STATUS_COMPLETE)
    w = run.episode(1)
    for k in range(3):
        w.append(_tick(1, k, [0.5, 0.1, 0.1, 0.5, 0.0]))
    w.close(STATUS_STOPPED, cause="SIGINT received")
    w = run.episode(2)
    for k in range(4):
        w.append(_tick(2, k, [-0.1 * k, 0.0, 0.5, 0.9, 0.2], end=k == 3))
    w.close(STATUS_COMPLETE)
    run.finish({})
    return root


def test_export_layout_and_contents(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = _recording(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    cap = capsys.readouterr()
    out = cap.out
    assert "2 episodes, 10 frames at 100 fps" in out and "left out episode 1: stopped" in out
    # 99.0 Hz against 100 fps is within 2 %: no warning, one frame per tick
    assert "warning" not in cap.err
    assert "episode 0: 6 ticks over 0.050 s (achieved 99.0 Hz) -> 6 frames over 0.050 s" in out
    assert "1 ticks without a reading" in out
    check_v3_layout(ds, [6, 4], JOINTS, 100)
    d = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    # state = measured joints (the failed read repeats the one before), action = commanded
    np.testing.assert_allclose(d["observation.state"][2], d["observation.state"][1])
    np.testing.assert_allclose(d["observation.state"][3], [0.03, 0.2, 0.3, 1.0, -0.03], atol=1e-6)
    np.testing.assert_allclose(d["action"][4], [0.4, 0, 0, 0, -0.4], atol=1e-6)
    assert d["next.success"][:6] == [False] * 5 + [True]
    # a dataset is never written over, and partial episodes come in when asked
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["episodes", "export-lerobot", str(run), "--out", str(tmp_path / "all"),
                 "--include-partial", "--task", "touch the cube"]) == 0
    check_v3_layout(tmp_path / "all", [6, 3, 4], JOINTS, 100)
    tasks = pq.read_table(tmp_path / "all" / "meta" / "tasks.parquet").to_pydict()
    assert tasks["task"] == ["touch the cube"]


# -- time: measured tick times on the dataset's frame grid --------------------------------------


def _irregular(root: Path, seed: int = 3) -> tuple[Path, np.ndarray]:
    """One 100 Hz episode whose loop fell behind: tick periods of 8 to 30 ms and one of 66 ms
    (a loaded machine), the joint angle a ramp of the tick time, a success on one tick."""
    rng = np.random.default_rng(seed)
    gaps = rng.uniform(0.008, 0.030, 120)
    gaps[40] = 0.066
    t = 5.0 + np.concatenate([[0.0], np.cumsum(gaps)])
    run = RunRecorder(root, 5, {"robot": {"name": "so101", "joints": JOINTS, "sha256": "0" * 64},
                                "runner": {"rate_hz": 100.0}})
    w = run.episode(0)
    for k, tk in enumerate(t):
        w.append(_tick(0, k, [float(tk), 0.2, 0.3, 1.0, 0.0], t=float(tk), end=k == len(t) - 1,
                       success=k == 77))
    w.close(STATUS_COMPLETE)
    run.finish({})
    return root, t


def test_frame_grid_carries_the_nearest_tick_and_keeps_each_success() -> None:
    t = np.array([0.0, 0.004, 0.006, 0.031, 0.040])
    grid = frame_grid(t, 100)
    # frames at 0, 10, 20, 30, 40 ms: 4 and 6 ms fall between frames 0 and 1 (frame 1 carries
    # the nearer, 6 ms, and stands for both), 31 ms is nearest to 20 and to 30
    assert grid.tick.tolist() == [0, 2, 3, 3, 4]
    assert grid.first.tolist() == [0, 1, 3, 4, 4]
    assert (grid.repeated, grid.dropped) == (1, 1)
    timing = tick_timing(t)
    assert timing.rate_hz == pytest.approx(100.0) and timing.period_max_s == pytest.approx(0.025)
    assert timing.off_by(50) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        frame_grid([0.0, 0.02, 0.01], 100)


def test_irregular_ticks_export_on_the_grid_with_a_warning(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, t = _irregular(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    cap = capsys.readouterr()
    rel = t - t[0]
    frames = round(rel[-1] * 100) + 1
    check_v3_layout(ds, [frames], JOINTS, 100)
    # the dataset lasts what the episode lasted, to half a frame (well within 1 %)
    assert abs((frames - 1) / 100 - rel[-1]) <= 0.005 + 1e-12
    assert abs((frames - 1) / 100 - rel[-1]) / rel[-1] < 0.01
    achieved = (len(t) - 1) / rel[-1]
    assert len(cap.err.splitlines()) == 1
    assert (f"fkdrl: warning: episode 0: the loop ran at {achieved:.1f} Hz, "
            f"{abs(achieved - 100) / 100:.1%} below the dataset's 100 fps") in cap.err
    assert "max 66.0 ms" in cap.err
    d = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    # each frame carries the tick measured nearest its time (its joint 0 is that time)
    for j, state in enumerate(d["observation.state"]):
        nearest = np.abs(rel - j / 100).min()
        assert abs(abs(state[0] - t[0] - j / 100) - nearest) < 1e-5, j
    # the success of tick 77 reaches a frame even if no frame carries tick 77 itself
    assert sum(d["next.success"]) >= 1
    # episodes show says how fast the loop went
    assert main(["episodes", "show", str(run), "0"]) == 0
    out = capsys.readouterr().out
    assert (f"rate    {achieved:.1f} Hz achieved over {rel[-1]:.2f} s (loop rate 100 Hz: "
            f"{abs(achieved - 100) / 100:.1%} below), tick period median") in out
    assert "max 66.0 ms" in out


def test_fps_can_be_chosen(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, t = _irregular(tmp_path / "run")
    achieved = (len(t) - 1) / (t[-1] - t[0])
    fps = round(achieved)
    assert main(["episodes", "export-lerobot", str(run), "--out", str(tmp_path / "ds"),
                 "--fps", str(fps)]) == 0
    cap = capsys.readouterr()
    assert "warning" not in cap.err and f"frames at {fps} fps" in cap.out
    check_v3_layout(tmp_path / "ds", [round((t[-1] - t[0]) * fps) + 1], JOINTS, fps)


# -- camera frames: the recording's video as LeRobot's video feature ----------------------------

CAMERA = "observation.images.camera"


def camera_image(seq: int, height: int = 120, width: int = 160) -> np.ndarray:
    """A rendered-looking BGR image that changes with ``seq``: gradients and a moving disc."""
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 255 // width, yy * 255 // height, np.full_like(xx, 40 + 5 * seq)], -1)
    img[(xx - 20 - 6 * seq) ** 2 + (yy - 60) ** 2 < 200] = (20, 200, 240)
    return img.astype(np.uint8)


def _video_recording(root: Path) -> tuple[Path, list[np.ndarray], list[list[int]]]:
    """Two episodes with irregular ticks and a camera slower than the loop: episode 0's first
    frame comes at its fourth tick, then a new frame every 4 ticks; episode 1's from its first.
    Returns the run, each episode's tick times and the camera seq each tick noted (-1: none)."""
    rng = np.random.default_rng(11)
    run = RunRecorder(root, 5, {"robot": {"name": "so101", "joints": JOINTS, "sha256": "0" * 64},
                                "runner": {"rate_hz": 100.0}})
    times, seqs = [], []
    seq = 0
    for ep, (n, first) in enumerate(((40, 3), (25, 0))):
        t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.006, 0.016, n - 1))])
        w = run.episode(ep)
        noted = []
        for k in range(n):
            if k >= first and (k - first) % 4 == 0:
                seq += 1
            s_k = seq if k >= first else -1
            noted.append(s_k)
            w.append(_tick(ep, k, [0.01 * k, 0.2, 0.3, 1.0, 0.0], t=float(t[k]), end=k == n - 1),
                     frame=None if s_k < 0 else Frame(camera_image(s_k), float(t[k]), s_k))
        w.close(STATUS_COMPLETE)
        times.append(t)
        seqs.append(noted)
    run.finish({})
    return root, times, seqs


def _expected_frames(times: list[np.ndarray], seqs: list[list[int]]) -> list[np.ndarray]:
    """The camera image of every dataset frame: that of the tick the frame carries (before an
    episode's first camera frame, that frame)."""
    out = []
    for t, noted in zip(times, seqs, strict=True):
        first = next(s for s in noted if s >= 0)
        out += [camera_image(max(noted[k], first)) for k in frame_grid(t, 100).tick]
    return out


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return math.inf if mse == 0 else 10 * math.log10(255.0**2 / mse)


def test_camera_frames_export_as_a_video_feature(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    run, times, seqs = _video_recording(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    capsys.readouterr()
    lengths = [round((t[-1] - t[0]) * 100) + 1 for t in times]
    info = check_v3_layout(ds, lengths, JOINTS, 100, video_keys=(CAMERA,))
    assert info["features"][CAMERA]["shape"] == [120, 160, 3]
    assert info["features"][CAMERA]["info"]["video.codec"] == "ffv1"
    video = ds / "videos" / CAMERA / "chunk-000" / "file-000.mp4"
    decoded = list(read_video(video))
    expected = _expected_frames(times, seqs)
    assert len(decoded) == len(expected) == sum(lengths)
    for j, (got, want) in enumerate(zip(decoded, expected, strict=True)):
        assert _psnr(got, want) >= 35.0, j
        np.testing.assert_array_equal(got, want)  # FFV1: lossless
    # the video feature's stats, as LeRobot computes image stats
    stats = json.loads((ds / "meta" / "stats.json").read_text())[CAMERA]
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    starts = np.cumsum([0, *lengths])
    parts = [lerobot_image_stats(np.stack(decoded[a:b])[..., ::-1])
             for a, b in itertools.pairwise(starts)]
    for i, part in enumerate(parts):
        for key, value in part.items():
            np.testing.assert_allclose(eps[f"stats/{CAMERA}/{key}"][i], value, atol=1e-5,
                                       err_msg=key)
    assert np.asarray(stats["mean"]).shape == (3, 1, 1)
    assert stats["count"] == [sum(int(p["count"][0]) for p in parts)]
    # --no-video leaves the camera out
    assert main(["episodes", "export-lerobot", str(run), "--out", str(tmp_path / "nv"),
                 "--no-video"]) == 0
    check_v3_layout(tmp_path / "nv", lengths, JOINTS, 100)


def test_lerobots_pyav_loader_returns_our_frames_at_their_timestamps(tmp_path: Path) -> None:
    pytest.importorskip("av")
    run, times, seqs = _video_recording(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    data = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet").to_pydict()
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    video = ds / "videos" / CAMERA / "chunk-000" / "file-000.mp4"
    expected = _expected_frames(times, seqs)
    for i in range(len(eps["episode_index"])):
        a, b = eps["dataset_from_index"][i], eps["dataset_to_index"][i]
        query = [eps[f"videos/{CAMERA}/from_timestamp"][i] + ts for ts in data["timestamp"][a:b]]
        got = lerobot_decode_pyav(video, query)
        for j, frame in enumerate(got):
            assert _psnr(frame, expected[a + j][..., ::-1]) >= 35.0, (i, j)


def test_lerobots_own_loader_where_installed(tmp_path: Path) -> None:
    """LeRobot's LeRobotDataset on the export, where ``lerobot`` is importable (it pins other
    torch and Python versions than this project, so the suite does not install it)."""
    lerobot_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    run, times, seqs = _video_recording(tmp_path / "run")
    ds = tmp_path / "ds"
    assert main(["episodes", "export-lerobot", str(run), "--out", str(ds)]) == 0
    dataset = lerobot_dataset.LeRobotDataset("local/fkdrl", root=ds)
    expected = _expected_frames(times, seqs)
    for i in (0, len(expected) // 2, len(expected) - 1):
        item = dataset[i]
        rgb = (item[CAMERA].numpy().transpose(1, 2, 0) * 255).round().astype(np.uint8)
        assert _psnr(rgb, expected[i][..., ::-1]) >= 35.0


def test_episodes_with_and_without_frames_are_refused_together(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = RunRecorder(tmp_path / "run", 5, {"robot": {"name": "so101", "joints": JOINTS,
                                                      "sha256": "0" * 64},
                                            "runner": {"rate_hz": 100.0}})
    for ep, with_frames in enumerate((True, False)):
        w = run.episode(ep)
        for k in range(5):
            w.append(_tick(ep, k, [0.0, 0.2, 0.3, 1.0, 0.0], t=0.01 * k, end=k == 4),
                     frame=Frame(camera_image(k), 0.0, k) if with_frames else None)
        w.close(STATUS_COMPLETE)
    run.finish({})
    assert main(["episodes", "export-lerobot", str(tmp_path / "run"), "--out",
                 str(tmp_path / "ds")]) == 2
    err = capsys.readouterr().err
    assert "episode(s) [1] have no whole video" in err and "pass --no-video" in err
    assert not (tmp_path / "ds").exists()
    assert main(["episodes", "export-lerobot", str(tmp_path / "run"), "--out",
                 str(tmp_path / "ds"), "--no-video"]) == 0
    check_v3_layout(tmp_path / "ds", [5, 5], JOINTS, 100)
