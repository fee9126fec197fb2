"""The camera frames of a recording: each distinct frame a tick notes goes once, in order, to
the episode's lossless video, and the tick's ``video_frame`` indexes it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.camera import Frame
from hil.cli import main
from hil.recorder import RunRecorder, read_video, read_video_frame
from policies.episodes import STATUS_COMPLETE, Tick, video_file_name


def camera_image(k: int, height: int = 96, width: int = 128) -> np.ndarray:
    """A rendered-looking BGR image that changes with ``k``: a gradient and a moving disc."""
    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 2 % 256, yy * 2 % 256, np.full_like(xx, 40 + 3 * k)], -1)
    img[(xx - 20 - 4 * k) ** 2 + (yy - 48) ** 2 < 150] = (20, 200, 240)
    return img.astype(np.uint8)


def tick(k: int, t: float) -> Tick:
    return Tick(episode=0, step=0, tick=k, t=t, ticks=[2048] * 2, q=[0.1 * k, 0.0],
                action_raw=[0.0, 0.0], command=[0.0, 0.0], filter_flags=0, p_e=[0.0] * 6,
                p_g=[0.0] * 6, d=0.1)


def test_distinct_frames_are_stored_once_and_indexed(tmp_path: Path) -> None:
    run = RunRecorder(tmp_path, 2, {"runner": {"rate_hz": 100.0}})
    w = run.episode(0)
    seqs = [None, 7, 7, 8, 8, 8, 9, 11]  # no frame yet, then frames as a camera delivers them
    for k, seq in enumerate(seqs):
        w.append(tick(k, 0.01 * k), frame=None if seq is None else Frame(camera_image(seq),
                                                                          0.0, seq))
    w.close(STATUS_COMPLETE)
    table = pq.read_table(tmp_path / "episode_0000.parquet")
    assert table.column("video_frame").to_pylist() == [-1, 0, 0, 1, 1, 1, 2, 3]
    meta = json.loads(table.schema.metadata[b"fkdrl.episode"])
    assert meta["video"] == {"file": video_file_name(0), "codec": "ffv1", "frames": 4,
                             "width": 128, "height": 96}
    frames = list(read_video(tmp_path / video_file_name(0)))
    assert len(frames) == 4
    for img, seq in zip(frames, (7, 8, 9, 11), strict=True):
        np.testing.assert_array_equal(img, camera_image(seq))  # lossless
    np.testing.assert_array_equal(read_video_frame(tmp_path / video_file_name(0), 2),
                                  camera_image(9))


def test_no_video_and_no_camera_write_no_file(tmp_path: Path) -> None:
    run = RunRecorder(tmp_path / "a", 2, {}, video=False)
    w = run.episode(0)
    w.append(tick(0, 0.0), frame=Frame(camera_image(0), 0.0, 1))
    w.close(STATUS_COMPLETE)
    assert pq.read_table(tmp_path / "a" / "episode_0000.parquet").column(
        "video_frame").to_pylist() == [-1]
    assert not (tmp_path / "a" / video_file_name(0)).exists()
    run = RunRecorder(tmp_path / "b", 2, {})
    w = run.episode(0)
    w.append(tick(0, 0.0))
    w.close(STATUS_COMPLETE)
    assert not (tmp_path / "b" / video_file_name(0)).exists()
    meta = json.loads(pq.read_table(tmp_path / "b" / "episode_0000.parquet").schema.metadata[
        b"fkdrl.episode"])
    assert "video" not in meta


def test_a_frame_of_another_size_is_not_stored(tmp_path: Path) -> None:
    run = RunRecorder(tmp_path, 2, {})
    w = run.episode(0)
    w.append(tick(0, 0.0), frame=Frame(camera_image(0), 0.0, 1))
    w.append(tick(1, 0.01), frame=Frame(camera_image(1, 64, 64), 0.0, 2))
    w.close(STATUS_COMPLETE)
    table = pq.read_table(tmp_path / "episode_0000.parquet")
    assert table.column("video_frame").to_pylist() == [0, -1]
    meta = json.loads(table.schema.metadata[b"fkdrl.episode"])
    assert meta["video"]["frames"] == 1 and "64x64" in meta["video"]["error"]


def test_episodes_frames_takes_a_frame_or_a_contact_sheet(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    run = RunRecorder(tmp_path / "run", 2, {"runner": {"rate_hz": 100.0}})
    w = run.episode(0)
    for k in range(12):
        seq = k // 3 if k >= 2 else None
        w.append(tick(k, 0.01 * k), frame=None if seq is None else Frame(camera_image(seq),
                                                                          0.0, seq))
    w.close(STATUS_COMPLETE)
    run.finish({})
    one = tmp_path / "tick7.png"
    assert main(["episodes", "frames", str(tmp_path / "run"), "0", "--tick", "7",
                 "--out", str(one)]) == 0
    np.testing.assert_array_equal(cv2.imread(str(one)), camera_image(7 // 3))
    sheet = tmp_path / "sheet.png"
    assert main(["episodes", "frames", str(tmp_path / "run"), "0", "--count", "4",
                 "--out", str(sheet)]) == 0
    assert "4 camera frames" in capsys.readouterr().out
    assert main(["episodes", "show", str(tmp_path / "run"), "0"]) == 0
    assert "video   4 camera frames, 128x96, episode_0000.video.mkv" in capsys.readouterr().out
    assert cv2.imread(str(sheet)).shape[1] == 4 * 320
    # a tick before the first frame, and an episode without video, are one-line refusals
    assert main(["episodes", "frames", str(tmp_path / "run"), "0", "--tick", "0",
                 "--out", str(one)]) == 2
    assert "tick 0 of episode 0 noted no camera frame (ticks with one: 2 .. 11)" in (
        capsys.readouterr().err)
    bare = RunRecorder(tmp_path / "bare", 2, {}, video=False)
    w = bare.episode(0)
    w.append(tick(0, 0.0), frame=Frame(camera_image(0), 0.0, 1))
    w.close(STATUS_COMPLETE)
    assert main(["episodes", "frames", str(tmp_path / "bare"), "0", "--out", str(one)]) == 2
    assert "episode 0 has no camera frames" in capsys.readouterr().err


def test_frames_the_encoder_cannot_keep_up_with_are_counted_not_queued(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    import hil.recorder as recorder

    release = threading.Event()
    written: list[int] = []

    class SlowWriter:  # an encoder that takes as long as the test says
        def write(self, img: np.ndarray) -> None:
            release.wait()
            written.append(int(img[0, 0, 2]))

        def release(self) -> None:
            pass

    monkeypatch.setattr(recorder, "open_video_writer", lambda *a: SlowWriter())
    video = recorder.EpisodeVideo(tmp_path / "v.mkv", queue_frames=2)
    # the first frame goes to the (stuck) encoder as soon as it is taken from the queue, so
    # at most 2 + 1 frames are in hand; the rest find the queue full
    got = [video.add(seq, camera_image(seq)) for seq in range(8)]
    assert got[:2] == [0, 1] and got.count(-1) >= 4 and video.dropped == got.count(-1)
    release.set()
    meta = video.close()
    assert meta is not None and meta["dropped"] == video.dropped
    assert meta["frames"] == len(written) == len([g for g in got if g >= 0])
