"""A run made from an exported policy (:mod:`policies.from_policy`): the actor rebuilt from
the file acts as the file does, the critics' warm-up leaves it unchanged, and a file it
cannot rebuild is refused by name."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.algos.networks import PolicyGraph
from policies.algos.run_dir import load_actor, read_config
from policies.export import parity_observations
from policies.from_policy import FromPolicyError, actor_from_policy, run_from_policy
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.robot import load_robot
from policies.task import ReachTask


@pytest.mark.parametrize("robot", ["arm4", "arm7", "so101"])
def test_the_shipped_actors_are_rebuilt_from_their_files(robot: str) -> None:
    model = load_robot(robot)
    actor, found = actor_from_policy(shipped_policy_path(robot), model)
    assert found["heads"] == 3 and found["hidden"] == (256, 256)
    assert found["parity_max_abs_diff"] < 1e-5
    task = ReachTask(model, found["task"])
    obs = parity_observations(task, 500, seed=9)  # others than the check's
    with torch.no_grad():
        ref = PolicyGraph(actor, task)(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    got = OnnxPolicy.load(shipped_policy_path(robot), model).act_batch(obs)
    assert np.median(np.abs(got - ref)) < 1e-6


def test_a_run_from_a_policy_keeps_its_actor_and_names_the_file(tmp_path: Path) -> None:
    model = load_robot("arm4")
    path = shipped_policy_path("arm4")
    summary = run_from_policy(path, model, tmp_path / "run", warmup_updates=20)
    assert summary["updates"] >= 20
    cfg = read_config(tmp_path / "run")
    task = ReachTask(model, cfg.task)
    actor = load_actor(tmp_path / "run", cfg, task)
    rebuilt, _ = actor_from_policy(path, model)
    for a, b in zip(actor.state_dict().values(), rebuilt.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    lineage = json.loads((tmp_path / "run" / "lineage.json").read_text())
    assert lineage["parent"]["policy"] == str(path)
    assert lineage["from_policy"]["warmup_updates"] == 20
    assert (tmp_path / "run" / "checkpoint.pt").is_file()
    with pytest.raises(FromPolicyError, match="already holds a run"):
        run_from_policy(path, model, tmp_path / "run", warmup_updates=20)


def test_a_file_that_cannot_be_rebuilt_is_refused(tmp_path: Path) -> None:
    with pytest.raises(FromPolicyError, match="robot"):
        actor_from_policy(shipped_policy_path("arm7"), load_robot("arm4"))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(FromPolicyError):
        actor_from_policy(bad, load_robot("arm4"))
