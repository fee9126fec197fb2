"""Fixtures of the page's tests: a free port, ``fkdrl ui`` in a subprocess (always ended),
and a browser where one can be had (else the browser tests skip, saying why)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = os.environ.get("FKDRL_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get_json(url: str, timeout: float = 5.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


class UiServer:
    """``fkdrl ui`` started in a subprocess on a free port; :meth:`close` ends it with
    SIGINT (the way a person does: the run going stops safely first)."""

    def __init__(self, runs: Path, *extra: str) -> None:
        self.port = free_port()
        self.runs = runs
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = runs.parent / f"ui-{self.port}.log"
        self._log = open(self.log, "w")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil", "ui", "--mock", "--robot", "arm4", "--port",
             str(self.port), "--runs", str(runs), *extra],
            stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 60
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"fkdrl ui exited: {self.log.read_text()}")
            try:
                get_json(self.url + "/api/status", timeout=1.0)
                return
            except (urllib.error.URLError, ConnectionError, TimeoutError) as err:
                if time.monotonic() > deadline:
                    self.close()
                    raise RuntimeError(f"fkdrl ui did not answer: {self.log.read_text()}"
                                       ) from err
                time.sleep(0.2)

    def close(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def ui_server(tmp_path: Path) -> Iterator[UiServer]:
    pytest.importorskip("fastapi", reason="the ui extra is not installed")
    pytest.importorskip("pybullet", reason="the mock needs the sim extra")
    server = UiServer(tmp_path / "runs")
    try:
        yield server
    finally:
        server.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """A headless Chromium (Debian's, driven by playwright's bundled driver), for one test
    module: playwright's event loop is this thread's only while the module runs."""
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (the dev extra has it: pip install playwright)")
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no Chromium at {CHROMIUM}: apt-get install chromium (.ci/run does), or "
                    "set FKDRL_CHROMIUM to a Chromium binary")
    with sync_playwright() as p:
        try:
            b = p.chromium.launch(executable_path=CHROMIUM, headless=True)
        except Error as err:
            pytest.skip(f"Chromium at {CHROMIUM} would not start: {str(err).splitlines()[0]}")
        try:
            yield b
        finally:
            b.close()


WIZARD_STEPS = ("servos", "intrinsics", "extrinsics", "marker", "check")


def start_wizard(page: Any, url: str, run: str, views: int | None = None) -> None:
    """Open the Calibrate page at ``url``, leave only step ``run`` ticked (``views``: the
    views to take) and click Start."""
    page.goto(url + "/calibrate")
    page.wait_for_function("document.getElementById('state').textContent === 'idle'")
    for step in WIZARD_STEPS:
        if step != run:
            page.uncheck(f"input.step[value='{step}']")
    if views is not None:
        page.fill("#views", str(views))
    page.click("#start")


def wait_wizard(client: Any, hang_s: float = 600.0) -> dict[str, Any]:
    """The Calibrate API's status once the wizard no longer runs (``client``: FastAPI's
    TestClient); ``hang_s`` is a deadline against a hang, not a timing assert."""
    deadline = time.monotonic() + hang_s
    while (status := client.get("/api/calibrate/status").json())["state"] == "running":
        assert time.monotonic() < deadline, status
        time.sleep(0.1)
    return status
