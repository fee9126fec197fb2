"""ONNX export parity and the on-robot loader's validation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from policies.algos.networks import Actor, GaussianActor, PolicyGraph
from policies.export import export_policy, parity_observations
from policies.onnx_policy import OnnxPolicy, PolicyLoadError
from policies.robot import load_robot
from policies.task import ReachTask, StepSemantics


def _export(tmp_path: Path, robot: str, sac: bool = False) -> tuple[Path, torch.nn.Module,
                                                                     ReachTask]:
    torch.manual_seed(0)
    task = ReachTask(load_robot(robot))
    actor = (GaussianActor if sac else Actor)(task, (64, 64)).eval()
    out = tmp_path / f"{robot}.onnx"
    info = export_policy(actor, task, out, algorithm="fkg-sac" if sac else "fkg-td3",
                         run_id="test-run", env="fk", step=StepSemantics(),
                         versions={"test": "1"}, parity_samples=10_000)
    assert info["parity_max_abs_diff"] < 1e-5
    return out, actor, task


@pytest.mark.parametrize(("robot", "sac"), [("arm4", False), ("arm7", True)])
def test_export_parity_on_10000_observations(tmp_path: Path, robot: str, sac: bool) -> None:
    path, actor, task = _export(tmp_path, robot, sac)
    pol = OnnxPolicy.load(path, task.model)
    obs = parity_observations(task, 10_000, seed=7)
    with torch.no_grad():
        ref = PolicyGraph(actor, task)(torch.as_tensor(obs, dtype=torch.float32)).numpy()
    assert np.max(np.abs(pol.act_batch(obs) - ref)) < 1e-5
    one = pol.act(obs[0])
    assert one.shape == (task.n,) and one.dtype == np.float64
    assert np.all(one >= task.lower) and np.all(one <= task.upper)


def test_metadata_carries_what_the_runner_needs(tmp_path: Path) -> None:
    path, _, task = _export(tmp_path, "arm4")
    meta = OnnxPolicy.load(path, task.model).metadata
    assert meta.robot == "arm4" and meta.robot_sha256 == task.model.sha256
    assert meta.joint_names == task.model.joint_names
    assert meta.obs_layout[:4] == tuple(f"q.{j}" for j in task.model.joint_names)
    assert meta.task == task.config and meta.task.max_steps == 16
    assert meta.step == StepSemantics() and meta.env == "fk"
    assert meta.algorithm == "fkg-td3" and meta.run_id == "test-run"
    assert meta.tool_point == {"name": task.model.tool_point.name, "offset_m": [0.0, 0.0, 0.0],
                               "table_height_m": 0.0, "tip_height_m": 0.035}
    np.testing.assert_allclose(meta.action_lower, task.lower)


def test_refuses_another_robot(tmp_path: Path) -> None:
    path, _, _ = _export(tmp_path, "arm4")
    with pytest.raises(PolicyLoadError, match="trained for robot 'arm4', not 'arm7'"):
        OnnxPolicy.load(path, load_robot("arm7"))


def test_refuses_a_changed_robot_description(tmp_path: Path) -> None:
    path, _, task = _export(tmp_path, "arm4")
    with pytest.raises(PolicyLoadError, match="different 'arm4' description"):
        OnnxPolicy.load(path, replace(task.model, sha256="f" * 64))


def _rewrite(path: Path, key: str, value: str | None) -> Path:
    m = onnx.load(str(path))
    props = {p.key: p.value for p in m.metadata_props}
    if value is None:
        props.pop(key)
    else:
        props[key] = value
    del m.metadata_props[:]
    for k, v in props.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    out = path.with_name(f"bad-{key.replace('.', '_')}.onnx")
    onnx.save(m, str(out))
    return out


@pytest.mark.parametrize(("key", "value", "message"), [
    pytest.param("fkdrl.format", "other/2", "fkdrl.format", id="format"),
    pytest.param("fkdrl.task", None, "lacks key", id="missing-key"),
    pytest.param("fkdrl.task", "{not json", "not valid JSON", id="bad-json"),
    pytest.param("fkdrl.task", '{"eps": -1}', "fkdrl.task.eps", id="bad-task"),
    pytest.param("fkdrl.joint_names", '["a", "b", "c", "d"]', "joint order", id="joint-order"),
    pytest.param("fkdrl.action_upper", "[1, 1, 1, 1]", "joint limits", id="limits"),
    pytest.param("fkdrl.obs_dim", "15", "obs_dim", id="obs-dim"),
    pytest.param("fkdrl.env", "coppelia", "fkdrl.env", id="env"),
])
def test_refuses_malformed_metadata(tmp_path: Path, key: str, value: str | None,
                                    message: str) -> None:
    path, _, task = _export(tmp_path, "arm4")
    with pytest.raises(PolicyLoadError, match=message):
        OnnxPolicy.load(_rewrite(path, key, value), task.model)


def test_refuses_garbage_and_missing_files(tmp_path: Path) -> None:
    model = load_robot("arm4")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\x00not an onnx model")
    with pytest.raises(PolicyLoadError, match="not a loadable ONNX model"):
        OnnxPolicy.load(junk, model)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        OnnxPolicy.load(tmp_path / "nope.onnx", model)


def test_act_checks_its_input(tmp_path: Path) -> None:
    path, _, task = _export(tmp_path, "arm4")
    pol = OnnxPolicy.load(path, task.model)
    with pytest.raises(ValueError, match="shape"):
        pol.act(np.zeros(15))
    bad = np.zeros(16)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pol.act(bad)


def test_export_replaces_only_an_earlier_export(tmp_path: Path) -> None:
    """Nothing but an fkdrl policy is overwritten, the name must say .onnx, and a failed or
    interrupted export leaves nothing behind."""
    from policies.export import ExportError, export_policy

    path, actor, task = _export(tmp_path, "arm4")
    kw = {"algorithm": "fkg-td3", "run_id": "again", "env": "fk", "step": StepSemantics(),
          "versions": {}, "parity_samples": 100}
    export_policy(actor, task, path, **kw)  # an earlier export: replaced
    assert OnnxPolicy.load(path, task.model).metadata.run_id == "again"
    checkpoint = tmp_path / "checkpoint.onnx"
    checkpoint.write_bytes(b"torch checkpoint bytes")
    with pytest.raises(ExportError, match=r"exists and is not an fkdrl policy"):
        export_policy(actor, task, checkpoint, **kw)
    assert checkpoint.read_bytes() == b"torch checkpoint bytes"
    with pytest.raises(ExportError, match=r"ending in \.onnx \(got '\.pt'\)"):
        export_policy(actor, task, tmp_path / "checkpoint.pt", **kw)
    with pytest.raises(ExportError, match=r"parity samples must be 1 to 1,000,000"):
        export_policy(actor, task, tmp_path / "big.onnx", **{**kw, "parity_samples": 10**7})

    def interrupted(name: str) -> None:
        if name == "parity":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        export_policy(actor, task, tmp_path / "cut.onnx", stage=interrupted, **kw)
    assert not list(tmp_path.glob("cut.onnx*"))
