"""The tracking monitor: a joint that stays off its commands is a safe stop naming it; normal
episodes of the shipped policy never come near the limit.

Lock-step mocks with the ``stall`` servo fault (the servo stops following its goal); the
duration is measured on the runner's clock, which is the mock's simulated one. Policies are
the constant-output TEST FIXTURE of ``conftest.py``, except in the shipped-policy test.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.cli import EXIT_SAFE_STOP, main
from hil.mock import FaultConfig, MockRobot
from hil.recorder import RunRecorder
from hil.runner import PolicyRunner, RunnerConfig, run_session
from policies.episodes import STATUS_STOPPED, load_run
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot
from policies.targets import sample_blocks, target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)  # base_yaw turns 0.29 rad from home
BASE_ID = ARM4.servos[0].id
CAUSE = re.compile(r"joint '(\w+)' is ([\d.]+) rad \(([\d.]+) deg\) from its command and has "
                   r"been more than ([\d.]+) rad off for ([\d.]+) s")


def _stalled_runner(policy: Path, out: Path | None, **cfg: object
                    ) -> tuple[MockRobot, PolicyRunner]:
    mock = MockRobot(ARM4, "feetech", realtime=False, faults=FaultConfig(stall=(BASE_ID,)))
    bus = open_bus(mock.url, "feetech", ARM4)
    rec = RunRecorder(out, ARM4.n_joints, {}) if out else None
    runner = PolicyRunner(bus, ARM4, OnnxPolicy.load(policy, ARM4),
                          config=RunnerConfig(**cfg),  # type: ignore[arg-type]
                          recorder=rec, clock=mock.clock, sleep=mock.sleep)
    return mock, runner


@pytest.mark.parametrize(("error", "timeout"), [(0.1, 0.5), (0.05, 0.2)],
                         ids=["defaults", "tighter"])
def test_stalled_joint_is_a_safe_stop_naming_it(
        error: float, timeout: float, tmp_path: Path,
        constant_policy: Callable[..., Path]) -> None:
    mock, runner = _stalled_runner(constant_policy(ARM4, Q_STAR), tmp_path / "run",
                                   tracking_error_rad=error, tracking_timeout_s=timeout)
    try:
        runner.connect()
        runner.enable()
        out = run_session(runner, 1, target=GOAL)
    finally:
        mock.close()
    assert out.stop is not None, "a stalled base went unnoticed"
    match = CAUSE.search(out.stop.cause)
    assert match, out.stop.cause
    joint, err, _, limit, duration = match.groups()
    assert joint == "base_yaw"
    assert float(err) > error and float(limit) == pytest.approx(error)
    # Measured on the runner's clock: at the first tick past the timeout.
    assert timeout <= float(duration) <= timeout + 2 * runner.dt
    assert out.stop.action == "holding the measured pose"
    assert runner.faults["tracking"] == 1
    run = load_run(tmp_path / "run")
    (episode,) = run.episodes
    assert episode.status == STATUS_STOPPED and "base_yaw" in episode.meta["cause"]


def test_monitor_off_lets_a_stall_pass(constant_policy: Callable[..., Path]) -> None:
    # What the runner did before the monitor: the stalled episode just runs out its steps.
    mock, runner = _stalled_runner(constant_policy(ARM4, Q_STAR), None,
                                   tracking_error_rad=None, max_steps=2)
    try:
        runner.connect()
        runner.enable()
        out = run_session(runner, 1, target=GOAL, return_home=False)
    finally:
        mock.close()
    assert out.stop is None and out.results[0].status == "timeout"
    assert runner.tracking_error_peak[0] == 0.0  # off: not even measured


def test_fkdrl_run_stops_on_a_stalled_servo(tmp_path: Path,
                                             constant_policy: Callable[..., Path],
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    rc = main(["run", "--robot", "arm4", "--port", f"simservo://arm4?realtime=0&stall={BASE_ID}",
               "--protocol", "feetech", "--policy", str(constant_policy(ARM4, Q_STAR)),
               "--out", str(out), "--target", ",".join(f"{v:.6f}" for v in GOAL),
               "--episodes", "2"])
    assert rc == EXIT_SAFE_STOP
    assert "SAFE STOP      joint 'base_yaw'" in capsys.readouterr().out
    meta = json.loads((out / "run.json").read_text())
    (stop,) = meta["summary"]["safe_stops"]
    assert CAUSE.search(stop["cause"])
    assert [e["status"] for e in meta["episodes"]] == [STATUS_STOPPED]


@pytest.mark.skipif(not shipped_policy_path("arm4").is_file(), reason="no shipped arm4 policy")
def test_shipped_policy_episodes_stay_far_from_the_limit() -> None:
    mock = MockRobot(ARM4, "feetech", realtime=False)
    try:
        bus = open_bus(mock.url, "feetech", ARM4)
        runner = PolicyRunner(bus, ARM4, OnnxPolicy.load(shipped_policy_path("arm4"), ARM4),
                              config=RunnerConfig(observe_pose=(0.0, np.pi / 2, 0.0, 0.0)),
                              clock=mock.clock, sleep=mock.sleep)
        runner.connect()
        runner.enable()
        rng = np.random.default_rng(0)
        results = []
        for i in range(6):
            xy, yaw = sample_blocks(ARM4, rng)
            runner.move_to(runner.config.observe_pose)  # the demo's moves between episodes
            runner.go_home()
            results.append(runner.run_episode(i, target_pose_for_block(ARM4, xy, yaw)))
            runner.go_home()
    finally:
        mock.close()
    assert not runner.stops
    assert all(r.success for r in results)
    assert np.max(runner.tracking_error_peak) < 0.25 * runner.config.tracking_error_rad  # type: ignore[operator]
