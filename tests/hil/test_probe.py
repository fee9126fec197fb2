"""The probe session's poses (:mod:`hil.probe`): safe, spread around the policy's reach, with
small moves between them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hil.probe import DEFAULT_FINE, ProbePolicy
from hil.safety import SafetyConfig, SafetyFilter
from policies.robot import load_robot
from policies.task import ReachTask, TaskConfig


class _FixedPolicy:
    """Commands the same joints whatever it sees; counts its calls."""

    task_config = TaskConfig()
    step = None
    path = "fixed.onnx"
    metadata = None

    def __init__(self, q: np.ndarray) -> None:
        self.q = q
        self.calls = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.calls += 1
        return self.q.copy()


def _session(probe: ProbePolicy, task: ReachTask, episodes: int, steps: int
             ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """Run ``probe`` as the runner would on an arm that arrives where it is told, each episode
    from home; ``(how chosen, from, pose)`` per step."""
    model = task.model
    out = []
    for _ in range(episodes):
        q = model.home_q.copy()
        for _ in range(steps):
            c = probe.act(task.observation(q, task.tool_pose(model.home_q)))
            out.append((probe.last_choice, q, c))
            q = c
    return out


@pytest.mark.parametrize("robot", ["arm4", "arm7"])
def test_probe_poses_are_safe_spread_and_mixed_with_small_moves(robot: str) -> None:
    model = load_robot(robot)
    task = ReachTask(model)
    safety = SafetyFilter(model, SafetyConfig(), dt=0.01)
    base = np.clip(model.home_q + 0.2, safety.lower, safety.upper)
    policy = _FixedPolicy(base)
    spread = math.radians(10.0)
    probe = ProbePolicy(policy, safety, spread=spread, seed=3)
    steps = _session(probe, task, episodes=6, steps=8)

    poses = np.array([c for _, _, c in steps])
    floor = safety.config.table_clearance + probe.margin
    for how, q, c in steps:
        assert safety.is_safe(c)
        assert np.min(safety.collision.table_clearances(c)) >= floor - 1e-9
        assert probe.reachable(q, c)  # the runner's ramp there passes every tick
        if how == "fine":
            assert np.max(np.abs(c - q)) <= DEFAULT_FINE + 1e-12
        elif how == "drawn":  # around the policy's command
            assert np.max(np.abs(c - base)) <= spread + 1e-12
    assert probe.counts["drawn"] >= 6  # every episode's first step at least
    assert probe.counts["fine"] >= 6
    assert probe.counts["held"] == 0
    # Spread: each joint's probed angles vary over a good part of the allowed band.
    assert np.all(poses.std(axis=0) > 0.2 * spread)
    assert policy.calls == probe.counts["drawn"] + probe.counts["policy"] + probe.counts["held"]
    assert probe.describe() == {"spread_deg": pytest.approx(10.0),
                                "fine_deg": pytest.approx(2.0), "margin_m": 0.01, "seed": 3}


def test_probe_is_reproducible_by_seed() -> None:
    model = load_robot("arm4")
    task = ReachTask(model)
    safety = SafetyFilter(model, SafetyConfig(), dt=0.01)
    runs = [[c for _, _, c in _session(ProbePolicy(_FixedPolicy(model.home_q), safety, seed=s),
                                       task, 2, 5)] for s in (1, 1, 2)]
    np.testing.assert_array_equal(runs[0], runs[1])
    assert not np.allclose(runs[0], runs[2])


def test_a_probe_never_leaves_a_safe_pose_for_an_unsafe_one() -> None:
    """Where nothing around the policy's command is reachable (it lies below the table), the
    probe holds the present pose rather than commanding the filter into a refusal."""
    model = load_robot("arm4")
    task = ReachTask(model)
    safety = SafetyFilter(model, SafetyConfig(), dt=0.01)
    below = model.home_q.copy()
    below[1:] = np.clip(np.radians([90.0, 90.0, 90.0]), safety.lower[1:], safety.upper[1:])
    assert not safety.is_safe(below)
    probe = ProbePolicy(_FixedPolicy(below), safety, spread=math.radians(1.0),
                        fine=math.radians(0.5), seed=0)
    q = model.home_q.copy()
    c = probe.act(task.observation(q, task.tool_pose(q)))
    assert probe.last_choice == "held"
    np.testing.assert_array_equal(c, q)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"spread": 0.0}, "probe spread"),
    ({"spread": math.radians(60.0)}, "probe spread"),
    ({"fine": math.radians(20.0)}, "fine moves"),
    ({"margin": -0.01}, "probe margin"),
])
def test_probe_settings_out_of_range_are_refused(kwargs: dict[str, float], message: str) -> None:
    model = load_robot("arm4")
    with pytest.raises(ValueError, match=message):
        ProbePolicy(_FixedPolicy(model.home_q), SafetyFilter(model), **kwargs)
