"""The page in a real browser (headless Chromium, Debian's, driven by playwright): ``fkdrl ui
--mock --robot arm4`` in a subprocess; a run started from the Run page, its live image seen
to change, Stop pressed, the run ended in the runner's safe stop with its recording intact;
the recording then browsed on the Recordings page.

``FKDRL_UI_SCREENSHOTS=DIR`` also saves a screenshot of each page there (docs/ui.md's)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from policies.episodes import load_run

SHOTS = os.environ.get("FKDRL_UI_SCREENSHOTS")


def _shot(page: Any, name: str) -> None:
    if SHOTS:
        Path(SHOTS).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(SHOTS) / name), full_page=True)


def test_run_page_live_image_and_stop_end_in_a_safe_stop(browser: Any, ui_server: Any) -> None:
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(30_000)
    try:
        page.goto(ui_server.url + "/run")
        assert page.inner_text("#state") == "idle"
        page.fill("#episodes", "4")
        page.click("#start")
        # Two different frames shown, one after the other (the image's sequence number
        # changes once a new frame has loaded in the page).
        page.wait_for_function("document.getElementById('camera').dataset.seq !== ''")
        first = page.get_attribute("#camera", "data-seq")
        page.wait_for_function(
            f"(() => {{ const s = document.getElementById('camera').dataset.seq;"
            f" return s !== '' && s !== {json.dumps(first)}; }})()")
        second = page.get_attribute("#camera", "data-seq")
        assert first != second
        assert page.evaluate("document.getElementById('camera').naturalWidth") > 0
        page.wait_for_selector("#episodes-table tbody tr")  # an episode finished
        page.wait_for_function("document.getElementById('tool-error').textContent !== '-'")
        _shot(page, "run.png")
        assert page.is_enabled("#stop")
        page.click("#stop")
        page.wait_for_function("document.getElementById('state').textContent === 'stopped'",
                               timeout=60_000)
        page.wait_for_selector("#summary-card:not([hidden])")
        assert "SAFE STOP: Stop pressed on the page" in page.inner_text("#summary")
        _shot(page, "run-stopped.png")

        (folder,) = [p for p in ui_server.runs.iterdir() if p.is_dir()]
        meta = json.loads((folder / "run.json").read_text())
        assert meta["finished"] is True
        assert [s["cause"] for s in meta["summary"]["safe_stops"]] == [
            "Stop pressed on the page"]
        rec = load_run(folder)
        assert rec.episodes and all(e.sound for e in rec.episodes)
        assert all(e.table().num_rows == e.rows for e in rec.episodes)
        assert len(rec.episodes) < 4  # stopped before the last

        page.click("text=Recordings")
        page.wait_for_selector(f"#recordings-table tr[data-name='{folder.name}']")
        page.click(f"text={folder.name}")
        page.wait_for_selector("#episode-table tbody tr[data-index='0']")
        page.wait_for_function(
            "!document.getElementById('diagnosis').textContent.startsWith('diagnosing')")
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            return
        page.click("#episode-table tbody tr[data-index='0'] button")
        page.wait_for_function("document.getElementById('plot').naturalWidth > 0")
        _shot(page, "recordings.png")
    finally:
        page.close()
    assert ui_server.close() == 130  # Ctrl-C's status, after the server's orderly end


def test_calibrate_page_runs_the_wizard_by_clicking(browser: Any, ui_server: Any) -> None:
    """The intrinsics step, chosen on the page, done on the mock: the live image with the
    board, the steps, the coverage and the calibration file."""
    from calibration.store import load_calibration
    from policies.robot import load_robot

    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(60_000)
    try:
        page.goto(ui_server.url + "/calibrate")
        page.wait_for_function("document.getElementById('state').textContent === 'idle'")
        for step in ("servos", "extrinsics", "marker", "check"):
            page.uncheck(f"input.step[value='{step}']")
        page.fill("#views", "6")
        page.click("#start")
        page.wait_for_function("document.getElementById('camera').dataset.seq !== ''")
        page.wait_for_function("document.getElementById('state').textContent === 'done'",
                               timeout=120_000)
        assert page.inner_text("#steps-table tr[data-step='intrinsics'] td:nth-child(2)") \
            == "done"
        assert page.inner_text("#coverage-text").startswith("6 views")
        page.wait_for_selector("#views-table tr[data-view]")
        assert page.inner_text("#rms").startswith("RMS ")
        _shot(page, "calibrate.png")
    finally:
        page.close()
    (path,) = ui_server.runs.glob("calibration-arm4-*.json")
    cal = load_calibration(path, load_robot("arm4"))
    assert cal.camera is not None and cal.steps["intrinsics"] == "done"
