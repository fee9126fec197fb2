"""Fixtures of the runner tests.

TEST FIXTURE ONLY: :func:`constant_policy` writes a tiny ONNX graph that ignores its
observation and always outputs one joint vector. It carries valid fkdrl policy metadata so the
runner accepts it, and ``fkdrl.algorithm = "test-fixture-constant"`` so nobody mistakes it for
a trained policy. The runner tests use it with a target equal to that joint vector's FK pose,
which it reaches in one step; it is never shipped and never used by ``fkdrl demo``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from policies.onnx_policy import PolicyMetadata
from policies.robot import RobotModel
from policies.task import ReachTask, StepSemantics, TaskConfig

FIXTURE_ALGORITHM = "test-fixture-constant"


def write_constant_policy(path: Path, model: RobotModel, q_out: np.ndarray, *,
                          robot_name: str | None = None, robot_sha256: str | None = None,
                          step: StepSemantics | None = None,
                          task: TaskConfig | None = None) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n = model.n_joints
    obs_dim = n + 12
    w = numpy_helper.from_array(np.zeros((obs_dim, n), np.float32), "W")
    b = numpy_helper.from_array(np.asarray(q_out, np.float32).reshape(n), "B")
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["obs", "W"], ["z"]),
         helper.make_node("Add", ["z", "B"], ["q_target"])],
        "constant_policy_test_fixture",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_dim])],
        [helper.make_tensor_value_info("q_target", TensorProto.FLOAT, ["batch", n])],
        initializer=[w, b])
    onnx_model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx_model.ir_version = 8
    rt = ReachTask(model, task)
    meta = PolicyMetadata(
        robot=robot_name or model.name, robot_sha256=robot_sha256 or model.sha256,
        joint_names=model.joint_names, obs_layout=tuple(rt.observation_names()),
        obs_dim=obs_dim, act_dim=n, action_lower=tuple(model.lower.tolist()),
        action_upper=tuple(model.upper.tolist()), task=rt.config, env="fk",
        step=step or StepSemantics(), algorithm=FIXTURE_ALGORITHM, run_id="test-fixture",
        versions={})
    for k, v in meta.to_props().items():
        entry = onnx_model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(onnx_model, str(path))
    return path


@pytest.fixture
def constant_policy(tmp_path: Path) -> Callable[..., Path]:
    def make(model: RobotModel, q_out: np.ndarray, name: str = "fixture.onnx",
             **kw: object) -> Path:
        return write_constant_policy(tmp_path / name, model, q_out, **kw)  # type: ignore[arg-type]
    return make
