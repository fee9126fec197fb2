"""Diagnostics from recordings: a synthetic arm with known servo faults, recorded by the
runner's recorder, is diagnosed with those faults.

The arm (three joints, a 4096-tick encoder read back in whole ticks) has on ``yaw`` a gear play
of :data:`BACKLASH` (the link stays half the play behind its command, on the side it came
from), on ``shoulder`` a sag of :data:`SAG` (it settles that far below every command), on
``elbow`` a :data:`DEADBAND` (a goal within it of the present position does not move the
servo). The camera sees the tool :data:`OBS_OFFSET` from where FK puts it.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.recorder import RunRecorder
from policies.diagnose import (
    DiagnosisError,
    diagnose,
    format_diagnosis,
    require_matplotlib,
)
from policies.episodes import STATUS_COMPLETE, STATUS_STOPPED
from tests.policies.conftest import set_parquet_cell

JOINTS = ("yaw", "shoulder", "elbow")
TPR = 4096
TICK = 2 * math.pi / TPR
BACKLASH = 0.01     # rad, yaw
SAG = 0.02          # rad, shoulder: settles this far below its command
DEADBAND = 0.003    # rad, elbow
OBS_OFFSET = np.array([0.003, 0.0, 0.0])  # m: the camera sees the tool 3 mm off FK in x
OBS_ROT = 0.01      # rad about z (heading): the camera's orientation of the tool off FK
HOME = np.array([0.0, 1.0, -1.0])

# Commanded changes per step (rad). yaw reverses often, once by less than the play (the
# link stays: a reversal, not a deadband), the others by more; the elbow
# alternates a large move (after which the servo sits on its command) with a small probe
# that the deadband holds (<= 3 mrad) or lets through.
YAW = [0.05, 0.03, -0.006, -0.04, 0.05, 0.02, -0.03, -0.05, 0.04, 0.02, -0.02, -0.04]
SHOULDER = [0.1, -0.05, 0.03, 0.04, -0.02, 0.06, -0.03, 0.02, 0.05, -0.04, 0.01, -0.06]
ELBOW = [0.05, 0.001, 0.05, 0.002, 0.05, 0.0028, 0.05, 0.004, 0.05, 0.006, 0.05, 0.0015]


class Arm:
    """The synthetic arm's servo physics, one goal at a time (rad)."""

    def __init__(self) -> None:
        self.link = HOME.copy()     # where each link really is

    def settle(self, goal: np.ndarray) -> None:
        yaw, _, elbow = self.link
        # yaw: a gear with play; the link moves only once the motor side reaches it.
        if goal[0] - yaw > BACKLASH / 2:
            yaw = goal[0] - BACKLASH / 2
        elif yaw - goal[0] > BACKLASH / 2:
            yaw = goal[0] + BACKLASH / 2
        # elbow: a goal within the deadband of the present position does not move it.
        if abs(goal[2] - elbow) > DEADBAND:
            elbow = goal[2]
        self.link = np.array([yaw, goal[1] - SAG, elbow])

    def reading(self) -> tuple[list[int], list[float]]:
        ticks = np.rint(self.link / TICK).astype(int) + 2048
        return ticks.tolist(), ((ticks - 2048) * TICK).tolist()


def fk(q: Sequence[float]) -> list[float]:
    """A stand-in for forward kinematics (m, rad): enough for the tool error to be a pose."""
    return [0.2 + 0.05 * q[1], 0.1 * q[0], 0.05 + 0.02 * q[2], q[0], 0.3, 0.0]


def _row(k: int, step: int, ticks: list[int], q: list[float], command: np.ndarray,
         target: list[float], observe: bool) -> dict[str, Any]:
    p_e = fk(q)
    p_obs = None
    if observe:
        p_obs = [*(np.array(p_e[:3]) + OBS_OFFSET), p_e[3] + OBS_ROT, p_e[4], p_e[5]]
    return {"step": step, "tick": k, "t": 0.01 * k, "t_read": 6e-4, "t_write": 3e-4,
            "ticks": ticks, "q": q, "action_raw": command.tolist(),
            "command": command.tolist(), "filter_flags": 0, "p_e": p_e, "p_g": target,
            "d": 0.05, "p_obs": p_obs, "obs_err_px": 0.4 if observe else math.nan}


def record(d: Path, *, observe: bool = True, stop_after: int | None = None,
           interrupt_after: int | None = None, episodes: int = 2) -> Path:
    """A recording of ``episodes`` episodes of the synthetic arm: the first complete; with
    ``stop_after`` the last is stopped after that many steps, with ``interrupt_after`` it is
    left unfinished (as after a kill) after that many steps."""
    rec = RunRecorder(d, len(JOINTS), {
        "robot": {"name": "arm3", "sha256": "ab" * 32, "joints": list(JOINTS)},
        "policy": {"path": "p.onnx", "sha256": "cd" * 32}, "runner": {"rate_hz": 100.0}},
        clock=lambda: 0.0)
    for e in range(episodes):
        arm = Arm()
        target = [0.18 + 0.02 * e, -0.05 + 0.05 * e, 0.03, 0.0, 0.3, 0.0]
        ep = rec.episode(e, {"target": target, "max_steps": len(YAW)})
        k = 0
        command = HOME.copy()
        for _ in range(2):   # before the first inference: the arm at home
            ep.append(_row(k, 0, *arm.reading(), command, target, observe))
            k += 1
        last = e == episodes - 1
        n_steps = (stop_after if last and stop_after is not None else
                   interrupt_after if last and interrupt_after is not None else len(YAW))
        for s in range(n_steps):
            command = command + np.array([YAW[s], SHOULDER[s], ELBOW[s]])
            start = arm.link.copy()
            arm.settle(command)
            end = arm.link.copy()
            for frac in (0.3, 0.7, 1.0, 1.0):   # moving, then settled at the step end
                arm.link = start + frac * (end - start)
                ep.append(_row(k, s + 1, *arm.reading(), command, target, observe))
                k += 1
            arm.link = end
            ep.end_step(d=0.05, reward=-1.0, success=False)
        if last and interrupt_after is not None:
            ep.flush()
            continue  # left open: the stream stays, as after a kill
        status = STATUS_STOPPED if last and stop_after is not None else STATUS_COMPLETE
        ep.close(status, {"success": False, "steps": n_steps, "target": target},
                 cause="SIGINT received" if status == STATUS_STOPPED else None)
    rec.finish({"episodes": episodes})
    return d


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record(tmp_path_factory.mktemp("diag") / "run")


def test_injected_faults_are_measured(recording: Path) -> None:
    d = diagnose([recording])
    yaw, shoulder, elbow = d.joints
    assert d.joint_names == JOINTS and d.robot == "arm3"
    assert [j.ticks_per_rev for j in d.joints] == [TPR] * 3
    tol = 1.5 * TICK  # the readings are whole encoder ticks
    steps = 2 * len(YAW)
    assert [j.steps for j in d.joints] == [steps] * 3
    # Sag: the shoulder settles SAG below every command, whichever side it came from.
    assert shoulder.error_mean == pytest.approx(-SAG, abs=tol)
    assert shoulder.error_median == pytest.approx(SAG, abs=tol)
    assert shoulder.error_p95 == pytest.approx(SAG, abs=tol)
    assert shoulder.backlash == pytest.approx(0.0, abs=tol)
    assert shoulder.ticks(shoulder.error_mean) == pytest.approx(-SAG / TICK, abs=1.5)
    # Backlash: half the play behind the command on either side.
    assert yaw.steps_from_below > 0 and yaw.steps_from_above > 0
    assert yaw.backlash == pytest.approx(BACKLASH, abs=tol)
    assert yaw.error_from_below == pytest.approx(-BACKLASH / 2, abs=tol)
    assert yaw.error_from_above == pytest.approx(BACKLASH / 2, abs=tol)
    assert yaw.error_median == pytest.approx(BACKLASH / 2, abs=tol)
    # Deadband: probes of 1, 2, 2.8 mrad held, 4 and 6 mrad moved; reversals (yaw) excluded.
    assert elbow.deadband_held_max == pytest.approx(0.0028, abs=1e-9)
    assert elbow.deadband_moved_min == pytest.approx(0.004, abs=1e-9)
    assert elbow.deadband_held_max < DEADBAND < elbow.deadband_moved_min
    assert shoulder.deadband_held_steps == 0 and yaw.deadband_held_steps == 0
    # The camera sees the tool 3 mm off FK in x, 0.01 rad off in heading.
    t = d.tool
    assert (t.observed, t.unobserved) == (steps, 0)
    assert t.pos_median == pytest.approx(0.003, abs=1e-9)
    assert t.pos_mean_offset == pytest.approx((0.003, 0.0, 0.0), abs=1e-9)
    assert t.rot_median == pytest.approx(OBS_ROT, abs=1e-9)
    # Timing and outcomes.
    assert d.timing.achieved_hz == pytest.approx(100.0)
    assert d.timing.requested_hz == 100.0
    assert d.timing.step_median_s == pytest.approx(0.04)
    assert d.timing.phase_median_s == pytest.approx({"read": 6e-4, "write": 3e-4})
    assert [(e.status, e.steps, e.success) for e in d.episodes] == \
        [(STATUS_COMPLETE, len(YAW), False)] * 2
    assert all(e.final_obs_fk == pytest.approx(0.003) for e in d.episodes)
    for e in d.episodes:  # the camera-seen error to the target, from the last step end
        assert e.target is not None and e.final_fk_pos is not None
        assert e.final_obs_target is not None
        assert abs(e.final_obs_target - e.final_fk_pos) <= 0.003 + 1e-9


def test_report_and_json_name_the_faults(recording: Path) -> None:
    d = diagnose([recording])
    text = format_diagnosis(d)
    shoulder = d.joints[1]
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("shoulder"))
    assert shoulder.error_mean is not None
    ticks = shoulder.ticks(shoulder.error_mean)
    mean = f"{math.degrees(shoulder.error_mean):+.3f} deg ({ticks:+.1f})"
    assert mean.startswith("-1.1") and line.endswith(mean)
    assert "4096 ticks/rev" in text
    assert "position |p_obs - p_e|  median 3.0 mm" in text
    out = json.loads(json.dumps(d.to_dict()))  # strict JSON: no NaN
    yaw = out["joints"][0]
    assert yaw["backlash"]["backlash"]["rad"] == pytest.approx(BACKLASH, abs=1.5 * TICK)
    assert yaw["backlash"]["backlash"]["ticks"] == pytest.approx(BACKLASH / TICK, abs=1.5)
    assert out["tool"]["observed"] is True
    assert out["tool"]["position_m"]["median"] == pytest.approx(0.003)


def test_without_any_camera_pose_the_tool_error_is_not_observed(tmp_path: Path) -> None:
    d = diagnose([record(tmp_path / "run", observe=False, episodes=1)])
    t = d.tool
    assert (t.observed, t.unobserved) == (0, len(YAW))
    assert t.pos_median is None and t.pos_mean_offset is None and t.rot_median is None
    assert d.episodes[0].final_obs_fk is None
    assert "camera vs FK tool pose: not observed" in format_diagnosis(d)
    out = d.to_dict()["tool"]
    assert out["observed"] is False and out["position_m"]["median"] is None


def test_partial_episodes_are_diagnosed_as_far_as_they_go(tmp_path: Path) -> None:
    d = diagnose([record(tmp_path / "a", stop_after=5), record(tmp_path / "b",
                                                               interrupt_after=4)])
    assert [(e.status, e.steps) for e in d.episodes] == [
        (STATUS_COMPLETE, len(YAW)), (STATUS_STOPPED, 5),
        (STATUS_COMPLETE, len(YAW)), ("interrupted", 4)]
    assert d.joints[1].steps == 2 * len(YAW) + 9
    assert d.joints[1].error_mean == pytest.approx(-SAG, abs=1.5 * TICK)
    assert d.sources == (str(tmp_path / "a"), str(tmp_path / "b"))


def test_a_damaged_episode_is_named_and_the_rest_diagnosed(tmp_path: Path) -> None:
    run = record(tmp_path / "run")
    bad = run / "episode_0001.parquet"
    bad.write_bytes(bad.read_bytes()[:200])  # the footer is gone
    d = diagnose([run])
    assert d.episodes[0].damage == ()
    assert d.episodes[1].steps == 0 and any("episode_0001.parquet" in x
                                            for x in d.episodes[1].damage)
    assert d.joints[1].steps == len(YAW)
    assert "episode_0001.parquet" in format_diagnosis(d)


def test_recordings_of_different_robots_are_refused_naming_both(tmp_path: Path) -> None:
    a = record(tmp_path / "a", episodes=1)
    b = record(tmp_path / "b", episodes=1)
    meta = json.loads((b / "run.json").read_text())
    meta["robot"]["joints"] = ["j0", "j1", "j2"]
    (b / "run.json").write_text(json.dumps(meta))
    with pytest.raises(DiagnosisError, match=r"'.*/b' records joints \['j0'.*'.*/a'"):
        diagnose([a, b])


def test_missing_matplotlib_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    with pytest.raises(DiagnosisError, match=r"pip install 'fkdrl-hil\[plot\]'"):
        require_matplotlib()


def test_the_library_imports_neither_hil_torch_pybullet_nor_matplotlib() -> None:
    code = ("import sys, policies.diagnose; print(','.join(sorted(m for m in sys.modules if "
            "m.split('.')[0] in ('hil', 'calibration', 'torch', 'pybullet', 'matplotlib'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == ""


def test_an_episode_with_a_non_finite_reading_is_not_diagnosed_nor_a_success(
        tmp_path: Path) -> None:
    run = record(tmp_path / "run")
    first = run / "episode_0000.parquet"
    set_parquet_cell(first, 49, "success", True)  # its last step end says it reached the target ...
    assert diagnose([run]).episodes[0].success is True
    set_parquet_cell(first, 10, "q", [0.0, math.nan, -1.0])  # ... and a reading is NaN
    d = diagnose([run])
    ep = d.episodes[0]
    assert ep.success is None and ep.steps == 0
    assert ep.damage == (f"{str(first)!r}: row 10 (step 3, tick 10) holds a non-finite "
                         "reading: q [0, nan, -1]; a recorded reading must be finite; "
                         "not diagnosed",)
    assert d.to_dict()["episodes"][0]["success"] is None
    # the other episode is diagnosed on its own
    assert d.episodes[1].damage == () and [j.steps for j in d.joints] == [len(YAW)] * 3
    assert "row 10 (step 3, tick 10)" in format_diagnosis(d)


def test_nothing_diagnosable_is_one_error(tmp_path: Path) -> None:
    run = record(tmp_path / "run")
    set_parquet_cell(run / "episode_0000.parquet", 3, "command", [math.inf, 1.0, -1.0])
    (run / "episode_0001.parquet").unlink()
    with pytest.raises(DiagnosisError, match=r"^nothing to diagnose in .*: no episode can be "
                       r"diagnosed \(.*episode_0000\.parquet': row 3 .* not diagnosed; and 1 "
                       r"more episodes\)$"):
        diagnose([run])
