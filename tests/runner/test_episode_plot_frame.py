"""``fkdrl episodes plot --frame first|last|TICK``: the camera frame a tick noted, read from the
episode's recorded video, drawn beside the episode's plots; refusals name the bad value."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from hil.camera import Frame
from hil.cli import main
from hil.recorder import RunRecorder
from policies.episodes import STATUS_COMPLETE, Tick, load_run

pytest.importorskip("matplotlib", reason="the plot extra is not installed")

PNG = b"\x89PNG\r\n\x1a\n"
TICKS = 24
FIRST_FRAME_TICK = 3


def _image(seq: int) -> np.ndarray:
    """A BGR picture that differs with ``seq`` in every channel (so a swap of B and R shows)."""
    yy, xx = np.mgrid[0:48, 0:64]
    img = np.stack([xx * 4, yy * 5, np.full_like(xx, 10 * seq)], -1)
    img[(xx - 5 - 2 * seq) ** 2 + (yy - 24) ** 2 < 40] = (30, 200, 250)
    return img.astype(np.uint8)


def _seq(k: int) -> int:
    """The camera frame tick ``k`` noted: none before tick 3, then a new one every 4 ticks."""
    return -1 if k < FIRST_FRAME_TICK else (k - FIRST_FRAME_TICK) // 4


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Episode 0 with camera frames, episode 1 without (recorded with no camera)."""
    root = tmp_path_factory.mktemp("rec") / "run"
    run = RunRecorder(root, 4, {"robot": {"name": "arm4", "joints": ["a", "b", "c", "d"],
                                          "sha256": "0" * 64}, "runner": {"rate_hz": 100.0}})
    for ep in (0, 1):
        w = run.episode(ep)
        for k in range(TICKS):
            q = [0.01 * k, 0.2, -0.3, 0.1]
            tick = Tick(episode=ep, step=k // 6, tick=k, t=2.0 + 0.01 * k, ticks=[2048] * 4,
                        q=q, action_raw=[0.0] * 4, command=q, filter_flags=0,
                        p_e=[0.1, 0.0, 0.05, 0.0, 0.0, 0.0], p_g=[0.12, 0.0, 0.05, 0, 0, 0],
                        d=0.02, step_end=k % 6 == 5)
            s = _seq(k)
            w.append(tick, frame=Frame(_image(s), 2.0 + 0.01 * k, s) if ep == 0 and s >= 0
                     else None)
        w.close(STATUS_COMPLETE)
    run.finish({})
    return root


def _camera(fig: object) -> np.ndarray:
    (img,) = [im for ax in fig.axes for im in ax.get_images()  # type: ignore[attr-defined]
              if im.get_gid() == "camera"]
    return np.asarray(img.get_array())


@pytest.mark.parametrize(("choice", "tick"), [("first", FIRST_FRAME_TICK), ("last", TICKS - 1),
                                              ("10", 10), ("3", 3)])
def test_the_frame_of_the_tick_is_drawn_beside_the_plots(recording: Path, choice: str,
                                                         tick: int) -> None:
    from hil.app.plots import episode_camera_frame, episode_figure, frame_choice

    rec = load_run(recording)
    ep = rec.episodes[0]
    frame = episode_camera_frame(ep, frame_choice(choice))
    assert frame.tick == tick and frame.index == _seq(tick)
    assert frame.t == pytest.approx(0.01 * tick)
    np.testing.assert_array_equal(frame.image, _image(_seq(tick)))  # FFV1: lossless
    fig = episode_figure(ep, rec.meta, frame)
    np.testing.assert_array_equal(_camera(fig), _image(_seq(tick))[..., ::-1])  # as RGB
    marks = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == "frame_tick"]
    assert len(marks) == 4 and all(ln.get_xdata()[0] == pytest.approx(0.01 * tick)
                                   for ln in marks)
    # the plots are those of the plain figure
    plain = episode_figure(ep, rec.meta)
    assert not [im for ax in plain.axes for im in ax.get_images()]
    q_plain = next(ln for ax in plain.axes for ln in ax.get_lines() if ln.get_gid() == "q:0")
    q_with = next(ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == "q:0")
    np.testing.assert_array_equal(q_plain.get_ydata(), q_with.get_ydata())


def test_episodes_plot_frame_writes_the_picture(recording: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "pics"
    assert main(["episodes", "plot", str(recording), "--episode", "0", "--frame", "last",
                 "--out", str(out)]) == 0
    assert "camera frame last" in capsys.readouterr().out
    (png,) = out.iterdir()
    assert png.name == "episode_000.png" and png.read_bytes()[:8] == PNG
    # wider than the picture without a frame
    assert main(["episodes", "plot", str(recording), "--episode", "0", "--out",
                 str(tmp_path / "plain")]) == 0
    import matplotlib.image as mpimg

    with_frame = mpimg.imread(png)
    plain = mpimg.imread(tmp_path / "plain" / "episode_000.png")
    assert with_frame.shape[1] > plain.shape[1]


@pytest.mark.parametrize(("argv", "message"), [
    (["--episode", "0", "--frame", "999"],
     f"--frame 999: tick 999 is out of range: episode 0 has ticks 0 .. {TICKS - 1}"),
    (["--episode", "0", "--frame", "1"],
     f"--frame 1: tick 1 of episode 0 noted no camera frame (ticks with one: "
     f"{FIRST_FRAME_TICK} .. {TICKS - 1})"),
    (["--episode", "1", "--frame", "last"],
     "--frame last: episode 1 has no camera frames (recorded without a camera or with "
     "--no-video; no episode_0001.video.mkv)"),
    (["--frame", "first"], "episode 1 has no camera frames"),
])
def test_a_frame_the_episode_lacks_is_refused_by_name(recording: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str],
                                                      argv: list[str], message: str) -> None:
    out = tmp_path / "pics"
    assert main(["episodes", "plot", str(recording), *argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not any(out.glob("episode_001.png"))


@pytest.mark.parametrize("bad", ["lats", "-2", "1.5", ""])
def test_a_frame_that_is_no_tick_is_refused_by_name(recording: Path, bad: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["episodes", "plot", str(recording), "--frame", bad]) == 2
    assert f"--frame: {bad!r} is not first, last or a tick number" in capsys.readouterr().err


def test_the_recordings_plot_takes_a_frame(recording: Path) -> None:
    from hil.app.plots import PlotError
    from hil.app.recordings import episode_plot_png

    png = episode_plot_png(recording.parent, recording.name, 0, "last")
    assert png[:8] == PNG
    assert len(png) > len(episode_plot_png(recording.parent, recording.name, 0))
    with pytest.raises(PlotError, match="episode 1 has no camera frames"):
        episode_plot_png(recording.parent, recording.name, 1, 7)
