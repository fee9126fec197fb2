"""Training settings are checked before anything trains: every field of a preset and of
``--set`` against its stated range, the batch of environments against the budget, and a
study's directory against the runs it could be taken for."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli import main
from policies.algos.config import (
    PRESETS,
    ConfigError,
    TrainConfig,
    build_config,
    check_budget,
)
from policies.algos.run_dir import RunDirError, read_config
from policies.robot import RobotModel


@pytest.mark.parametrize(("setting", "message"), [
    ("gamma=5", "gamma must be in (0, 1]"),
    ("gamma=0", "gamma must be in (0, 1]"),
    ("actor_lr=nan", "actor_lr must be in (0, 1]"),
    ("critic_lr=-0.001", "critic_lr must be in (0, 1]"),
    ("tau=inf", "tau must be in (0, 1]"),
    ("eval_episodes=0", "eval_episodes must be in [1, 100,000]"),
    ("eval_every=0", "eval_every must be in [1, "),
    ("num_envs=1000000", "num_envs must be in [1, 4,096]"),
    ("batch_size=300000", "batch_size must be in [1, 65,536]"),
    ("batch_size=4096", "batch_size must be <= buffer_size (2,000)"),
    ("learning_starts=5000", "learning_starts must be <= buffer_size (2,000)"),
    ("buffer_size=0", "buffer_size must be in [1, 5,000,000]"),
    ("hidden=0,64", "hidden must be 1 to 8 layer widths"),
    ("planner.episodes=0", "planner.episodes must be in [1, 4,096]"),
    ("updates_per_step=nan", "updates_per_step must be in [0, 1000]"),
    ("checkpoint_minutes=0", "checkpoint_minutes must be in (0, "),
], ids=lambda v: v.split("=")[0] if "=" in v else None)
def test_train_refuses_a_setting_out_of_range(setting: str, message: str, tiny_robot_path: str,
                                              tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["train", "--robot", tiny_robot_path, "--steps", "2048", "--out", str(out),
            "--no-progress", "--set", "buffer_size=2000", "--set", "learning_starts=64",
            "--set", "batch_size=32", "--set", setting]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err  # one line, no traceback
    assert err[0].startswith("fkdrl: error: --set ") and message in err[0], err[0]
    assert not out.exists()  # refused before the run directory was made


def test_settings_are_judged_together_whatever_their_order(tiny_robot: RobotModel) -> None:
    # The fast preset's batch (256) exceeds the new buffer until batch_size is set too.
    cfg = build_config(robot=tiny_robot, algo="td3", preset="fast",
                       overrides=["buffer_size=100", "learning_starts=10", "batch_size=50"])
    assert (cfg.buffer_size, cfg.batch_size, cfg.learning_starts) == (100, 50, 10)
    # Every preset passes its own checks, with each algorithm family's defaults.
    for preset in PRESETS:
        for algo in ("td3", "fk-sac", "fkg-td3"):
            build_config(robot=tiny_robot, algo=algo, preset=preset)
        build_config(robot=tiny_robot, algo="td3", preset=preset, env="pybullet")


def test_pybullet_runs_one_env(tiny_robot: RobotModel) -> None:
    with pytest.raises(ConfigError, match="num_envs must be 1 in the pybullet env"):
        build_config(robot=tiny_robot, algo="td3", env="pybullet", overrides=["num_envs=4"])


def test_the_budget_holds_the_batch_of_environments(tiny_robot: RobotModel) -> None:
    cfg = build_config(robot=tiny_robot, algo="td3", preset="fast")  # 32 envs x 16 steps
    with pytest.raises(ConfigError, match=r"num_envs \(32\) must be <= the step budget \(10\)"):
        check_budget(cfg, steps=10)
    with pytest.raises(ConfigError, match=r"num_envs \(32\) must be <= the episode budget"):
        check_budget(cfg, episodes=8)
    note = check_budget(cfg, steps=100)
    assert note is not None and "32 x 16 = 512 environment steps" in note
    assert check_budget(cfg, steps=512) is None
    assert check_budget(cfg, episodes=32) is None
    assert check_budget(cfg) is None  # a minutes budget only


def test_train_refuses_more_envs_than_steps(tiny_robot_path: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert main(["train", "--robot", tiny_robot_path, "--steps", "2048", "--out", str(out),
                 "--set", "num_envs=4096"]) == 2
    err = capsys.readouterr().err
    assert "num_envs (4,096) must be <= the step budget (2,048)" in err
    assert not out.exists()


def test_a_config_json_out_of_range_is_refused_naming_the_field(tiny_robot: RobotModel,
                                                                tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="td3", preset="fast")
    data = {**cfg.to_dict(), "gamma": 5.0}
    (tmp_path / "config.json").write_text(json.dumps(data), encoding="utf-8")
    with pytest.raises(RunDirError, match=r"gamma must be in \(0, 1\]"):
        read_config(tmp_path)
    with pytest.raises(ConfigError, match="eval_episodes"):
        TrainConfig.from_dict({**cfg.to_dict(), "eval_episodes": 0})


STUDY = ["study", "--robots", "arm4", "--algos", "td3", "--seeds", "1"]


@pytest.mark.parametrize(("args", "message"), [
    (["--steps", "2048", "--set", "gamma=5"], "arm4/td3/seed0: --set gamma must be in (0, 1]"),
    (["--steps", "2048", "--set", "eval_episodes=0"], "--set eval_episodes must be in [1, "),
    (["--steps", "2048", "--set", "actor_lr=nan"], "--set actor_lr must be in (0, 1]"),
    (["--steps", "2048", "--set", "num_envs=1000000"], "--set num_envs must be in [1, 4,096]"),
    (["--steps", "2048", "--set", "num_envs=4096"], "num_envs (4,096) must be <= the step"),
], ids=["gamma", "eval-episodes", "actor-lr", "num-envs-bound", "num-envs-budget"])
def test_study_refuses_bad_settings_before_it_starts(args: list[str], message: str,
                                                     tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    out = tmp_path / "s"
    assert main([*STUDY, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not (out / "study.json").exists() and not (out / "runs").exists()


def test_study_refuses_a_directory_inside_a_run_or_a_study(tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]
                                                           ) -> None:
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text("{}", encoding="utf-8")
    (run / "metrics.csv").write_text("time_s\n", encoding="utf-8")
    for out in (run, run / "studies" / "s"):
        assert main([*STUDY, "--steps", "2048", "--out", str(out)]) == 2
        assert f"is inside the training run {run}" in capsys.readouterr().err
        assert not (out / "study.json").exists()
    other = tmp_path / "other"
    other.mkdir()
    (other / "study.json").write_text("{}", encoding="utf-8")
    assert main([*STUDY, "--steps", "2048", "--out", str(other / "runs" / "x")]) == 2
    assert f"is inside the study {other}" in capsys.readouterr().err
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "metrics.csv"]


def test_training_stops_on_a_non_finite_loss_and_keeps_the_last_good_files(
        tiny_robot: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from policies.algos import rules
    from policies.algos.trainer import TrainError, train

    cfg = build_config(robot=tiny_robot, algo="td3", preset="fast", overrides=[
        "task.targets=joints", "task.eps=0.05", "task.max_steps=4", "num_envs=8",
        "batch_size=32", "buffer_size=2000", "learning_starts=64", "eval_every=64",
        "eval_episodes=8", "hidden=16,16"])
    run = tmp_path / "run"
    train(cfg, run, steps=128, progress=False)
    kept = {name: (run / name).read_bytes() for name in ("checkpoint.pt", "actor.pt")}
    real = rules.TD3Rule.update
    calls = []

    def diverging(self: object, batch: object) -> dict[str, float]:
        out: dict[str, float] = real(self, batch)  # type: ignore[arg-type]
        calls.append(1)
        return {**out, "critic_loss": float("nan")} if len(calls) > 3 else out

    monkeypatch.setattr(rules.TD3Rule, "update", diverging)
    with pytest.raises(TrainError, match=r"critic_loss not finite at update [\d,]+; training "
                                         "stopped"):
        train(cfg, run, steps=128, resume=True, progress=False)
    assert len(calls) == 4  # stopped at the first one
    assert {name: (run / name).read_bytes() for name in kept} == kept
