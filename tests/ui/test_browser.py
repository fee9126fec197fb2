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

from ui.conftest import start_wizard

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
        start_wizard(page, ui_server.url, "intrinsics", views=6)
        page.wait_for_function("document.getElementById('camera').dataset.seq !== ''")
        page.wait_for_function("document.getElementById('state').textContent === 'done'",
                               timeout=120_000)
        assert page.inner_text("#steps-table tr[data-step='intrinsics'] td:nth-child(2)") \
            == "done"
        assert page.inner_text("#coverage-text").startswith("6 views")
        page.wait_for_selector("#views-table tr[data-view]")
        assert page.inner_text("#rms").startswith("RMS ")
        page.wait_for_selector("#views-table button.drop")  # shown once the wizard ended
        page.wait_for_selector("#steps-table button.redo[data-step='intrinsics']")
        _shot(page, "calibrate.png")
    finally:
        page.close()
    (path,) = ui_server.runs.glob("calibration-arm4-*.json")
    cal = load_calibration(path, load_robot("arm4"))
    assert cal.camera is not None and cal.steps["intrinsics"] == "done"


def test_ten_episodes_run_from_the_page_alone(browser: Any, tmp_path: Path) -> None:
    """Issue 26's run acceptance: ``fkdrl ui --mock --robot arm4`` in a process, 10 episodes
    started by clicking, followed on the page to the end, listed on the Run page and on the
    Recordings page as they are on disk, and the recording complete.

    The mock runs lock-step (``--clock sim``): its servos move only as the loop's clock does,
    so a loaded machine cannot make them lag into a false stall; the camera renders in wall
    time, so the config gives its frames time (observe_timeout, max_frame_age). No wait here
    has a deadline that a slow machine could miss short of a hang."""
    import pytest

    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from ui.conftest import UiServer  # the fixture's server, started here with options

    config = tmp_path / "run.yaml"
    config.write_text("runner:\n  observe_timeout: 30\n  max_frame_age: 30\n", encoding="utf-8")
    server = UiServer(tmp_path / "runs", "--clock", "sim", "--config", str(config))
    page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.set_default_timeout(60_000)
    hang = 1_800_000  # ms: only a hang gets here (10 episodes: 3.5 to 5 min, machine loaded)
    try:
        page.goto(server.url + "/run")
        page.wait_for_function("document.getElementById('state').textContent === 'idle'")
        page.fill("#episodes", "10")
        page.click("#start")
        page.wait_for_function(
            "['finished', 'stopped', 'refused', 'failed'].includes("
            "document.getElementById('state').textContent)", timeout=hang)
        state = page.inner_text("#state")
        page.wait_for_selector("#summary-card:not([hidden])")
        summary = page.inner_text("#summary")
        assert state == "finished", (state, summary, server.log.read_text())
        rows = page.eval_on_selector_all(
            "#episodes-table tbody tr",
            "rows => rows.map(r => [r.dataset.index, r.cells[1].textContent])")

        (folder,) = [p for p in server.runs.iterdir() if p.is_dir()]
        meta = json.loads((folder / "run.json").read_text())
        assert meta["finished"] is True
        assert meta["summary"]["episodes"] == 10 and meta["summary"]["completed"] == 10
        assert meta["summary"]["safe_stops"] == [] and meta["summary"]["refused"] == []
        rec = load_run(folder)
        assert rec.damage == [] and [e.index for e in rec.episodes] == list(range(10))
        for e in rec.episodes:
            assert e.status == "complete" and e.sound and not e.partial and not e.damage, e
            table = e.table()
            assert table.num_rows == e.rows > 0
            frames = [f for f in table.column("video_frame").to_pylist() if f >= 0]
            assert frames and (e.meta.get("video") or {}).get("frames") == max(frames) + 1
            assert (folder / f"episode_{e.index:04d}.video.mkv").is_file()
        # the page listed each episode once, as the recording has it
        on_disk = [str(e.index) for e in rec.episodes]
        assert [i for i, _ in rows] == on_disk
        assert [s for _, s in rows] == [
            "success" if (e.meta.get("summary") or {}).get("success") else e.status
            for e in rec.episodes]
        _shot(page, "run-10.png")

        page.click("text=Recordings")
        page.wait_for_selector(f"#recordings-table tr[data-name='{folder.name}']")
        page.click(f"text={folder.name}")
        page.wait_for_selector("#episode-table tbody tr[data-index='9']")
        listed = page.eval_on_selector_all(
            "#episode-table tbody tr", "rows => rows.map(r => r.cells[2].textContent)")
        assert listed == [str(e.rows) for e in rec.episodes]
        assert page.inner_text("#recording-summary").startswith("arm4, ui: 10 episodes")
    finally:
        page.close()
        assert server.close() == 130


def test_the_run_page_says_the_loops_priority(browser: Any, tmp_path: Path) -> None:
    """``fkdrl ui --loop-priority N``: the page says what the kernel granted (or why not),
    as the recording's run.json does."""
    import pytest

    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    from ui.conftest import UiServer

    config = tmp_path / "run.yaml"
    config.write_text("runner:\n  observe_timeout: 30\n  max_frame_age: 30\n", encoding="utf-8")
    server = UiServer(tmp_path / "runs", "--clock", "sim", "--config", str(config),
                      "--loop-priority", "10")
    page = browser.new_page()
    page.set_default_timeout(600_000)  # only a hang waits this long
    try:
        page.goto(server.url + "/run")
        page.fill("#episodes", "1")
        page.click("#start")
        page.wait_for_function(
            "document.getElementById('loop-notes').textContent.startsWith('the loop runs at')")
        notes = page.inner_text("#loop-notes")
        page.wait_for_function("document.getElementById('state').textContent === 'finished'")
        (folder,) = [p for p in server.runs.iterdir() if p.is_dir()]
        assert json.loads((folder / "run.json").read_text())["loop_priority"] == notes
    finally:
        page.close()
        server.close()
