"""Recordings as a person meets them: a refused run leaves no folder behind, ``episodes ls``
finds a demo's recording one level down, ``episodes show`` prints text (no Python reprs)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main

PORT = "simservo://arm4?protocol=feetech&realtime=0"
RUN = ["run", "--robot", "arm4", "--port", PORT, "--protocol", "feetech", "--policy",
       "shipped:arm4"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``runs/`` holding a run's recording one level down (as the demo writes it:
    ``runs/demo-X/recording``) with two episodes."""
    root = tmp_path_factory.mktemp("recordings") / "runs"
    assert main([*RUN, "--block", "0.17,0.02,0.3", "--episodes", "2", "--no-home",
                 "--out", str(root / "session" / "recording"), "--json"]) == 0
    return root


def test_a_refused_run_leaves_no_empty_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    assert main([*RUN, "--target", "5,0.05,0.03,0.286,0.710,1.571"]) == 2
    assert "target refused" in capsys.readouterr().err
    assert not list(tmp_path.glob("runs/run-*"))
    # A folder the user named keeps the refusal on record (and takes the same run again).
    assert main([*RUN, "--target", "5,0.05,0.03,0.286,0.710,1.571", "--out", "mine"]) == 2
    assert sorted(p.name for p in (tmp_path / "mine").iterdir()) == ["run.json"]


def test_episodes_ls_finds_recordings_one_level_down(runs: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    capsys.readouterr()
    assert main(["episodes", "ls", str(runs), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [(r["run"], r["episodes"], r["robot"]) for r in rows] == \
        [("session/recording", 2, "arm4")]
    assert main(["episodes", "ls", str(runs)]) == 0
    assert "session/recording" in capsys.readouterr().out


def test_episodes_show_prints_text(runs: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = str(runs / "session" / "recording")
    capsys.readouterr()
    assert main(["episodes", "show", rec]) == 0
    out = capsys.readouterr().out
    assert "{'" not in out and "': " not in out, out
    assert "robot        arm4, 4 joints (base_yaw, shoulder, elbow, wrist), builtin:arm4" in out
    assert "versions     fkdrl-hil " in out and "numpy " in out
    assert main(["episodes", "show", rec, "1"]) == 0
    out = capsys.readouterr().out
    assert "{'" not in out and "[0." not in out, out
    assert "  target  x 0.1" in out and "heading " in out


def test_demo_tiles_have_captions_below_and_mark_the_target() -> None:
    import numpy as np

    from calibration.camera import project_points
    from calibration.store import load_calibration
    from hil.cli.demo import TILE_WIDTH, _caption, _mark_target
    from policies.assets import resolve_calibration
    from policies.robot import load_robot

    image = np.full((480, 640, 3), 128, dtype=np.uint8)
    tile = _caption(image, ["episode 0: success in 1 step", "tool 0.5 mm from target"])
    assert tile.shape == (360 + 2 * 24 + 8, TILE_WIDTH, 3)
    assert (tile[:360] == 128).all()  # nothing drawn over the picture
    band = tile[360:]
    rows_with_ink = np.flatnonzero((band < 100).any(axis=(1, 2)))
    assert rows_with_ink.size and np.ptp(rows_with_ink) >= 26  # two lines of ~14 px letters

    cal = load_calibration(resolve_calibration("shipped:arm4"), load_robot("arm4"))
    target, tool = np.array([0.17, 0.02, 0.03]), np.array([0.15, -0.05, 0.03])
    marked = _mark_target(image, cal, target, tool)
    (tu, tv), (pu, pv) = np.rint(project_points(cal.camera, cal.T_base_cam, [target, tool]))
    assert (marked[int(tv), int(tu)] == (255, 0, 255)).all()  # the cross at the target
    assert (marked[int(pv), int(pu)] == (255, 255, 0)).all()  # the tool's dot
