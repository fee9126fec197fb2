"""A corrected episode judged by the camera ends on a success only where the camera sees
the tool within ``eps`` less the margin for its own error (``runner.correction_margin``,
:meth:`policies.closed_loop.Correction.judged_success`): a step seen just inside ``eps`` is
corrected once more; at the episode's last step, or with the margin 0, ``eps`` judges.

The observer is the TEST FIXTURE of ``test_runner_marker`` (the simulator's true tool pose),
so the judged distance is the truth and the target can be placed 9 mm from where the
constant policy's command puts the worn arm's tool. Where the camera stops seeing the tool,
the correction follows the readings moved by the offset it saw last
(:class:`policies.closed_loop.CameraOffset`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.camera import CallableSource, ThreadedCamera
from hil.mock import FaultConfig, MockRobot
from hil.recorder import RunRecorder
from hil.runner import EpisodeResult, PolicyRunner, RunnerConfig, RunnerError
from policies.onnx_policy import OnnxPolicy
from tests.runner.test_runner_marker import (
    ARM4,
    WORN_SEED,
    _step_ends,
    _truth_observer,
    policy_path,
)

__all__ = ["policy_path"]  # the module-scoped fixture, shared


def _episode(out: Path, policy_path: Path, target: np.ndarray,
             seen: Callable[[int], bool] = lambda k: True, **config: object
             ) -> tuple[EpisodeResult, np.ndarray]:
    """One camera-judged episode on test_runner_marker's worn arm4 (lock-stepped, seeded)
    toward ``target``, recorded to ``out``; the result and the true tool pose at the end."""
    with MockRobot(ARM4, realtime=False, realism="worn", realism_seed=WORN_SEED,
                   faults=FaultConfig(zero_offset=(0, 20, 20, 20))) as mock:
        bus = open_bus(mock.url, "feetech", ARM4)
        camera = ThreadedCamera(CallableSource(lambda: np.zeros((48, 64, 3), np.uint8)),
                                triggered=True, max_age=5.0).start()
        rec = RunRecorder(out, ARM4.n_joints, {"judge": "camera"})
        cfg = RunnerConfig(judge="camera", health_every=0, **config)  # type: ignore[arg-type]
        runner = PolicyRunner(bus, ARM4, OnnxPolicy.load(policy_path, ARM4), config=cfg,
                              recorder=rec, camera=camera, observer=_truth_observer(mock, seen),
                              clock=mock.clock, sleep=mock.sleep)
        try:
            runner.connect()
            runner.enable()
            result = runner.run_episode(0, target)
            with mock.world_lock:
                true_pose = mock.world.tool_pose()
        finally:
            camera.stop()
            bus.close()
        rec.finish({})
    return result, true_pose


@pytest.fixture(scope="module")
def landing(tmp_path_factory: pytest.TempPathFactory, policy_path: Path) -> np.ndarray:
    """The true tool pose after the constant command's first step on the worn arm."""
    from policies.kinematics import fk, pose_from_transform
    from tests.runner.test_runner_marker import Q_STAR

    _, true_end = _episode(tmp_path_factory.mktemp("landing") / "run", policy_path,
                           pose_from_transform(fk(ARM4, Q_STAR)), max_steps=1)
    return true_end


def test_a_step_seen_just_inside_eps_is_corrected_once_more(
        tmp_path: Path, policy_path: Path, landing: np.ndarray) -> None:
    target = landing.copy()
    target[0] += 0.009  # inside eps (10 mm), not by the margin (2 mm)
    res, _ = _episode(tmp_path / "margin", policy_path, target, max_steps=5,
                             correction="dls")
    ends = _step_ends(tmp_path / "margin")
    assert 0.008 < ends["d"][0] < 0.01 and not ends["success"][0]
    # Corrected on until the camera sees the tool inside eps by the margin, before the
    # last step; only that step is recorded as the success that ended the episode.
    assert res.success and 1 < res.steps < 5 and ends["d"][-1] < 0.008
    assert ends["success"] == [False] * (res.steps - 1) + [True]
    assert res.extra["corrected_steps"]["camera"] == res.steps - 1
    # With the margin 0 the first step ends it, as it does at the episode's last step.
    for name, config in (("zero", {"max_steps": 5, "correction_margin": 0.0}),
                         ("last", {"max_steps": 1})):
        res, _ = _episode(tmp_path / name, policy_path, target, correction="dls", **config)
        assert res.success and res.steps == 1, name


def test_a_margin_that_leaves_nothing_of_eps_is_refused(policy_path: Path) -> None:
    from hil.fields import ConfigFieldError
    from policies.task import ReachTask, TaskConfig

    with pytest.raises(ConfigFieldError, match="correction_margin"):
        RunnerConfig(correction_margin=0.02)
    with MockRobot(ARM4, realtime=False) as mock:
        bus = open_bus(mock.url, "feetech", ARM4)
        try:
            with pytest.raises(RunnerError, match=r"correction_margin=0\.002 leaves nothing of "
                                                  r"the policy's eps=0\.002"):
                PolicyRunner(bus, ARM4, OnnxPolicy.load(policy_path, ARM4),
                             config=RunnerConfig(correction="dls"),
                             task=ReachTask(ARM4, TaskConfig(eps=0.002)))
        finally:
            bus.close()


def test_where_the_marker_is_not_seen_the_last_camera_offset_is_carried(
        tmp_path: Path, policy_path: Path) -> None:
    """The worn arm with servos zeroed off: the readings say the constant command reaches its
    target, the tool is more than a centimetre away. The camera sees the tool at the start
    and after the first step only (``seen``: its first two looks, located in the tick); the
    later corrections follow the readings moved by that offset, and bring the true tool
    to the target though no later step could be judged."""
    from policies.kinematics import fk, pose_from_transform
    from tests.runner.test_runner_marker import Q_STAR

    target = pose_from_transform(fk(ARM4, Q_STAR))
    res, true_end = _episode(tmp_path / "carried", policy_path, target, seen=lambda k: k <= 2,
                             max_steps=4, correction="dls", observe_in="tick")
    assert not res.success and res.steps == 4  # unseen steps cannot be judged a success
    assert res.extra["corrected_steps"] == {"camera": 1, "carried": 2, "fk": 0}
    assert res.distance > 0.01  # the readings' own FK: the offset is not in them
    assert float(np.linalg.norm(true_end[:3] - target[:3])) < 0.005
