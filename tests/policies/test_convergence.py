"""The paper preset's schedule (Algorithm 1), training to a success criterion with a cap, and a
study's results kept in a folder of their own that the report reads."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.cli import main
from policies.algos.buffer import ReplayBuffer
from policies.algos.config import PRESETS, ConfigError, build_config
from policies.algos.planning import FKPlanner, PlanningConfig
from policies.algos.trainer import Trainer, train
from policies.report import load_runs
from policies.robot import RobotModel
from policies.study import (
    Budget,
    ResultsDir,
    StudyError,
    StudySpec,
    collect_results,
    open_results,
    run_study,
)
from policies.task import ReachTask, TaskConfig

# The paper preset on the tiny arm, scaled down to seconds: small networks, 4-step episodes,
# an evaluation every 64 steps on 16 episodes.
SMALL = ["task.targets=joints", "task.max_steps=4", "hidden=32,32", "eval_every=64",
         "eval_episodes=16", "planner.horizon=4", "checkpoint_minutes=1000"]
EASY = [*SMALL, "task.eps=0.5"]
"""A tolerance the tiny arm (reach 0.35 m) meets from almost any joints: every evaluation
passes a criterion of 50 %."""
HARD = [*SMALL, "task.eps=0.0001"]
"""0.1 mm and 0.6 degrees: nothing the run learns in a few hundred steps meets it."""


def metrics_rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_paper_preset_follows_table_3_and_algorithm_1(tiny_robot: RobotModel) -> None:
    cfg = build_config(robot=tiny_robot, algo="fk-td3", preset="paper")
    assert (cfg.num_envs, cfg.updates_per_step, cfg.batch_size, cfg.buffer_size) == (
        1, 1.0, 32, 10_000)
    assert (cfg.actor_lr, cfg.critic_lr, cfg.gamma, cfg.tau) == (1e-4, 5e-4, 0.9, 0.005)
    assert (cfg.task.max_steps, cfg.planner.horizon, cfg.planner.episodes) == (16, 16, 5)
    # Updates from the first batch on; planning after every episode, its P episodes in turn.
    assert cfg.learning_starts == cfg.batch_size
    assert cfg.episode_rounds and cfg.planner.sequential
    assert cfg.planner.updates_per_transition == 1.0
    # The fast preset keeps its batched schedule.
    fast = build_config(robot=tiny_robot, algo="fk-td3", preset="fast")
    assert not fast.episode_rounds and not fast.planner.sequential
    assert (fast.num_envs, fast.learning_starts, fast.eval_every) == (32, 4_096, 20_000)
    assert PRESETS["fast"]["planner"] == PlanningConfig(episodes=32, horizon=16,
                                                        updates_per_transition=1.0 / 32)
    with pytest.raises(ConfigError, match="episode_rounds needs num_envs = 1"):
        build_config(robot=tiny_robot, algo="td3", preset="paper", overrides=["num_envs=2"])


def test_planning_follows_every_episode(tiny_robot: RobotModel, tmp_path: Path) -> None:
    # eps = 0.15 m: many episodes end before T1 steps, and each is still followed by planning.
    cfg = build_config(robot=tiny_robot, algo="fk-td3", preset="paper",
                       overrides=[*SMALL, "task.eps=0.15", "eval_every=1000000"])
    trainer = Trainer(cfg, tmp_path, tiny_robot)
    assert trainer.planner is not None
    seen: list[int] = []
    plan = trainer.planner.plan

    def counting(*args: Any) -> int:
        seen.append(trainer.episodes)
        return plan(*args)

    trainer.planner.plan = counting  # type: ignore[method-assign]
    trainer.run(steps=100, episodes=None, minutes=None, progress=False, checkpoint=False)
    assert trainer.episodes > trainer.env_steps / cfg.task.max_steps  # some ended early
    assert seen == list(range(seen[0], trainer.episodes + 1))


def test_sequential_planning_episodes_each_start_afresh(tiny_robot: RobotModel) -> None:
    task = ReachTask(tiny_robot, TaskConfig(targets="joints", eps=1e-4, max_steps=4))
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(100, task.obs_dim, task.act_dim)
    obs = np.random.default_rng(1).normal(size=(10, task.obs_dim))
    buf.add(obs, np.zeros((10, 2)), np.zeros(10), obs, np.zeros(10))
    planner = FKPlanner(task, PlanningConfig(episodes=3, horizon=5, sequential=True))
    shapes: list[int] = []
    calls: list[int] = []

    def policy(o: np.ndarray) -> np.ndarray:
        shapes.append(o.shape[0])
        return np.zeros((o.shape[0], 2))

    n = planner.plan(buf, policy, lambda: calls.append(1), rng)
    # P episodes of T2 steps one after another: one transition and one update a step.
    assert n == len(calls) == 3 * 5 and planner.model_steps == 15
    assert shapes == [1] * (3 * 4)  # the first action of each is a_n + noise


def test_a_run_stops_at_its_criterion_and_records_where(tiny_robot: RobotModel,
                                                        tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="fk-td3", preset="paper", overrides=EASY)
    summary = train(cfg, tmp_path / "a", episodes=100_000, progress=False, until_success=0.5)
    assert summary["stopped"] == "criterion"
    reached = summary["reached"]
    rows = metrics_rows(tmp_path / "a")
    first = next(r for r in rows if float(r["eval_success"]) >= 0.5)
    assert first is rows[-1]  # nothing trained after it
    assert (reached["env_steps"], reached["episodes"], reached["updates"],
            reached["model_steps"]) == (int(first["env_steps"]), int(first["episodes"]),
                                        int(first["updates"]), int(first["model_steps"]))
    assert reached["time_s"] == pytest.approx(float(first["time_s"]), abs=0.01)
    assert reached["criterion"] == 0.5 and reached["episodes"] < 100_000
    assert summary["env_steps"] == reached["env_steps"]
    saved = json.loads((tmp_path / "a" / "summary.json").read_text(encoding="utf-8"))
    assert saved["reached"] == reached
    # The same seed trains the same run: every figure but the wall-clock again.
    again = train(cfg, tmp_path / "b", episodes=100_000, progress=False, until_success=0.5)
    assert {k: v for k, v in again["reached"].items() if k != "time_s"} == \
        {k: v for k, v in reached.items() if k != "time_s"}
    # Resumed with the same criterion, a converged run trains no further.
    resumed = train(cfg, tmp_path / "a", episodes=100_000, progress=False, until_success=0.5,
                    resume=True)
    assert resumed["reached"] == reached and resumed["env_steps"] == summary["env_steps"]


def test_a_run_that_never_reaches_its_criterion_stops_at_the_cap(tiny_robot: RobotModel,
                                                                 tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="td3", preset="paper", overrides=HARD)
    summary = train(cfg, tmp_path, episodes=40, progress=False, until_success=0.95)
    assert summary["stopped"] == "budget" and summary["reached"] is None
    assert summary["episodes"] == 40 and summary["until_success"] == 0.95


def test_train_cli_until_success(tiny_robot_path: str, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    # The CLI's own bounds hold eps to 5 cm, so here the cap is what ends the run.
    run = tmp_path / "run"
    args = ["train", "--robot", tiny_robot_path, "--algo", "td3", "--preset", "paper",
            "--episodes", "30", "--until-success", "0.95", "--out", str(run),
            "--no-progress"] + [a for s in HARD for a in ("--set", s)]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["until_success"] == 0.95 and summary["stopped"] == "budget"
    assert summary["reached"] is None and summary["episodes"] == 30
    assert main(["train", "--robot", tiny_robot_path, "--episodes", "5", "--until-success",
                 "1.5", "--out", str(tmp_path / "x")]) == 2
    assert "--until-success" in capsys.readouterr().err


def test_results_kept_in_a_folder_that_the_report_reads(tiny_robot_path: str,
                                                         tmp_path: Path) -> None:
    spec = StudySpec(robots=(tiny_robot_path,), labels=("fk-td3",), seeds=(0,),
                     budget=Budget(episodes=20, until_success=0.95), preset="paper",
                     overrides=tuple(HARD), test_episodes=10)
    root, kept = tmp_path / "study", tmp_path / "repo" / "results"
    counts = run_study(root, spec, results_into=kept)
    assert counts["done"] == 1
    for label in ("fk-td3",):
        files = sorted(p.name for p in (kept / "runs" / "tiny2" / label / "seed0").iterdir())
        assert files == ["config.json", "metrics.csv", "result.json"]
        res = json.loads((kept / "runs" / "tiny2" / label / "seed0" / "result.json")
                         .read_text(encoding="utf-8"))
        assert res["summary"]["stopped"] == "budget" and res["summary"]["reached"] is None
    assert isinstance(open_results(kept), ResultsDir)
    manifest, runs, rejected = load_runs(kept)
    assert len(runs) == 1 and not rejected
    assert manifest["collected"]["runs_finished"] == 1
    assert manifest["invocations"][-1]["status"] == "complete"  # copied once it ended
    assert manifest["study"]["budget"]["until_success"] == 0.95
    # Collecting again changes nothing; a results folder is never the study or inside it.
    assert collect_results(root, kept) == 1
    with pytest.raises(StudyError, match="outside the study"):
        collect_results(root, root / "kept")
    other = tmp_path / "other"
    other.mkdir()
    (other / "study.json").write_bytes((root / "study.json").read_bytes())
    with pytest.raises(StudyError, match="is a study"):
        collect_results(root, other)
