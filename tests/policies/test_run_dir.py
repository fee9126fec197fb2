"""Run directories read back: config, robot, actor and the whole update rule; refusals by name."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from hil.cli import main
from policies.algos.config import build_config
from policies.algos.run_dir import (
    RunDirError,
    load_policy,
    load_rule,
    make_rule,
    read_config,
    run_id,
)
from policies.robot import RobotModel
from policies.task import ReachTask


def _write_run(run: Path, robot: RobotModel, algo: str) -> tuple[ReachTask, object]:
    """A run directory as the trainer leaves it (config, best actor, checkpoint), untrained."""
    cfg = build_config(robot=robot, algo=algo, preset="fast", overrides=["hidden=32,32"])
    run.mkdir()
    data = cfg.to_dict()
    data["run_id"] = "unit-run-1"
    (run / "config.json").write_text(json.dumps(data), encoding="utf-8")
    task = ReachTask(robot, cfg.task)
    torch.manual_seed(0)
    rule = make_rule(cfg, task)
    torch.save(rule.actor.state_dict(), run / "actor.pt")
    state = {k: m.state_dict() for k, m in rule.modules().items()}
    if hasattr(rule, "extra_state"):
        state["extra"] = rule.extra_state()
    torch.save(state, run / "checkpoint.pt")
    return task, rule


@pytest.mark.parametrize("algo", ["fkg-td3", "sac"])
def test_a_run_reads_back_whole(tiny_robot: RobotModel, tmp_path: Path, algo: str) -> None:
    task, saved = _write_run(tmp_path / "run", tiny_robot, algo)
    cfg, task2, policy = load_policy(tmp_path / "run")
    assert cfg.algo == algo and run_id(tmp_path / "run") == "unit-run-1"
    obs = task.observation(np.tile(tiny_robot.home_q, (5, 1)),
                           np.tile(task.tool_pose(tiny_robot.home_q), (5, 1)))
    with torch.no_grad():
        want = task.joints_from_action(
            saved.actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64))
    if algo != "sac":  # SAC's deterministic action is the mean, not the sampled forward pass
        np.testing.assert_allclose(policy(obs), want, atol=1e-6)
    rule = load_rule(tmp_path / "run", cfg, task2)
    for name, module in saved.modules().items():
        for key, value in module.state_dict().items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(rule.modules()[name].state_dict()[key], value), (name, key)


class _Payload:
    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.system, (f"touch {_Payload.marker}",))

    marker = ""


def test_a_malicious_checkpoint_is_refused_without_running_it(
        tiny_robot: RobotModel, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    _write_run(run, tiny_robot, "fkg-td3")
    marker = tmp_path / "pwned"
    _Payload.marker = str(marker)
    (run / "actor.pt").write_bytes(pickle.dumps(_Payload()))
    with pytest.raises(RunDirError, match="not a weights-only file, refused"):
        load_policy(run)
    assert main(["eval", "--run", str(run), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "actor.pt: not a weights-only file, refused" in err
    assert "weights_only" not in err and "Traceback" not in err
    assert not marker.exists()


def test_refusals_name_the_directory_and_file(tiny_robot: RobotModel, tmp_path: Path) -> None:
    with pytest.raises(RunDirError, match="not a run directory"):
        read_config(tmp_path)
    run = tmp_path / "run"
    _write_run(run, tiny_robot, "td3")
    (run / "actor.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(RunDirError, match=r"actor\.pt: not a weights-only file, refused"):
        load_policy(run)
    (run / "actor.pt").write_bytes(b"")
    with pytest.raises(RunDirError, match=r"actor\.pt: cannot read weights"):
        load_policy(run)
    data = json.loads((run / "config.json").read_text())
    data["robot_sha256"] = "0" * 64
    (run / "config.json").write_text(json.dumps(data))
    with pytest.raises(RunDirError, match="changed since training"):
        load_policy(run)
    (run / "config.json").write_text("{not json")
    with pytest.raises(RunDirError, match=r"config\.json: not a readable run configuration"):
        read_config(run)
