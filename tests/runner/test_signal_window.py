"""A signal the moment the recording begins: ``fkdrl run`` and ``fkdrl demo`` install the
runner's signal handlers before the recorder writes its first run.json and keep them until the
summary is in it, so a SIGINT or SIGTERM at any point of that is the runner's stop request (a
safe stop, exit 3, run.json summarised), never a KeyboardInterrupt that leaves run.json
without its summary. The signal is sent from inside the recorder's constructor, right after
its first run.json is on disk: the narrowest point of the old window."""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import hil.recorder
from hil.cli import main
from policies.ik import solve_ik
from policies.robot import load_robot
from policies.targets import target_pose_for_block

ARM4 = load_robot("arm4")
GOAL = target_pose_for_block(ARM4, np.array([0.17, 0.05]), 0.0)
Q_STAR = solve_ik(ARM4, GOAL, ARM4.home_q)
TARGET_ARG = ",".join(f"{v:.6f}" for v in GOAL)


def _signal_on_first_save(monkeypatch: pytest.MonkeyPatch, sig: signal.Signals) -> list[Path]:
    """RunRecorder sends ``sig`` to this process once its first run.json is written."""
    made: list[Path] = []
    original = hil.recorder.RunRecorder

    class Signalling(original):  # type: ignore[misc, valid-type]
        def __init__(self, directory: Any, *a: Any, **kw: Any) -> None:
            super().__init__(directory, *a, **kw)
            made.append(Path(directory))
            assert (Path(directory) / "run.json").is_file()
            os.kill(os.getpid(), sig)  # delivered before the next bytecode

    monkeypatch.setattr(hil.recorder, "RunRecorder", Signalling)
    return made


def _check(run_json: Path, sig: signal.Signals) -> dict[str, Any]:
    meta = json.loads(run_json.read_text(encoding="utf-8"))
    assert meta["finished"], meta.keys()
    summary = meta["summary"]
    assert [s["cause"] for s in summary["safe_stops"]] == [f"{sig.name} received"]
    assert summary["successes"] == 0 and summary["completed"] == 0
    return meta


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_fkdrl_run_summarises_a_signal_as_the_recording_begins(
        tmp_path: Path, constant_policy: Callable[..., Path], monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str], sig: signal.Signals) -> None:
    made = _signal_on_first_save(monkeypatch, sig)
    out = tmp_path / "run"
    before = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    rc = main(["run", "--robot", "arm4", "--port", "simservo://arm4", "--protocol", "feetech",
               "--policy", str(constant_policy(ARM4, Q_STAR)), "--target", TARGET_ARG,
               "--out", str(out)])
    captured = capsys.readouterr()
    assert made == [out]
    assert rc == 3, captured.err
    assert "interrupted" not in captured.err
    _check(out / "run.json", sig)
    assert f"SAFE STOP      {sig.name} received" in captured.out
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


@pytest.mark.timeout(300)
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=lambda s: s.name)
def test_fkdrl_demo_summarises_a_signal_as_the_recording_begins(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        sig: signal.Signals) -> None:
    pytest.importorskip("pybullet")
    made = _signal_on_first_save(monkeypatch, sig)
    out = tmp_path / "demo"
    rc = main(["demo", "--episodes", "1", "--out", str(out)])
    captured = capsys.readouterr()
    assert made == [out / "recording"]
    assert rc == 3, captured.err
    assert "interrupted" not in captured.err
    _check(out / "recording" / "run.json", sig)
    demo = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert [s["cause"] for s in demo["safe_stops"]] == [f"{sig.name} received"]
