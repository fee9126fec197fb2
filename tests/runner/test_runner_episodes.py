"""Recordings made by the runner on the lock-step mock, read back through
:mod:`policies.episodes`: MDP transitions, each step on disk before the next inference, and an
episode stopped before its first tick.

Policies are the constant-output TEST FIXTURE of ``conftest.py``, wrapped to note what the
runner gave them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from hil.bus import open_bus
from hil.cli import main
from hil.mock import MockRobot
from hil.recorder import RunRecorder
from hil.runner import PolicyRunner, RunnerConfig, run_session
from policies.episodes import (
    STATUS_COMPLETE,
    STATUS_STOPPED,
    episode_transitions,
    load_run,
    load_transitions,
    partial_file_name,
    read_episode,
)
from policies.ik import solve_ik
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.targets import target_pose_for_block
from policies.task import ReachTask, StepSemantics

ARM4 = load_robot("arm4")
TASK = ReachTask(ARM4)
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
# Never reaches GOAL: an episode runs to its step limit.
Q_OTHER = solve_ik(ARM4, target_pose_for_block(ARM4, np.array([0.14, -0.08]), 0.0), ARM4.home_q)


class NotingPolicy:
    """Passes ``act`` to ``inner`` and notes every observation and output; ``on_act`` runs
    at each inference (when the previous step is over)."""

    def __init__(self, inner: OnnxPolicy, on_act: Callable[[], None] | None = None) -> None:
        self.inner = inner
        self.path = inner.path
        self.task_config = inner.task_config
        self.on_act = on_act
        self.seen: list[npt.NDArray[np.float64]] = []
        self.out: list[npt.NDArray[np.float64]] = []

    @property
    def step(self) -> StepSemantics:
        return self.inner.step

    def act(self, obs: npt.ArrayLike) -> Any:
        if self.on_act is not None:
            self.on_act()
        self.seen.append(np.array(obs, dtype=np.float64))
        a = self.inner.act(obs)
        self.out.append(np.asarray(a, dtype=np.float64))
        return a


@pytest.fixture
def mock() -> Iterator[MockRobot]:
    robot = MockRobot(ARM4, "feetech", realtime=False)
    yield robot
    robot.close()


@pytest.fixture
def policies(constant_policy: Callable[..., Path]) -> dict[str, OnnxPolicy]:
    return {"star": OnnxPolicy.load(constant_policy(ARM4, Q_STAR, name="star.onnx"), ARM4),
            "other": OnnxPolicy.load(constant_policy(ARM4, Q_OTHER, name="other.onnx"), ARM4)}


def _runner(mock: MockRobot, policy: Any, out: Path, **cfg: Any) -> PolicyRunner:
    bus = open_bus(mock.url, "feetech", ARM4)
    rec = RunRecorder(out, ARM4.n_joints, {"robot": {"name": "arm4"}})
    runner = PolicyRunner(bus, ARM4, policy, config=RunnerConfig(**cfg), recorder=rec,
                          clock=mock.clock, sleep=mock.sleep)
    runner.connect()
    runner.enable()
    return runner


def test_transitions_are_what_the_policy_saw_and_did(mock: MockRobot, tmp_path: Path,
                                                     policies: dict[str, OnnxPolicy]) -> None:
    noting = NotingPolicy(policies["other"])
    out = tmp_path / "run"
    runner = _runner(mock, noting, out, max_steps=3)

    def pick(i: int) -> None:  # episode 0 runs to the step limit, episode 1 succeeds
        noting.inner = policies["other" if i == 0 else "star"]

    session = run_session(runner, 2, target=GOAL, before_episode=pick)
    assert [r.steps for r in session.results] == [3, 1]
    assert [r.success for r in session.results] == [False, True]

    tr = load_transitions(out)
    n = ARM4.n_joints
    assert len(tr) == len(noting.seen) == 4
    assert tr.obs.shape == tr.next_obs.shape == (4, n + 12) and tr.action.shape == (4, n)
    np.testing.assert_array_equal(tr.episode, [0, 0, 0, 1])
    np.testing.assert_array_equal(tr.step, [1, 2, 3, 1])
    # s and a exactly as the runner gave them to the policy and took them back.
    np.testing.assert_array_equal(tr.obs, np.array(noting.seen))
    np.testing.assert_array_equal(tr.action, np.array(noting.out))
    # s' of a step is the observation of the next one; the last one ends at the final reading.
    np.testing.assert_array_equal(tr.next_obs[:2], tr.obs[1:3])
    for k, result in ((2, session.results[0]), (3, session.results[1])):
        np.testing.assert_array_equal(tr.next_obs[k, :n], result.final_q)
    # The observation layout is the task's, and the reward is the task's of (s, s').
    np.testing.assert_array_equal(tr.obs, TASK.observation(tr.obs[:, :n], GOAL))
    _, pe, pg = TASK.split_observation(tr.obs)
    _, pe2, pg2 = TASK.split_observation(tr.next_obs)
    np.testing.assert_allclose(tr.reward, TASK.reward(TASK.distance(pe2, pg2),
                                                      TASK.distance(pe, pg)), rtol=0, atol=1e-12)
    assert tr.reward[3] > TASK.config.eta - 1  # the success bonus
    np.testing.assert_array_equal(tr.terminated, [False, False, False, True])
    np.testing.assert_array_equal(tr.truncated, [False, False, True, False])
    np.testing.assert_array_equal(tr.done, [False, False, True, True])
    # One episode on its own gives the same as the whole run.
    ep0 = load_run(out).episodes[0]
    one = episode_transitions(ep0.table(), ep0.status)
    np.testing.assert_array_equal(one.obs, tr.obs[:3])


def test_a_stopped_episode_gives_its_steps_none_of_them_final(
        mock: MockRobot, tmp_path: Path, policies: dict[str, OnnxPolicy]) -> None:
    noting = NotingPolicy(policies["other"])
    runner = _runner(mock, noting, tmp_path / "run", max_steps=5)
    noting.on_act = lambda: runner.stop.request("SIGINT received") if len(noting.seen) == 2 \
        else None
    session = run_session(runner, 1, target=GOAL)
    assert session.stop is not None
    (ep,) = load_run(tmp_path / "run").episodes
    assert ep.status == STATUS_STOPPED
    tr = episode_transitions(ep.table(), ep.status)
    # Two steps ended before the stop (taken at the first tick of step 3).
    np.testing.assert_array_equal(tr.step, [1, 2])
    assert not tr.done.any()


def test_each_step_is_on_disk_before_the_next_inference(mock: MockRobot, tmp_path: Path,
                                                        policies: dict[str, OnnxPolicy]) -> None:
    out = tmp_path / "run"
    on_disk: list[tuple[int, bool, int]] = []  # (rows, last row ends a step, its step)

    def look() -> None:
        table, _ = read_episode(out / partial_file_name(0))
        last = table.slice(table.num_rows - 1).to_pylist()[0] if table.num_rows else None
        on_disk.append((table.num_rows, bool(last and last["step_end"]),
                        last["step"] if last else -1))

    noting = NotingPolicy(policies["other"], on_act=look)
    runner = _runner(mock, noting, out, max_steps=4)
    result = runner.run_episode(0, GOAL)
    assert result.steps == 4 and len(on_disk) == 4
    cols = load_run(out).episodes[0].table().to_pydict()
    for k, (rows, ends_step, step) in enumerate(on_disk[1:], start=2):
        # Before step k's inference, every row up to the end of step k - 1 is on disk.
        assert ends_step and step == k - 1
        assert rows == sum(1 for s in cols["step"] if s < k)


def test_stop_before_the_first_tick_leaves_a_stopped_episode_with_its_header(
        mock: MockRobot, tmp_path: Path, policies: dict[str, OnnxPolicy],
        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    runner = _runner(mock, policies["star"], out)

    def stop_at_second(i: int) -> None:  # as a SIGINT landing just before episode 1 opens
        if i == 1:
            runner.stop.request("SIGINT received")

    session = run_session(runner, 3, target=GOAL, before_episode=stop_at_second)
    assert session.stop is not None and session.stop.cause == "SIGINT received"
    assert [r.status for r in session.results] == ["success", "stopped"]
    assert session.results[1].ticks == 0 and session.results[1].steps == 0
    runner.recorder.finish({})  # type: ignore[union-attr]
    run = load_run(out)
    assert [(e.status, e.rows > 0) for e in run.episodes] == \
        [(STATUS_COMPLETE, True), (STATUS_STOPPED, False)]
    stopped = run.episodes[1]
    assert stopped.table().num_rows == 0 and stopped.damage == []
    np.testing.assert_allclose(stopped.meta["target"], GOAL, atol=1e-12)
    assert stopped.meta["cause"] == "SIGINT received"
    assert main(["episodes", "ls", str(out)]) == 0
    listed = capsys.readouterr().out.splitlines()
    row = next(ln for ln in listed if ln.split()[:1] == ["1"])
    assert row.split()[1:5] == ["stopped", "*", "0", "no"] and row.split()[6] == "0"
    assert main(["episodes", "show", str(out), "1"]) == 0
    shown = capsys.readouterr().out
    assert "episode 1 of" in shown and "stopped (partial), 0 ticks" in shown
    assert "no ticks recorded: stopped before its first tick" in shown
    assert len(load_transitions(out)) == 1  # the stopped episode has no step
