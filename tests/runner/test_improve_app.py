"""The improve as an object (hil.app.improve.Improve): its phases as events, a stop that ends
it before the next phase with what was done noted, and a session stopped by a signal ending it
as that signal. Sessions are stand-ins (no arm, no fine-tune): fast."""

from __future__ import annotations

import json
import signal
from pathlib import Path
from typing import Any

import pytest

from hil.app.improve import SAFE_STOP, Improve, ImproveInterrupted, ImprovePlan
from policies.onnx_policy import shipped_policy_path
from policies.robot import load_robot

ARM4 = load_robot("arm4")


def _plan(out: Path, **kw: Any) -> ImprovePlan:
    return ImprovePlan(robot=ARM4, policy=shipped_policy_path("arm4"), out=out, rounds=2,
                       episodes_per_round=3, **kw)


def _improve(out: Path, session: Any, **kw: Any) -> Improve:
    improve = Improve(_plan(out, **kw), session=session)
    improve.found = out.parent / "a-run"  # the parent run: not read before a learning phase
    return improve


def test_a_stop_during_a_session_ends_the_improve_before_it_learns(tmp_path: Path) -> None:
    calls: list[tuple[str, int, bool]] = []

    def session(robot: str, policy: Path, out: Path, seed: int,
                probe: bool) -> tuple[dict[str, Any], int]:
        calls.append((robot, seed, probe))
        improve.stop("stopped by the test")  # as a face's Stop during the session
        return {"episodes": 3, "success_rate": 1 / 3, "mean_steps": 2.0,
                "final_pos_error_fk_m": {"median": 0.004}}, 0

    improve = _improve(tmp_path / "imp", session, seed=2)
    assert improve.run() == SAFE_STOP
    assert improve.ended == "stopped"
    assert calls == [("arm4", 2000, False)]  # round 0's seed: seed * 1000 + 0
    state = json.loads((tmp_path / "imp" / "improve.json").read_text())
    r0 = state["rounds"][0]
    assert r0["session"]["episodes"] == 3 and r0["session"]["fk_pos_median_mm"] == 4.0
    assert r0["learned"] is None  # the learning never started
    phases = [(e.data["round"], e.data["phase"], e.data["state"])
              for e in improve.events.since(0)[0] if e.kind == "phase"]
    assert phases == [(0, "session", "started"), (0, "session", "done")]
    status = improve.status()
    assert status["stop_requested"] and status["ended"] == "stopped"
    assert status["phase"] == {"round": 0, "phase": "session", "state": "done",
                               "figures": r0["session"]}
    notes = [e.data["text"] for e in improve.events.since(0)[0] if e.kind == "note"]
    assert notes and notes[0].startswith("round 0: 3 episodes with ")


def test_a_session_ended_in_a_safe_stop_ends_the_improve_and_says_how_to_go_on(
        tmp_path: Path) -> None:
    def session(*a: Any) -> tuple[dict[str, Any], int]:
        return {"episodes": 1, "safe_stops": [{"cause": "tracking stall"}]}, SAFE_STOP

    improve = _improve(tmp_path / "imp", session)
    assert improve.run() == SAFE_STOP
    assert improve.ended is not None and "--go-on-after-stop" in improve.ended
    state = json.loads((tmp_path / "imp" / "improve.json").read_text())
    assert state["rounds"][0]["session"] is None  # run again by the same command


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_a_session_stopped_by_a_signal_raises_that_signal(tmp_path: Path,
                                                           sig: signal.Signals) -> None:
    def session(*a: Any) -> tuple[dict[str, Any], int]:
        return {"episodes": 1, "safe_stops": [{"cause": f"{sig.name} received"}]}, SAFE_STOP

    improve = _improve(tmp_path / "imp", session, go_on_after_stop=True)
    with pytest.raises(ImproveInterrupted) as info:
        improve.run()
    assert info.value.signum == sig
