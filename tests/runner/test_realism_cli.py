"""``--realism`` where the mock is: ``fkdrl eval --env pybullet``, ``fkdrl demo`` and
``fkdrl mock serve``; success on a worn arm is judged by the simulator's true tool pose."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from policies.onnx_policy import shipped_policy_path


def test_eval_on_a_worn_arm_reports_the_truth(capsys: pytest.CaptureFixture[str]) -> None:
    policy = str(shipped_policy_path("arm4"))
    base = ["eval", "--policy", policy, "--robot", "arm4", "--env", "pybullet",
            "--episodes", "6", "--json"]
    assert main(base) == 0
    ideal = json.loads(capsys.readouterr().out)
    assert main([*base, "--realism", "worn", "--realism-seed", "1"]) == 0
    worn = json.loads(capsys.readouterr().out)
    assert worn["realism"] == {"profile": "worn", "seed": 1}
    assert ideal["true_success_rate"] == 1.0
    # A worn arm's tool is where the physics put it, not where the encoders say (its loop
    # the identified STS3215 at P 32: about 1.8 times the ideal arm's error on this seed).
    assert worn["true_pos_error_mm"]["p50"] > 1.5 * ideal["true_pos_error_mm"]["p50"]


def test_realism_needs_the_simulator(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["eval", "--policy", str(shipped_policy_path("arm4")), "--robot", "arm4",
                 "--env", "fk", "--episodes", "2", "--realism", "worn"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "realism needs env 'pybullet'" in err


@pytest.mark.parametrize("verb", [["mock", "serve"], ["demo"]])
def test_an_unknown_profile_is_refused_by_name(verb: list[str],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main([*verb, "--realism", "rusty"]) == 2
    err = capsys.readouterr().err
    assert "--realism" in err and "rusty" in err and "Traceback" not in err


def test_demo_on_a_worn_arm_records_its_realism(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    code = main(["demo", "--realism", "worn", "--realism-seed", "3", "--episodes", "1",
                 "--max-steps", "2", "--out", str(out), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 1
    run = json.loads((out / "recording" / "run.json").read_text())
    assert run["realism"] == {"profile": "worn", "seed": 3}
    # The P register each servo ran with (the STS3215's factory 32 on the mock).
    assert run["servo_p_gain"] == {name: 32 for name in run["robot"]["joints"]}
