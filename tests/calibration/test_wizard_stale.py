"""The wizard's stale rule: a step done again makes stale the done steps measured through it
(and only those); a skipped or declined step keeps a done or stale state, never "skipped"
while its result is in the file; a stale file loads and resumes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.store import STEPS, Calibration, load_calibration, save_calibration
from calibration.wizard import WizardOptions, mark_stale, rests_on, run_wizard
from policies.robot import RobotModel


def _all_done(model: RobotModel, method: str) -> Calibration:
    cal = Calibration.empty(model)
    for step in STEPS:
        cal = cal.with_step(step, "done")
    return cal.with_step("extrinsics", "done", T_base_cam=np.eye(4),
                         extrinsics_report={"method": method})


@pytest.mark.parametrize(("method", "changed", "stale"), [
    ("hand_eye", "servos", ["extrinsics", "marker", "check"]),
    ("table_board", "servos", ["marker"]),  # a board on the table reads no joints
    ("table_board", "intrinsics", ["extrinsics", "marker", "check"]),
    ("hand_eye", "extrinsics", ["marker", "check"]),
    ("table_board", "marker", []),
    ("table_board", "check", []),
], ids=lambda x: x if isinstance(x, str) else "-".join(x) or "none")
def test_a_step_done_again_makes_stale_what_rests_on_it(
        arm4: RobotModel, method: str, changed: str, stale: list[str]) -> None:
    cal, got = mark_stale(_all_done(arm4, method), changed)
    assert got == stale
    assert [s for s in STEPS if cal.steps[s] == "stale"] == stale
    assert all(cal.steps[s] == "done" for s in STEPS if s not in stale)


def test_only_done_steps_turn_stale_and_the_rule_goes_through_steps_not_done(
        arm4: RobotModel) -> None:
    cal = _all_done(arm4, "table_board").with_step("extrinsics", "skipped") \
        .with_step("check", "pending")
    cal, got = mark_stale(cal, "intrinsics")
    assert got == ["marker"]  # through the extrinsics, which are not done
    assert cal.steps == {"servos": "done", "intrinsics": "done", "extrinsics": "skipped",
                         "marker": "stale", "check": "pending"}
    assert rests_on(cal, "check") == ("intrinsics", "extrinsics")


class _Person:
    """A person at the terminal who says no to every step."""

    def __init__(self) -> None:
        self.said: list[str] = []
        self.asked: list[str] = []

    def say(self, text: str) -> None:
        self.said.append(text)

    def confirm(self, question: str) -> bool:
        self.asked.append(question)
        return False


def test_skipped_or_declined_steps_keep_done_and_stale(tmp_path: Path, arm4: RobotModel
                                                       ) -> None:
    out = tmp_path / "cal.json"
    cal, _ = mark_stale(_all_done(arm4, "table_board"), "intrinsics")
    save_calibration(out, cal.with_step("servos", "pending"))
    before = dict(load_calibration(out, arm4).steps)
    assert before == {"servos": "pending", "intrinsics": "done", "extrinsics": "stale",
                      "marker": "stale", "check": "stale"}

    person = _Person()
    got = run_wizard(arm4, out, person, WizardOptions(skip=frozenset(STEPS)))  # type: ignore[arg-type]
    assert got.steps == {**before, "servos": "skipped"}  # the one without a result
    assert load_calibration(out, arm4).steps == got.steps
    assert "[2/5] intrinsics: skipped, left done" in person.said
    assert any(t.startswith("[4/5] marker: skipped, left stale (measured through servos, "
                            "intrinsics, extrinsics") for t in person.said), person.said

    # Resumed: each stale step is offered again like a pending one; declined, still stale.
    person = _Person()
    got = run_wizard(arm4, out, person)  # type: ignore[arg-type]
    assert [q.split(":")[0] for q in person.asked] == ["[1/5] servos", "[3/5] extrinsics",
                                                       "[4/5] marker", "[5/5] check"]
    assert got.steps == {**before, "servos": "skipped"}
