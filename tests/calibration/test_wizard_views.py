"""The wizard's views saved with their detections drawn (CLI and page): one picture per view
a step kept, labelled with its reprojection error, none for a view the step dropped."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.store import load_calibration
from calibration.wizard import WizardOptions
from hil.app.calibrate import run_wizard_here
from hil.app.calibrate_views import INDEX, draw_detections, view_errors, views_folder
from hil.cli import main
from policies.robot import RobotModel

pytest.importorskip("pybullet")

OUTLIER_POSE = 2
"""The board pose whose frames the stretched camera gives (a view no lens explains)."""


def _stretched(image: np.ndarray, sx: float = 1.07) -> np.ndarray:
    """``image`` stretched along x about its centre: a view the other views' camera cannot
    have taken, so the intrinsics step drops it as an outlier."""
    h, w = image.shape[:2]
    M = np.array([[sx, 0.0, (1 - sx) * w / 2], [0.0, 1.0, 0.0]])
    return cv2.warpAffine(image, M, (w, h), borderValue=(128, 128, 128))


def _env_with_an_outlier(model: RobotModel) -> object:
    from hil.sim.wizard_mock import MockEnv

    class OneBadView(MockEnv):
        def intrinsics_frames(self, board):  # type: ignore[no-untyped-def]
            for k, image in enumerate(super().intrinsics_frames(board)):
                yield _stretched(image) if k // 3 == OUTLIER_POSE else image

    return OneBadView(model, seed=0, print_fn=lambda s: None, servo_faults=False)


def test_intrinsics_views_are_saved_drawn_and_the_dropped_one_is_not(
        tmp_path: Path, arm4: RobotModel) -> None:
    out = tmp_path / "cal.json"
    opts = WizardOptions(intrinsics_views=8, fresh=True,
                         skip=frozenset({"servos", "extrinsics", "marker", "check"}))
    cal, album = run_wizard_here(arm4, out, _env_with_an_outlier(arm4), opts)
    report = cal.camera_report
    used, rejected = report["views_used"], [r["view"] for r in report["views_rejected"]]
    assert rejected, report  # the stretched view was dropped
    assert album.folder == views_folder(out) == tmp_path / "cal-views"
    files = sorted(p.name for p in album.folder.glob("*.jpg"))
    assert files == sorted(f"intrinsics-{name}.jpg" for name in used)
    assert not any(name in f for name in rejected for f in files)
    index = json.loads((album.folder / INDEX).read_text())
    assert {v["view"]: v["rms_px"] for v in index.values()} == pytest.approx(used)
    picture = cv2.imread(str(album.folder / files[0]))
    assert picture.shape[0] == cal.camera.height + 28 and picture.shape[1] == cal.camera.width


def test_a_redone_step_replaces_its_pictures(tmp_path: Path, arm4: RobotModel) -> None:
    from hil.sim.wizard_mock import MockEnv

    out = tmp_path / "cal.json"
    skip = frozenset({"servos", "extrinsics", "marker", "check"})
    for seed, views in ((0, 5), (1, 4)):
        env = MockEnv(arm4, seed=seed, print_fn=lambda s: None, servo_faults=False)
        cal, album = run_wizard_here(arm4, out, env, WizardOptions(
            intrinsics_views=views, skip=skip, redo=frozenset({"intrinsics"})))
    files = sorted(p.name for p in album.folder.glob("intrinsics-*.jpg"))
    assert files == sorted(f"intrinsics-{n}.jpg" for n in cal.camera_report["views_used"])
    assert len(files) + len(cal.camera_report["views_rejected"]) == 4


def test_the_cli_wizard_saves_every_step_s_views_and_names_the_folder(
        tmp_path: Path, arm4: RobotModel, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "arm4.json"
    assert main(["calibrate", "wizard", "--mock", "--robot", "arm4", "--out", str(out),
                 "--views", "6", "--fresh", "--skip", "servos",
                 "--mock-nominal-servos"]) == 0
    text = capsys.readouterr().out
    folder = views_folder(out)
    assert f"views with their detections drawn: {folder}/" in text
    saved = json.loads(out.read_text())
    pictures = {p.name for p in folder.glob("*.jpg")}
    wanted = {f"{step}-{view}.jpg" for step in ("intrinsics", "extrinsics", "marker", "check")
              for view in view_errors(step, saved)}
    assert pictures == wanted
    assert "extrinsics-table.jpg" in pictures and "check-check.jpg" in pictures
    dropped = [s[0] for s in saved["marker"]["report"]["skipped"]]
    assert not any(f"marker-{name}.jpg" in pictures for name in dropped)
    assert sum(p.startswith("marker-") for p in pictures) == saved["marker"]["report"]["views"]
    assert f"({len(pictures)} pictures)" in text


def test_draw_detections_marks_the_board_the_marker_and_the_block(arm4: RobotModel) -> None:
    """On the mock's camera with the shipped calibration: the block placed on the table and
    the tool marker in view are found and drawn, and the label is in the band."""
    from calibration.marker import ToolMarker
    from hil.sim.camera import default_virtual_camera, mock_tool_marker
    from policies.assets import shipped_calibration_for
    from policies.world import SimWorld

    cal = load_calibration(shipped_calibration_for("arm4"), arm4)
    marker = mock_tool_marker(arm4)
    with SimWorld(arm4) as world:
        world.reset_joints(arm4.home_q)
        world.place_block(0.17, 0.02, 0.3)
        image = default_virtual_camera(world, marker=marker).render()
    img, found = draw_detections(image, "check: 0.123 px", marker=ToolMarker(size=marker.size),
                                 calibration=cal, model=arm4)
    assert found.block_px is not None
    assert img.shape[0] == image.shape[0] + 28
    assert (img[-28:] < 128).any()  # the label's text
    assert (img[:-28] != image).any()


@pytest.mark.parametrize("module", ["hil.app.calibrate_steps", "hil.app.calibrate_views",
                                    "hil.app.calibrate_person", "hil.cli.calibrate"])
def test_the_calibration_layer_imports_no_torch_pybullet_or_web_framework(module: str) -> None:
    import subprocess
    import sys

    code = (f"import sys, importlib; importlib.import_module({module!r}); "
            "print(','.join(m for m in ('torch', 'pybullet', 'fastapi') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""
