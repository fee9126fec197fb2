"""A lock-stepped mock's camera on the simulated clock: what a run records does not depend on
how long the renderer takes.

The run is the demo's, shortened: the lock-stepped mock arm, its world's virtual camera through
:func:`hil.sim.camera.virtual_camera_feed` (the camera ``fkdrl demo --clock sim`` uses), the
shipped policy and calibration, the block located in a frame and the tool marker in a frame
after every step. It is run twice, once with the render slowed by a wall-clock sleep (a busy
machine), and the two recordings must be the same tick for tick. Nothing here reads the wall
clock: the slow render only makes the second run take longer.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("pybullet")

from calibration.localize import locate_block
from calibration.marker import ToolObserver
from calibration.store import load_calibration
from hil.bus import open_bus
from hil.camera import LockstepCamera
from hil.mock import MockRobot
from hil.recorder import RunRecorder
from hil.runner import PolicyRunner, RunnerConfig, run_lifecycle
from hil.sim.camera import default_virtual_camera, virtual_camera_feed
from policies.assets import shipped_calibration_for, shipped_policy_for
from policies.episodes import load_run
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.targets import sample_blocks

ARM4 = load_robot("arm4")


def _demo_run(out: Path, render_delay_s: float) -> tuple[dict[str, Any], list[Any]]:
    """Two episodes of the shortened lock-step demo; the recording's ticks and what the run
    saw. ``render_delay_s``: wall seconds added to every render."""
    cal_path = shipped_calibration_for(ARM4.name)
    policy_path = shipped_policy_for(ARM4.name)
    assert cal_path is not None and policy_path is not None
    cal = load_calibration(cal_path, ARM4)
    policy = OnnxPolicy.load(policy_path, ARM4)
    mock = MockRobot(ARM4, "feetech", seed=3, realtime=False)
    vcam = default_virtual_camera(mock.world, lock=mock.world_lock)
    render = vcam.render

    def slow_render() -> np.ndarray:
        time.sleep(render_delay_s)  # a busy machine: the render takes longer, in wall time
        return render()

    vcam.render = slow_render  # type: ignore[method-assign]
    camera = virtual_camera_feed(vcam, mock, max_age=2.0).start()
    assert isinstance(camera, LockstepCamera)
    bus = open_bus(mock.url, "feetech", ARM4)
    rng = np.random.default_rng(5)

    def place(i: int) -> None:
        xy, yaw = sample_blocks(ARM4, rng)
        with mock.world_lock:
            mock.world.place_block(float(xy[0]), float(xy[1]), float(yaw))

    # The demo's settings for the mock (hil.app.session.mock_runner_config): the arm upright
    # while the block is located.
    config = RunnerConfig(max_steps=4, max_frame_age=2.0, observe_timeout=5.0,
                          observe_pose=(0.0, np.pi / 2, 0.0, 0.0))
    recorder = RunRecorder(out, ARM4.n_joints, {"test": True}, video=False)
    runner = PolicyRunner(
        bus, ARM4, policy, config=config, recorder=recorder, camera=camera,
        locator=lambda image: locate_block(image, cal, ARM4),
        observer=ToolObserver(cal.require_marker(), cal.camera, cal.T_base_cam))
    assert runner.tracker is None  # a camera on the simulated clock is read in the loop
    try:
        outcome = run_lifecycle(runner, 2, before_episode=place, skip_refused=True)
        recorder.finish({})
    finally:
        camera.stop()
        bus.close()
        mock.close()
    assert outcome.stop is None and outcome.refusal is None
    seen = [(r.ticks, r.steps, r.status, r.detection, r.extra.get("obs_pose"))
            for r in outcome.results]
    episodes = {e.index: e.table().to_pydict() for e in load_run(out).episodes}
    return episodes, seen


def _text(value: Any) -> str:
    """``value`` as JSON, NaN as ``NaN``: equal texts, equal values (NaN included)."""
    return json.dumps(value, sort_keys=True, default=repr)


def test_a_slow_render_changes_nothing_a_lockstep_run_records(tmp_path: Path) -> None:
    fast, fast_seen = _demo_run(tmp_path / "fast", 0.0)
    slow, slow_seen = _demo_run(tmp_path / "slow", 0.1)
    assert len(fast_seen) == 2 and all(s[3] is not None and s[3]["found"] for s in fast_seen)
    # The marker was seen, so the frames were looked at (not just timed out).
    assert any(s[4] is not None for s in fast_seen)
    assert _text(slow_seen) == _text(fast_seen)
    assert sorted(slow) == sorted(fast)
    for index, rows in fast.items():
        other = slow[index]
        assert sorted(other) == sorted(rows)
        for column, values in rows.items():
            assert _text(other[column]) == _text(values), \
                f"episode {index}, column {column!r} differs"
    # The frames of the observations were taken on the simulated clock, one camera latency
    # before the tick that recorded them.
    ages = [a for rows in fast.values() for a in rows["frame_age"] if a == a]  # not NaN
    assert ages and min(ages) >= 0.0
