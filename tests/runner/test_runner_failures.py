"""Bus failures anywhere in a run end in a safe stop, exit status 3 and a summary on disk.

``fkdrl run`` (and ``fkdrl demo``) run in this process against a lock-stepped mock, with the
bus wrapped by :class:`FailingBus`: the runner's :class:`~hil.runner.Bus` protocol, passed
through to a real :class:`~hil.bus.ServoBus`, except that one method raises once the wrapper
is armed (from the start, or when the runner enters a given phase). Policies are the
constant-output TEST FIXTURE of ``conftest.py``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

import hil.bus
from firmware_protocol.errors import EncodeError
from hil.bus import ServoBus, ServoHealth
from hil.bus.config import BusStats
from hil.cli import EXIT_BUG, EXIT_SAFE_STOP, main
from hil.errors import BusTimeoutError
from hil.joint_map import JointMap
from hil.runner import PolicyRunner
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
TARGET_ARG = ",".join(f"{v:.6f}" for v in GOAL)


class FailingBus:
    """A real bus whose method ``method`` raises ``error()`` while armed (and, when
    ``only_torque`` is given, only for that ``set_torque`` argument)."""

    def __init__(self, inner: ServoBus, method: str, error: Callable[[], Exception],
                 armed: bool, only_torque: bool | None = None) -> None:
        self.inner = inner
        self.method = method
        self.error = error
        self.armed = armed
        self.only_torque = only_torque
        self.raised = 0
        # What the CLI itself uses of the bus it opened, besides the runner's protocol.
        self.transport = inner.transport
        self.config = inner.config

    def _maybe_fail(self, method: str, torque: bool | None = None) -> None:
        if self.armed and method == self.method and (
                self.only_torque is None or torque == self.only_torque):
            self.raised += 1
            raise self.error()

    @property
    def joint_map(self) -> JointMap:
        return self.inner.joint_map

    @property
    def stats(self) -> BusStats:
        return self.inner.stats

    def read_ticks(self) -> npt.NDArray[np.int64]:
        self._maybe_fail("read_ticks")
        return self.inner.read_ticks()

    def write_ticks(self, ticks: npt.ArrayLike) -> None:
        self._maybe_fail("write_ticks")
        self.inner.write_ticks(ticks)

    def write_joint_positions(self, q_rad: npt.ArrayLike) -> None:
        self._maybe_fail("write_joint_positions")
        self.inner.write_joint_positions(q_rad)

    def set_torque(self, enabled: bool) -> None:
        self._maybe_fail("set_torque", enabled)
        self.inner.set_torque(enabled)

    def hold(self) -> None:
        self._maybe_fail("hold")
        self.inner.hold()

    def read_health(self) -> Mapping[int, ServoHealth]:
        self._maybe_fail("read_health")
        return self.inner.read_health()

    def close(self) -> None:
        self.inner.close()

    def torque_enabled(self) -> npt.NDArray[np.bool_]:
        """Torque state per joint of the mock robot behind the port (test truth)."""
        return self.inner.transport.port.robot.torque_enabled()  # type: ignore[attr-defined, no-any-return]


ERRORS: dict[str, Callable[[], Exception]] = {
    "timeout": lambda: BusTimeoutError("no reply", (2,)),
    "value-error": lambda: ValueError("4 bytes do not decode a 2-byte register"),
    "encode-error": lambda: EncodeError("value 70000 does not fit in 2 unsigned byte(s)"),
}

# point -> (failing method, set_torque argument it fails for, runner phase that arms it)
POINTS: dict[str, tuple[str, bool | None, str | None]] = {
    "connect": ("read_ticks", None, None),
    "enable": ("set_torque", True, None),
    "hold": ("hold", None, None),
    "episode": ("read_ticks", None, "run_episode"),
    "go-home": ("write_joint_positions", None, "go_home"),
    "close": ("set_torque", False, "close"),
}


@pytest.fixture
def failing_bus(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., list[FailingBus]]]:
    """Make ``hil.bus.open_bus`` return a :class:`FailingBus`; returns the list the opened
    buses land in."""
    def install(method: str, error: Callable[[], Exception], phase: str | None,
                only_torque: bool | None = None) -> list[FailingBus]:
        opened: list[FailingBus] = []
        real_open = hil.bus.open_bus

        def open_failing(*args: Any, **kwargs: Any) -> FailingBus:
            fake = FailingBus(real_open(*args, **kwargs), method, error, phase is None,
                              only_torque)
            opened.append(fake)
            return fake

        monkeypatch.setattr(hil.bus, "open_bus", open_failing)
        if phase is not None:
            original = getattr(PolicyRunner, phase)

            def arm_then_call(self: PolicyRunner, *args: Any, **kwargs: Any) -> Any:
                for fake in opened:
                    fake.armed = True
                return original(self, *args, **kwargs)

            monkeypatch.setattr(PolicyRunner, phase, arm_then_call)
        return opened

    yield install


def _run(policy: Path, out: Path, *extra: str) -> int:
    return main(["run", "--robot", "arm4", "--port", "simservo://arm4?realtime=0",
                 "--protocol", "feetech", "--policy", str(policy), "--out", str(out),
                 "--target", TARGET_ARG, "--episodes", "1", "--max-bus-failures", "3",
                 "--json", *extra])


def _run_json(out: Path) -> dict[str, Any]:
    return json.loads((out / "run.json").read_text())  # type: ignore[no-any-return]


@pytest.mark.parametrize("error", sorted(ERRORS))
@pytest.mark.parametrize("point", list(POINTS))
def test_bus_failure_anywhere_is_a_safe_stop_with_summary(
        point: str, error: str, failing_bus: Callable[..., list[FailingBus]], tmp_path: Path,
        constant_policy: Callable[..., Path], capsys: pytest.CaptureFixture[str]) -> None:
    method, only_torque, phase = POINTS[point]
    opened = failing_bus(method, ERRORS[error], phase, only_torque)
    policy = constant_policy(ARM4, Q_STAR)
    out = tmp_path / "run"
    extra = ("--torque-off-at-end",) if point == "close" else ()
    rc = _run(policy, out, *extra)
    captured = capsys.readouterr()
    assert rc == EXIT_SAFE_STOP, captured.err
    assert "Traceback" not in captured.err
    (fake,) = opened
    assert fake.raised >= 3  # max_bus_failures in a row, then the stop
    meta = _run_json(out)
    assert meta["finished"]
    stops = meta["summary"]["safe_stops"]
    assert stops and "3 consecutive bus failures" in stops[0]["cause"]
    printed = json.loads(captured.out)
    assert printed["safe_stops"] == stops
    if point in ("episode", "go-home"):
        # The arm was enabled: the stop held the measured pose with torque on.
        assert stops[0]["action"] == "holding the measured pose"
        assert bool(np.all(fake.torque_enabled()))
    if point == "episode":
        assert meta["episodes"][0]["status"] == "stopped"
    if point == "go-home":
        assert meta["summary"]["successes"] == 1
    if point == "connect":
        assert stops[0]["action"] == "none (torque not enabled by the runner)"


def test_programming_error_propagates_after_a_safe_stop(
        failing_bus: Callable[..., list[FailingBus]], tmp_path: Path,
        constant_policy: Callable[..., Path], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def bug() -> Exception:
        return TypeError("unsupported operand type(s) for +: 'int' and 'NoneType'")

    opened = failing_bus("read_ticks", bug, "run_episode")
    out = tmp_path / "run"
    monkeypatch.setenv("FKDRL_LOG_DIR", str(tmp_path / "logs"))
    # The bug propagates out of the runner to the CLI's top-level handler: a bug report.
    assert _run(constant_policy(ARM4, Q_STAR), out) == EXIT_BUG
    assert "a bug in fkdrl" in capsys.readouterr().err
    (log,) = (tmp_path / "logs").iterdir()
    assert "TypeError: unsupported operand" in log.read_text()
    (fake,) = opened
    assert fake.raised == 1  # not retried: a bug is not a bus fault
    meta = _run_json(out)
    stops = meta["summary"]["safe_stops"]
    assert len(stops) == 1 and "unexpected error: TypeError" in stops[0]["cause"]
    assert meta["episodes"][0]["status"] == "stopped"


def test_demo_bus_failure_is_a_safe_stop_with_summary(
        failing_bus: Callable[..., list[FailingBus]], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    failing_bus("read_ticks", ERRORS["value-error"], None)
    out = tmp_path / "demo"
    rc = main(["demo", "--episodes", "1", "--out", str(out), "--max-bus-failures", "2",
               "--json"])
    captured = capsys.readouterr()
    assert rc == EXIT_SAFE_STOP, captured.err
    assert "Traceback" not in captured.err
    meta = _run_json(out / "recording")
    assert meta["finished"]
    assert "2 consecutive bus failures" in meta["summary"]["safe_stops"][0]["cause"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["safe_stops"] == meta["summary"]["safe_stops"]
