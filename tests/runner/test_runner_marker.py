"""The runner and the tool marker: the observed tool recorded beside the FK pose (null when
not seen, never a pose), judged by ``fk`` or ``camera`` on a worn mock arm, ``--judge`` on
the command line and in the run config.

The observer here is a TEST FIXTURE: it reports the simulator's true tool pose (what a perfect
marker would give) or nothing, so these tests are about the runner's bookkeeping and fast; the
marker's accuracy on rendered frames is tested in ``tests/calibration/test_marker.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from hil.bus import open_bus
from hil.camera import CallableSource, ThreadedCamera
from hil.cli import main
from hil.mock import FaultConfig, MockRobot
from hil.recorder import RunRecorder
from hil.run_config import RunConfigError, load_run_config
from hil.runner import EpisodeResult, PolicyRunner, RunnerConfig, RunnerError, summarize
from policies.episodes import load_run
from policies.kinematics import fk, pose_from_transform
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot

ARM4 = load_robot("arm4")
Q_STAR = np.radians([10.0, 70.0, -70.0, -30.0])
WORN_SEED = 1


@dataclass(frozen=True)
class _Obs:
    pose: np.ndarray
    err_px: float = 0.1


def _truth_observer(mock: MockRobot, seen: Callable[[int], bool] = lambda k: True
                    ) -> Callable[..., tuple[_Obs | None, str]]:
    """TEST FIXTURE: the simulator's true tool pose, or no observation when ``seen(call)`` is
    false."""
    calls = [0]

    def observe(image: np.ndarray, expected: np.ndarray | None) -> tuple[_Obs | None, str]:
        assert expected is not None and expected.shape == (4, 4)
        calls[0] += 1
        if not seen(calls[0]):
            return None, "marker not found"
        with mock.world_lock:
            return _Obs(mock.world.tool_pose()), ""

    return observe


def _episode(tmp_path: Path, policy_path: Path, judge: str, target: np.ndarray,
             seen: Callable[[int], bool] = lambda k: True, name: str = "run",
             **config: str) -> tuple[EpisodeResult, Path, dict, np.ndarray]:
    """One episode on a worn mock arm4 (lock-stepped) toward ``target``; returns the result,
    the recording, the summary and the true tool pose at the end."""
    # A worn arm whose pitch servos were also zeroed 20 ticks (1.8 deg) off: a gap between
    # the readings and the tool of a couple of centimetres, far more than the run-to-run spread.
    with MockRobot(ARM4, realtime=False, realism="worn", realism_seed=WORN_SEED,
                   faults=FaultConfig(zero_offset=(0, 20, 20, 20))) as mock:
        policy = OnnxPolicy.load(policy_path, ARM4)
        bus = open_bus(mock.url, "feetech", ARM4)
        camera = ThreadedCamera(CallableSource(lambda: np.zeros((48, 64, 3), np.uint8)),
                                triggered=True, max_age=5.0).start()
        out = tmp_path / name
        rec = RunRecorder(out, ARM4.n_joints, {"judge": judge})
        cfg = RunnerConfig(judge=judge, max_steps=3, health_every=0,  # type: ignore[arg-type]
                           **config)
        runner = PolicyRunner(bus, ARM4, policy, config=cfg, recorder=rec, camera=camera,
                              observer=_truth_observer(mock, seen), clock=mock.clock,
                              sleep=mock.sleep)
        try:
            runner.connect()
            runner.enable()
            result = runner.run_episode(0, target)
            with mock.world_lock:
                true_pose = mock.world.tool_pose()
            summary = summarize([result], runner)
        finally:
            camera.stop()
            bus.close()
        rec.finish(summary)
    return result, out, summary, true_pose


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.runner.conftest import write_constant_policy

    return write_constant_policy(tmp_path_factory.mktemp("p") / "c.onnx", ARM4, Q_STAR)


def _step_ends(out: Path) -> dict[str, list]:
    t = load_run(out).episodes[0].table().to_pydict()
    keep = [i for i, e in enumerate(t["step_end"]) if e]
    return {k: [v[i] for i in keep] for k, v in t.items()} | {"_all": t}  # type: ignore[return-value]


def test_judge_camera_changes_success_and_reward_on_a_worn_arm(tmp_path: Path,
                                                               policy_path: Path) -> None:
    """The constant policy puts the worn arm where it puts it, the same way every time (the
    mock is lock-stepped and seeded). The target is chosen just past the true tool on the line
    from where FK of the readings puts it: 0.3 gaps from the truth, 1.3 from FK. By FK no
    success in 3 steps; by the camera, success at the first step."""
    probe, _, _, true_end = _episode(tmp_path, policy_path, "fk",
                                     pose_from_transform(fk(ARM4, Q_STAR)), name="probe")
    fk_end = pose_from_transform(fk(ARM4, np.array(probe.final_q)))
    gap = float(np.linalg.norm(true_end[:3] - fk_end[:3]))
    assert gap > 0.012, gap
    target = true_end + 0.3 * (true_end - fk_end)
    fk_res, fk_out, fk_sum, _ = _episode(tmp_path, policy_path, "fk", target, name="fk")
    cam_res, cam_out, cam_sum, _ = _episode(tmp_path, policy_path, "camera", target,
                                            name="camera")
    assert not fk_res.success and fk_res.steps == 3
    assert cam_res.success and cam_res.steps == 1
    assert fk_sum["judge"] == "fk" and cam_sum["judge"] == "camera"
    from policies.task import ReachTask

    task = ReachTask(ARM4, OnnxPolicy.load(policy_path, ARM4).task_config)
    for out, judge in ((fk_out, "fk"), (cam_out, "camera")):
        ends = _step_ends(out)
        # Both poses are on every step-end row whichever judges; d is the judge's.
        for pe, po, d in zip(ends["p_e"], ends["p_obs"], ends["d"], strict=True):
            assert po is not None and len(po) == 6
            judged = po if judge == "camera" else pe
            assert d == pytest.approx(float(task.distance(np.array(judged), target)), abs=1e-9)
        assert load_run(out).episodes[0].meta["judge"] == judge
    # Observed pose: the truth at the end (this observer), FK of the readings beside it.
    end = _step_ends(cam_out)
    assert np.allclose(end["p_obs"][-1][:3], true_end[:3], atol=1e-3)
    assert math.isfinite(end["obs_err_px"][-1])
    assert cam_res.extra["obs_pos_error"] < 0.5 * gap < fk_res.pos_error


def test_unseen_marker_is_recorded_as_missing_and_cannot_succeed(tmp_path: Path,
                                                                 policy_path: Path) -> None:
    goal = pose_from_transform(fk(ARM4, Q_STAR))
    res, out, summary, _ = _episode(tmp_path, policy_path, "camera", goal,
                                    seen=lambda k: False)
    assert not res.success and res.steps == 3
    assert res.extra["unobserved_steps"] == 3 and res.extra["observed"] is False
    t = _step_ends(out)["_all"]
    assert all(p is None for p in t["p_obs"])  # null, never a pose
    assert all(math.isnan(e) for e in t["obs_err_px"])
    ends = _step_ends(out)
    # The reward falls back to FK: finite, and from the FK distance.
    assert all(math.isfinite(r) for r in ends["reward"])
    assert summary["observations"]["seen"] == 0 and summary["observations"]["tried"] == 4
    # The observation ticks are recorded holding the arm, with the step's action.
    assert all(a is not None for a in t["action_raw"])


def test_judge_camera_needs_a_camera_and_a_marker(tmp_path: Path, policy_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    with MockRobot(ARM4, realtime=False) as mock:
        bus = open_bus(mock.url, "feetech", ARM4)
        try:
            with pytest.raises(RunnerError, match="judge 'camera' needs a camera"):
                PolicyRunner(bus, ARM4, OnnxPolicy.load(policy_path, ARM4),
                             config=RunnerConfig(judge="camera"))
        finally:
            bus.close()
    goal = ",".join(f"{v:.6f}" for v in pose_from_transform(fk(ARM4, Q_STAR)))
    base = ["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0", "--protocol",
            "feetech", "--policy", str(policy_path), "--out", str(tmp_path / "o"),
            "--target", goal]
    assert main([*base, "--judge", "camera"]) == 2
    assert "--judge camera needs --camera" in capsys.readouterr().err
    assert main([*base, "--judge", "eyes"]) == 2
    assert "invalid choice: 'eyes'" in capsys.readouterr().err


def test_judge_in_the_run_config_file(tmp_path: Path) -> None:
    p = tmp_path / "run.yaml"
    p.write_text("runner:\n  judge: camera\n  observe_timeout: 2\n", encoding="utf-8")
    cfg = load_run_config(p)
    assert cfg.runner.judge == "camera" and cfg.runner.observe_timeout == 2.0
    p.write_text("runner:\n  judge: eyes\n", encoding="utf-8")
    with pytest.raises(RunConfigError) as err:
        load_run_config(p)
    assert "runner.judge: expected one of 'fk', 'camera', got 'eyes'" in str(err.value)


@pytest.mark.parametrize("observe_in", ["thread", "tick"])
def test_the_correction_follows_the_camera_past_what_the_readings_show(
        tmp_path: Path, policy_path: Path, observe_in: str) -> None:
    """The worn arm with servos zeroed off: the readings say the constant command reaches
    its target, the tool is more than a centimetre away. Judged by the camera, the one-shot
    command never succeeds; closing the loop on the observed tool (``correction="dls"``)
    brings the true tool to the target within the three steps, the tool marker located on
    the tracker's thread or in the tick alike."""
    target = pose_from_transform(fk(ARM4, Q_STAR))
    open_res, _, _, open_end = _episode(tmp_path, policy_path, "camera", target,
                                        name=f"open-{observe_in}", observe_in=observe_in)
    res, out, _, true_end = _episode(tmp_path, policy_path, "camera", target,
                                     name=f"closed-{observe_in}", observe_in=observe_in,
                                     correction="dls")
    assert not open_res.success and np.linalg.norm(open_end[:3] - target[:3]) > 0.012
    assert res.success and res.steps <= 3
    assert res.extra["corrected_steps"]["camera"] == res.steps - 1
    assert np.linalg.norm(true_end[:3] - target[:3]) < 0.005
    assert all(po is not None for po in _step_ends(out)["p_obs"])
