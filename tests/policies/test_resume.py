"""A run resumed from its checkpoint is the run that was not interrupted: stopped after some
episodes, stopped by SIGINT, or killed (SIGKILL, a save cut between its renames), it ends
with the same weights, optimiser states, buffer, generators and evaluation figures."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from hil.cli import main
from policies.algos.config import build_config
from policies.algos.trainer import CheckpointError, Trainer, train
from policies.robot import RobotModel

SMALL = ["task.targets=joints", "task.eps=0.05", "task.max_steps=4", "hidden=16,16",
         "eval_every=24", "eval_episodes=10", "planner.horizon=4", "planner.episodes=2"]
"""The paper preset, small: episodes of 4 steps, 2 planning episodes of 4 model steps, an
evaluation every 24 environment steps."""
FAST_SMALL = [*SMALL, "num_envs=8", "batch_size=32", "learning_starts=64", "eval_every=96"]
"""The fast preset's 8 environments stepped as one batch: a round ends with episodes in
progress, which the checkpoint keeps."""


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def _metrics(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open(encoding="utf-8") as fh:
        return [{k: v for k, v in row.items() if k != "time_s"} for row in csv.DictReader(fh)]


def assert_same_run(a: Path, b: Path) -> None:
    """Every figure of two run directories but the wall-clock."""
    sa = torch.load(a / "checkpoint.pt", weights_only=True)
    sb = torch.load(b / "checkpoint.pt", weights_only=True)
    assert sa.keys() == sb.keys()
    for key in sa:
        if key == "trainer":
            ta, tb = json.loads(sa[key]), json.loads(sb[key])
            for k in ("generation", "elapsed"):  # how often it was saved, and how long it took
                ta.pop(k), tb.pop(k)
            assert ta == tb
        else:
            assert _same(sa[key], sb[key]), key
    with np.load(a / "buffer.npz") as ba, np.load(b / "buffer.npz") as bb:
        assert set(ba.files) == set(bb.files)
        for name in ba.files:
            if name != "generation":
                assert np.array_equal(ba[name], bb[name]), name
    assert (a / "actor.pt").read_bytes() == (b / "actor.pt").read_bytes()
    assert _metrics(a) == _metrics(b)


@pytest.mark.parametrize(("algo", "preset", "overrides"), [
    ("fk-td3", "paper", SMALL),
    ("sac", "paper", SMALL),
    ("fk-ddpg", "fast", [*FAST_SMALL, "arrival_noise=0.02"]),
], ids=["fk-td3-paper", "sac-paper", "fk-ddpg-fast-randomised"])
def test_a_run_stopped_after_some_episodes_and_resumed_is_the_uninterrupted_run(
        tiny_robot: RobotModel, tmp_path: Path, algo: str, preset: str,
        overrides: list[str]) -> None:
    cfg = build_config(robot=tiny_robot, algo=algo, preset=preset, overrides=overrides)
    whole = train(cfg, tmp_path / "whole", episodes=25, progress=False)
    # Stopped at 15 episodes, between two evaluations: the evaluation the end of that budget
    # adds (a metrics row, maybe a better actor.pt) is taken back when resuming.
    first = train(cfg, tmp_path / "cut", episodes=15, progress=False)
    assert first["episodes"] < whole["episodes"]
    resumed = train(cfg, tmp_path / "cut", episodes=25, progress=False, resume=True,
                    whole_run=True)
    for key in ("env_steps", "episodes", "updates", "model_steps", "best_eval_success",
                "last_eval", "stopped"):
        assert resumed[key] == whole[key], key
    assert_same_run(tmp_path / "whole", tmp_path / "cut")


def test_a_stop_request_saves_after_the_round_and_says_interrupted(tiny_robot: RobotModel,
                                                                   tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="td3", preset="paper", overrides=SMALL)
    train(cfg, tmp_path / "whole", episodes=30, progress=False)
    asked: list[int] = []

    def stop() -> bool:
        asked.append(1)
        return len(asked) >= 11

    cut = train(cfg, tmp_path / "cut", episodes=30, progress=False, stop=stop)
    assert cut["stopped"] == "interrupted" and cut["episodes"] == 11  # one episode a round
    rows = _metrics(tmp_path / "cut")
    assert len(rows) == cut["env_steps"] // cfg.eval_every  # no evaluation of its own
    train(cfg, tmp_path / "cut", episodes=30, progress=False, resume=True, whole_run=True)
    assert_same_run(tmp_path / "whole", tmp_path / "cut")


def test_a_save_killed_between_its_renames_is_finished_when_resuming(
        tiny_robot: RobotModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = build_config(robot=tiny_robot, algo="fk-td3", preset="paper", overrides=SMALL)
    train(cfg, tmp_path / "whole", episodes=20, progress=False)
    run = tmp_path / "cut"
    train(cfg, run, episodes=8, progress=False)
    t = Trainer(cfg, run, tiny_robot)
    t._load()
    real = Path.replace

    def killed(self: Path, target: Any) -> Any:
        if self.name == "checkpoint.pt.tmp":
            raise KeyboardInterrupt  # the process ends after the buffer's rename
        return real(self, target)

    monkeypatch.setattr(Path, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        t.run(None, 4, None, progress=False, whole_run=False)
    monkeypatch.undo()
    assert (run / "checkpoint.pt.tmp").is_file()
    (run / "buffer.npz.tmp").write_bytes(b"half a file")  # a stray of an earlier kill
    train(cfg, run, episodes=20, progress=False, resume=True, whole_run=True)
    assert not (run / "checkpoint.pt.tmp").exists() and not (run / "buffer.npz.tmp").exists()
    assert_same_run(tmp_path / "whole", run)


def test_a_buffer_of_another_checkpoint_is_refused(tiny_robot: RobotModel,
                                                   tmp_path: Path) -> None:
    cfg = build_config(robot=tiny_robot, algo="td3", preset="paper", overrides=SMALL)
    train(cfg, tmp_path / "a", episodes=6, progress=False)
    train(cfg, tmp_path / "b", episodes=12, progress=False)
    train(cfg, tmp_path / "b", episodes=2, progress=False, resume=True)  # generation 2
    (tmp_path / "a" / "buffer.npz").write_bytes((tmp_path / "b" / "buffer.npz").read_bytes())
    with pytest.raises(CheckpointError, match=r"buffer.npz is of checkpoint 2, .*checkpoint.pt "
                                              r"of checkpoint 1: they do not belong together"):
        train(cfg, tmp_path / "a", episodes=6, progress=False, resume=True)


def _train_argv(robot: str, out: Path, episodes: int) -> list[str]:
    sets = [x for item in [*SMALL, "checkpoint_minutes=1e-6"] for x in ("--set", item)]
    return ["train", "--robot", robot, "--algo", "td3", "--preset", "paper", "--seed", "3",
            "--episodes", str(episodes), "--out", str(out), "--no-progress", *sets]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_fkdrl_train_interrupted_and_resumed_is_the_uninterrupted_run(
        tiny_robot_path: str, tmp_path: Path, signum: int,
        capsys: pytest.CaptureFixture[str]) -> None:
    episodes = 40
    run = tmp_path / "cut"
    # A checkpoint after every episode (checkpoint_minutes=1e-6): SIGKILL lands wherever it
    # lands, in a round or in a save.
    proc = subprocess.Popen(
        [sys.executable, "-c", "import sys; from hil.cli import main; sys.exit(main())",
         *_train_argv(tiny_robot_path, run, episodes)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        # started from a background job, SIGINT would be inherited ignored
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        while proc.poll() is None:
            try:
                if json.loads((run / "state.json").read_text())["episodes"] >= 8:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        assert proc.poll() is None, f"the run ended before it was interrupted: {proc.stderr}"
        os.kill(proc.pid, signum)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if signum == signal.SIGINT:
        assert proc.returncode == 130
        assert "interrupted (SIGINT): checkpoint saved at" in err
        assert "--resume --whole-run finishes the run" in err
    else:
        assert proc.returncode == -signal.SIGKILL
    assert main([*_train_argv(tiny_robot_path, run, episodes), "--resume", "--whole-run"]) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == episodes
    assert main(_train_argv(tiny_robot_path, tmp_path / "whole", episodes)) == 0
    assert_same_run(tmp_path / "whole", run)
