"""``fkdrl train / eval / export`` end to end on the tiny arm, and the shipped policies."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from hil.cli import main
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot

FAST_TINY = ["--set", "task.targets=joints", "--set", "task.eps=0.05", "--set", "task.max_steps=4",
             "--set", "num_envs=8", "--set", "batch_size=64", "--set", "learning_starts=256",
             "--set", "eval_every=1000", "--set", "eval_episodes=50", "--set", "hidden=64,64"]


def test_train_resume_eval_export(tiny_robot_path: str, tmp_path: Path,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    base = ["train", "--robot", tiny_robot_path, "--algo", "fkg-td3", "--preset", "fast",
            "--seed", "1", "--out", str(run), "--no-progress", *FAST_TINY]
    assert main([*base, "--steps", "1500"]) == 0
    for name in ("config.json", "metrics.csv", "checkpoint.pt", "buffer.npz", "actor.pt"):
        assert (run / name).is_file(), name
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["algo"] == "fkg-td3" and cfg["task"]["eps"] == 0.05 and "versions" in cfg
    capsys.readouterr()

    assert main([*base, "--steps", "1500"]) == 2  # refuses to overwrite a run
    assert "already holds a run" in capsys.readouterr().err
    assert main([*base, "--steps", "600", "--resume"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env_steps"] >= 2100
    rows = list(csv.DictReader((run / "metrics.csv").open()))
    assert len(rows) >= 3 and int(rows[-1]["env_steps"]) >= 2100

    assert main(["eval", "--run", str(run), "--episodes", "30", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["episodes"] == 30 and 0.0 <= rep["success_rate"] <= 1.0
    assert set(rep["pos_error_mm"]) == {"p50", "p90", "p99", "p100"}

    out = tmp_path / "tiny.onnx"
    assert main(["export", "--run", str(run), "--out", str(out), "--parity-samples", "2000"]) == 0
    assert "parity max |diff|" in capsys.readouterr().out
    assert main(["eval", "--policy", str(out), "--robot", tiny_robot_path, "--episodes", "30",
                 "--json"]) == 0
    rep_onnx = json.loads(capsys.readouterr().out)
    assert rep_onnx["success_rate"] == pytest.approx(rep["success_rate"], abs=0.04)


def test_train_needs_a_budget(tiny_robot_path: str, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--robot", tiny_robot_path, "--out", str(tmp_path / "r")]) == 2
    assert "budget" in capsys.readouterr().err


def test_bad_override_is_a_user_error(tiny_robot_path: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--robot", tiny_robot_path, "--out", str(tmp_path / "r"), "--steps",
                 "10", "--set", "task.eps=zero"]) == 2
    assert "task.eps" in capsys.readouterr().err


SHIPPED = [r for r in ("arm4", "arm7") if shipped_policy_path(r).is_file()]


@pytest.mark.parametrize("robot", SHIPPED)
def test_shipped_policy_loads_and_reproduces_its_recorded_fk_figures(robot: str) -> None:
    from policies.evaluate import evaluate_onnx

    path = shipped_policy_path(robot)
    model = load_robot(robot)
    pol = OnnxPolicy.load(path, model)
    assert pol.metadata.robot == robot
    assert pol.act(np.zeros(model.n_joints + 12)).shape == (model.n_joints,)
    record = json.loads(path.with_name(f"{robot}.eval.json").read_text())
    fk_eval = next(e for e in record["evals"] if "--env fk" in e["command"])
    rep = evaluate_onnx(path, model, episodes=fk_eval["result"]["episodes"], env="fk",
                        seed=fk_eval["result"]["seed"])
    assert rep["success_rate"] == pytest.approx(fk_eval["result"]["success_rate"], abs=1e-9)
    assert rep["average_reward"] == pytest.approx(fk_eval["result"]["average_reward"], rel=1e-4)


def test_shipped_arm4_in_pybullet() -> None:
    from policies.evaluate import evaluate_onnx

    rep = evaluate_onnx(shipped_policy_path("arm4"), load_robot("arm4"), episodes=10,
                        env="pybullet", seed=2024)
    assert rep["success_rate"] >= 0.9


@pytest.mark.slow
def test_train_in_the_pybullet_env_with_fk_planning(tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "pb"
    assert main(["train", "--robot", "arm4", "--algo", "fk-td3", "--env", "pybullet",
                 "--preset", "paper", "--steps", "200", "--out", str(run), "--no-progress",
                 "--set", "learning_starts=64", "--set", "eval_every=100"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["env_steps"] >= 200 and summary["model_steps"] > 0


@pytest.mark.slow
def test_fkg_td3_reaches_90_percent_on_arm4_within_two_minutes(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "arm4"
    assert main(["train", "--robot", "arm4", "--algo", "fkg-td3", "--preset", "fast",
                 "--minutes", "2", "--out", str(run), "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["best_eval_success"] >= 0.9
