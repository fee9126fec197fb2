"""The camera as a sensor: with a camera in its own thread, the runner's tracker locates the block
and the tool in every frame beside the loop, the episode's target is the tracker's block on a
frame captured after it was asked for, and the newest result is there with its age.

The locator and the observer here are TEST FIXTURES that name the frame they were given and the
thread they ran on; localization itself is tested in tests/calibration/."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.bus import open_bus
from hil.camera import CallableSource, ThreadedCamera
from hil.mock import MockRobot
from hil.runner import PolicyRunner, RunnerConfig, RunnerError
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
BLOCK = np.array([0.17, 0.05])
GOAL = target_pose_for_block(ARM4, BLOCK, 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)


@dataclass(frozen=True)
class _Detection:
    seq: int
    found: bool = True
    xy: np.ndarray = field(default_factory=lambda: BLOCK.copy())
    yaw: float = 0.0
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"found": self.found, "xy": self.xy.tolist(), "yaw": self.yaw, "seq": self.seq}


@dataclass(frozen=True)
class _Seen:
    pose: np.ndarray
    err_px: float = 0.2


@pytest.fixture
def mock() -> Iterator[MockRobot]:
    with MockRobot(ARM4, "feetech", realtime=False) as robot:
        yield robot


@pytest.fixture
def policy(constant_policy: Callable[..., Path]) -> OnnxPolicy:
    return OnnxPolicy.load(constant_policy(ARM4, Q_STAR), ARM4)


def test_the_block_and_the_tool_are_located_beside_the_loop(mock: MockRobot,
                                                            policy: OnnxPolicy) -> None:
    shots = {"n": 0}

    def capture() -> np.ndarray:
        shots["n"] += 1
        return np.full((4, 4, 3), shots["n"] % 256, np.uint8)  # the frame's number in it

    threads: set[str] = set()

    def locate(image: np.ndarray) -> _Detection:
        threads.add(threading.current_thread().name)
        return _Detection(int(image[0, 0, 0]))

    def observe(image: np.ndarray, expected: Any) -> tuple[_Seen | None, str]:
        threads.add(threading.current_thread().name)
        return _Seen(np.asarray(GOAL, dtype=np.float64)), ""

    camera = ThreadedCamera(CallableSource(capture), fps=50.0, max_age=5.0).start()
    bus = open_bus(mock.url, "feetech", ARM4)
    runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(max_steps=2), camera=camera,
                          locator=locate, observer=observe)
    try:
        assert runner.tracker is not None and runner.tracker.locator is locate
        none, age = runner.newest_observation()
        assert none is None and math.isnan(age)  # nothing seen yet
        runner.connect()
        runner.enable()
        p_g, info, frame = runner.locate_target()
        # The detection is the tracker's, of the frame the runner was handed, and was made on
        # the tracker's thread: the control thread never located anything.
        assert info["seq"] == frame.seq % 256 and info["frame_seq"] == frame.seq
        assert info["locate_s"] >= 0.0 and info["frame_age"] >= 0.0
        assert "locate" not in runner.phases.last
        assert threads == {"tool tracker"}
        np.testing.assert_allclose(p_g, GOAL, atol=1e-9)
        result = runner.run_episode(0, p_g, info)
        assert result.success
        assert result.extra["observed"] and result.extra["obs_age_s"] >= 0.0
        tracked, age = runner.newest_observation()
        assert tracked is not None and tracked.detection is not None
        assert tracked.observation is not None and age >= 0.0
        assert tracked.seconds >= 0.0
    finally:
        runner.close()
        camera.stop()
        bus.close()


def test_a_locator_failure_reaches_the_control_thread(mock: MockRobot,
                                                      policy: OnnxPolicy) -> None:
    def broken(image: np.ndarray) -> _Detection:
        raise ValueError("corrupt frame")

    camera = ThreadedCamera(CallableSource(lambda: np.zeros((4, 4, 3), np.uint8)),
                            fps=50.0).start()
    bus = open_bus(mock.url, "feetech", ARM4)
    runner = PolicyRunner(bus, ARM4, policy, camera=camera, locator=broken)
    try:
        runner.connect()
        runner.enable()
        with pytest.raises(RunnerError, match="locator failed: ValueError: corrupt frame"):
            runner.locate_target(timeout=30.0)
    finally:
        runner.close()
        camera.stop()
        bus.close()
