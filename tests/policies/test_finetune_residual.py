"""The residual head on the actor (policies/residual.py): fitted to what recorded episodes
missed it corrects a built arm's steady miss, and it travels in the exported ONNX graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.closed_loop import Correction
from policies.episodes import STATUS_COMPLETE, Tick
from policies.residual import (
    RESIDUAL_FORMAT,
    Residual,
    ResidualError,
    fit_residual,
    residual_samples,
)
from policies.robot import load_robot
from policies.task import ReachTask

# A built arm whose joints settle short by SAG and whose zero offsets are ZERO: the tool is
# at FK(command - SAG + ZERO), which the camera sees and the readings (command - SAG) do not.
SAG = np.radians([0.0, 0.8, -0.6, 0.4])
ZERO = np.radians([0.7, -0.5, 0.9, 0.3])


@pytest.fixture(scope="module")
def task() -> ReachTask:
    return ReachTask(load_robot("arm4"))


def _goals(task: ReachTask, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Goals the nominal arm reaches exactly at joints ``q`` (the 'actor''s answer)."""
    rng = np.random.default_rng(seed)
    q = task.model.home_q + rng.uniform(-0.35, 0.35, size=(count, task.n))
    q = np.clip(q, task.lower, task.upper)
    return task.tool_pose(q), q


def _record(task: ReachTask, d: Path, goals: np.ndarray, commands: np.ndarray, *,
            steps: int = 3, camera: bool = True) -> Path:
    """A recording of one-shot episodes on the built arm: each repeats its command."""
    from hil.recorder import RunRecorder

    rec = RunRecorder(d, task.n, {"robot": {"name": task.model.name,
                                            "sha256": task.model.sha256,
                                            "joints": list(task.model.joint_names)}},
                      clock=lambda: 0.0, video=False)
    home = task.model.home_q
    for e, (g, c) in enumerate(zip(goals, commands, strict=True)):
        w = rec.episode(e, {"target": list(g)})
        q_meas = c - SAG
        seen = task.tool_pose(q_meas + ZERO) if camera else None
        rows = [(0, home, None, False)] + [(k, q_meas, seen, True) for k in range(1, steps + 1)]
        for i, (step, q, p_obs, end) in enumerate(rows):
            w.append(Tick(episode=e, step=step, tick=i, t=0.01 * i, ticks=[0] * task.n,
                          q=list(q), action_raw=list(c), command=list(c), filter_flags=0,
                          p_e=list(task.tool_pose(q)), p_g=list(g), d=0.01,
                          reward=-0.01 if end else np.nan, step_end=end,
                          p_obs=None if p_obs is None else list(p_obs)))
        w.close(STATUS_COMPLETE, {"success": False, "steps": steps})
    rec.finish({})
    return d


def _nominal(task: ReachTask, q_of: dict[bytes, np.ndarray]):  # type: ignore[no-untyped-def]
    """An 'actor' that answers each recorded goal with the nominal arm's joints."""
    def actor(obs: np.ndarray) -> np.ndarray:
        return np.asarray([q_of[np.round(o[task.n + 6:], 9).tobytes()] for o in obs])
    return actor


def test_the_head_learns_the_built_arm_miss_from_camera_judged_episodes(
        task: ReachTask, tmp_path: Path) -> None:
    goals, q = _goals(task, 10, seed=1)
    rec = _record(task, tmp_path / "rec", goals, q)
    samples = residual_samples(task, [rec], "camera", Correction())
    assert len(samples) == 10 and samples.steps == 30
    q_of = {np.round(g, 9).tobytes(): qq for g, qq in zip(goals, q, strict=True)}
    head = fit_residual(task, _nominal(task, q_of), samples)
    # On fresh goals: the nominal answer plus the head lands the built arm's tool on them.
    fresh, q_fresh = _goals(task, 50, seed=2)
    before = np.linalg.norm(task.tool_pose(q_fresh - SAG + ZERO)[:, :3] - fresh[:, :3], axis=-1)
    after = np.linalg.norm(task.tool_pose(q_fresh + head(fresh) - SAG + ZERO)[:, :3]
                           - fresh[:, :3], axis=-1)
    assert np.median(before) > 3e-3           # the miss is millimetres
    assert np.median(after) < 0.1 * np.median(before), (np.median(before), np.median(after))
    assert head.fit["episodes"] == 10
    assert max(head.fit["left_rms_deg"]) < 0.1 * max(head.fit["target_rms_deg"])


def test_judged_by_the_readings_the_head_corrects_the_sag_only(
        task: ReachTask, tmp_path: Path) -> None:
    goals, q = _goals(task, 10, seed=3)
    rec = _record(task, tmp_path / "rec", goals, q, camera=False)
    with pytest.raises(ResidualError, match="camera never saw"):
        residual_samples(task, [rec], "camera")
    samples = residual_samples(task, [rec], "fk")
    q_of = {np.round(g, 9).tobytes(): qq for g, qq in zip(goals, q, strict=True)}
    head = fit_residual(task, _nominal(task, q_of), samples)
    np.testing.assert_allclose(head(goals), np.broadcast_to(SAG, goals[:, :4].shape),
                               atol=np.radians(0.05))


def test_few_episodes_give_a_near_constant_head_and_it_is_bounded(
        task: ReachTask, tmp_path: Path) -> None:
    goals, q = _goals(task, 2, seed=4)
    samples = residual_samples(task, [_record(task, tmp_path / "rec", goals, q)], "camera")
    q_of = {np.round(g, 9).tobytes(): qq for g, qq in zip(goals, q, strict=True)}
    head = fit_residual(task, _nominal(task, q_of), samples)
    w = np.asarray(head.weights)
    assert np.abs(w[:, 1:]).max() < np.abs(w[:, 0]).max()  # the prior holds the slopes
    far = np.array([[5.0, 5.0, 5.0, 0.0, 0.0, 0.0]])
    assert np.abs(head(far)).max() <= head.bound


@pytest.mark.parametrize("heads", [1, 3])
def test_the_head_is_in_the_exported_graph_and_the_parity_check_holds(
        task: ReachTask, tmp_path: Path, heads: int) -> None:
    from policies.algos.networks import Actor, PolicyGraph
    from policies.export import export_policy
    from policies.onnx_policy import OnnxPolicy
    from policies.residual_torch import ResidualActor
    from policies.task import StepSemantics

    torch.manual_seed(0)
    actor = Actor(task, (32, 32), heads=heads).eval()
    head = Residual(((0.02, 0.01, -0.01, 0.0), (-0.03, 0.0, 0.02, 0.0),
                     (0.01, 0.0, 0.0, 0.01), (0.0, 0.005, 0.0, 0.0)),
                    (0.17, 0.0, 0.05), 0.12, 0.1, {})
    info = export_policy(ResidualActor(actor, head, task).eval(), task, tmp_path / "p.onnx",
                         algorithm="fkg-td3", run_id="t", env="fk", step=StepSemantics(),
                         versions={}, parity_samples=500)
    assert info["parity_max_abs_diff"] < 1e-5
    goals, q = _goals(task, 20, seed=5)
    obs = task.observation(q, goals)
    got = OnnxPolicy.load(tmp_path / "p.onnx", task.model).act_batch(obs)
    with torch.no_grad():
        base = PolicyGraph(actor, task)(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    want = np.clip(base + head(goals), task.lower, task.upper)
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_a_residual_file_round_trips_and_a_bad_one_is_refused(
        task: ReachTask, tmp_path: Path) -> None:
    head = Residual(((0.01, 0.0, 0.0, 0.0),) * 4, (0.17, 0.0, 0.05), 0.12, 0.1, {"episodes": 3})
    head.save(tmp_path / "residual.json")
    assert Residual.load(tmp_path / "residual.json", 4) == head
    with pytest.raises(ResidualError, match="for 4 joints; the robot has 7"):
        Residual.load(tmp_path / "residual.json", 7)
    (tmp_path / "bad.json").write_text('{"format": "x"}')
    with pytest.raises(ResidualError, match=RESIDUAL_FORMAT):
        Residual.load(tmp_path / "bad.json")
