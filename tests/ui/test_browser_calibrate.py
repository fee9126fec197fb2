"""The Calibrate page on an arm in a real browser (headless Chromium, as test_browser.py):
``fkdrl ui --port-device PTY --camera FOLDER`` on ``fkdrl mock serve``'s pty; the servo step
started by clicking, its question answered with Continue, the joints shown live, Stop."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from ui.conftest import start_wizard

from .test_calibrate_hardware import _ui_server

pytest.importorskip("fastapi", reason="the ui extra is not installed")
pytest.importorskip("pybullet", reason="the mock needs the sim extra")


@pytest.mark.fkdrl_robot("arm4")
def test_the_servo_step_s_questions_and_joints_on_the_page(
        browser: Any, fkdrl_pty: str, tmp_path: Path) -> None:
    import cv2
    import numpy as np

    camera = tmp_path / "camera"
    camera.mkdir()
    cv2.imwrite(str(camera / "f.png"), np.full((48, 64, 3), 90, np.uint8))
    server = _ui_server(tmp_path / "runs",
                        ["--port-device", fkdrl_pty, "--camera", str(camera)])
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(30_000)
    try:
        start_wizard(page, server.url, "servos")
        page.wait_for_selector("#question-card:not([hidden])")
        assert "reference pose" in page.inner_text("#question")
        assert page.is_hidden("#done")  # this question takes Enter only
        first = page.get_attribute("#question-card", "data-seq")
        page.wait_for_selector("#joints-table tr[data-joint='base_yaw']")
        seq = page.get_attribute("#joints-text", "data-seq")
        page.wait_for_function(
            f"document.getElementById('joints-text').dataset.seq !== '{seq}'")
        page.wait_for_function("document.getElementById('camera').dataset.seq !== ''")
        page.click("#continue")
        page.wait_for_function(
            f"document.getElementById('question-card').dataset.seq !== '{first}'")
        page.click("#stop")
        page.wait_for_function("document.getElementById('state').textContent === 'stopped'")
        page.wait_for_selector("#question-card", state="hidden")
    finally:
        page.close()
        server.close()


def test_a_view_dropped_by_clicking(browser: Any, ui_server: Any) -> None:
    """The mock's intrinsics step done from the page, then a view's Drop clicked: its row and
    picture gone, the RMS recomputed and shown, the file rewritten without it."""
    import json

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(120_000)
    try:
        start_wizard(page, ui_server.url, "intrinsics", views=6)
        page.wait_for_function("document.getElementById('state').textContent === 'done'")
        page.wait_for_selector("#views-table button.drop")
        page.wait_for_selector("#steps-table button.redo[data-step='intrinsics']")
        rms = page.inner_text("#rms")
        view = page.get_attribute("#views-table button.drop", "data-view")
        assert page.is_visible(f"#views-saved a[data-saved='intrinsics-{view}.jpg']")
        page.click(f"#views-table button.drop[data-view='{view}']")
        page.wait_for_selector(f"#views-table button.drop[data-view='{view}']",
                               state="detached")
        page.wait_for_function(f"document.getElementById('rms').textContent !== {rms!r}")
        after = page.inner_text("#rms")
        assert f"dropped {view}" in page.inner_text("#dropped")
        assert "dropped from the page" in page.inner_text(f"#views-table tr[data-view='{view}']")
        page.wait_for_selector(f"#views-saved a[data-saved='intrinsics-{view}.jpg']",
                               state="detached")
    finally:
        page.close()
    (path,) = ui_server.runs.glob("calibration-arm4-*.json")
    report = json.loads(path.read_text(encoding="utf-8"))["camera"]["report"]
    assert view not in report["views_used"]
    assert after.startswith(f"RMS {report['rms_px']:.3f} px"), after


def test_a_hand_eye_pose_dropped_by_clicking_makes_the_marker_stale(
        browser: Any, ui_server: Any) -> None:
    """The mock's intrinsics, hand-eye extrinsics and marker steps done from the page, then
    the worst hand-eye pose's Drop clicked: its row and picture gone, the RMS recomputed and
    shown, the marker step shown stale with what it was measured through, the file rewritten
    without the pose. ``FKDRL_UI_SCREENSHOTS`` saves the page then (docs/ui.md's)."""
    import json

    from .test_browser import _shot

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(300_000)  # three steps of the mock on a loaded machine
    try:
        page.goto(ui_server.url + "/calibrate")
        page.wait_for_function("document.getElementById('state').textContent === 'idle'")
        for step in ("servos", "check"):
            page.uncheck(f"input.step[value='{step}']")
        page.fill("#views", "6")
        page.select_option("#extrinsics", "hand-eye")
        page.click("#start")
        page.wait_for_function("document.getElementById('state').textContent === 'done'")
        page.wait_for_selector("#extrinsics-table button.drop")
        page.wait_for_selector("#marker-table button.drop")
        rms = page.inner_text("#extrinsics-rms")
        errors = {r.get_attribute("data-view"):
                  float(r.query_selector("td:nth-child(2)").inner_text())
                  for r in page.query_selector_all("#extrinsics-table tr[data-view]")}
        worst = max(errors, key=errors.__getitem__)
        assert page.is_visible(f"#views-saved a[data-saved='extrinsics-{worst}.jpg']")
        page.click(f"#extrinsics-table button.drop[data-view='{worst}']")
        page.wait_for_selector(f"#extrinsics-table button.drop[data-view='{worst}']",
                               state="detached")
        page.wait_for_function(
            f"document.getElementById('extrinsics-rms').textContent !== {rms!r}")
        after = page.inner_text("#extrinsics-rms")
        assert f"dropped {worst} (extrinsics)" in page.inner_text("#dropped")
        assert "stale now: marker" in page.inner_text("#dropped")
        assert "dropped from the page" in page.inner_text(
            f"#extrinsics-table tr[data-view='{worst}']")
        page.wait_for_function("document.querySelector(\"#steps-table tr[data-step='marker'] "
                               "td:nth-child(2)\").textContent === 'stale'")
        assert "measured through servos, intrinsics, extrinsics" in page.inner_text(
            "#steps-table tr[data-step='marker']")
        assert page.inner_text("#steps-table tr[data-step='marker'] button.redo") == "Redo"
        page.wait_for_selector(f"#views-saved a[data-saved='extrinsics-{worst}.jpg']",
                               state="detached")
        _shot(page, "calibrate-poses.png")
    finally:
        page.close()
    (path,) = ui_server.runs.glob("calibration-arm4-*.json")
    saved = json.loads(path.read_text(encoding="utf-8"))
    report = saved["extrinsics"]["report"]
    assert worst not in [p["view"] for p in report["poses"]]
    assert saved["steps"]["marker"] == "stale" and saved["steps"]["extrinsics"] == "done"
    assert after.startswith(f"RMS {report['rms_px']:.3f} px over {len(report['poses'])} "
                            "poses"), after
