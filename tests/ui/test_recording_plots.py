"""The Recordings page's episode plot over HTTP: an episode that cannot be drawn is answered
422 with the reason (hil.app.plots.PlotError), not a server error."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("fastapi", reason="the ui extra is not installed (pip install 'fkdrl-hil[ui]')")
pytest.importorskip("httpx", reason="FastAPI's TestClient needs httpx (the dev extra has it)")
pytest.importorskip("matplotlib", reason="episode plots need the plot extra")

from fastapi.testclient import TestClient

from hil.app.controller import RunController
from hil.app.session import Rig, RigParts, SessionError
from hil.recorder import RunRecorder
from hil.ui.server import create_app
from policies.episodes import STATUS_STOPPED


class NoRig(Rig):
    name = "nowhere"

    def open(self, seed: int) -> RigParts:
        raise SessionError("no rig in this test")


def test_an_episode_without_ticks_is_answered_422_with_the_reason(tmp_path: Path) -> None:
    run = RunRecorder(tmp_path / "run-a", 4, {"robot": {"name": "arm4", "sha256": "0" * 64}})
    run.episode(0).close(STATUS_STOPPED, cause="stopped before its first tick")
    run.finish({})
    with TestClient(create_app(RunController(NoRig(), tmp_path))) as client:
        got = client.get("/api/recordings/run-a/episodes/0/plot.png")
    assert got.status_code == 422
    assert got.json()["detail"] == "episode 0 not plotted: episode 0 has no ticks to plot"
