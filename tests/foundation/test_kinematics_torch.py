"""The torch FK matches numpy to 1e-5 in float32 and is differentiable."""

from __future__ import annotations

import numpy as np
import pytest

from policies.kinematics import fk, pose_distance, pose_from_transform
from policies.robot import load_robot

torch = pytest.importorskip("torch")
from policies.kinematics_torch import TorchFK, pose_distance_to_transform  # noqa: E402
from policies.kinematics_torch import pose_from_transform as pose_from_transform_t  # noqa: E402


@pytest.mark.parametrize("name", ["arm4", "arm7", "so101"])
def test_torch_matches_numpy(name: str) -> None:
    model = load_robot(name)
    rng = np.random.default_rng(6)
    q = rng.uniform(model.lower, model.upper, size=(2000, model.n_joints))
    T_t = TorchFK(model)(torch.as_tensor(q, dtype=torch.float32)).numpy()
    assert np.max(np.abs(T_t - fk(model, q))) < 1e-5
    pose_t = pose_from_transform_t(torch.as_tensor(fk(model, q[:5]))).numpy()
    np.testing.assert_allclose(pose_t, pose_from_transform(fk(model, q[:5])), atol=1e-9)


def test_torch_distance_matches_and_has_gradients() -> None:
    model = load_robot("arm4")
    rng = np.random.default_rng(7)
    q = rng.uniform(model.lower, model.upper, size=(64, 4))
    goal = pose_from_transform(fk(model, rng.uniform(model.lower, model.upper, size=(64, 4))))
    qt = torch.tensor(q, dtype=torch.float64, requires_grad=True)
    d = pose_distance_to_transform(TorchFK(model, torch.float64)(qt), torch.as_tensor(goal))
    ref = pose_distance(pose_from_transform(fk(model, q)), goal)
    np.testing.assert_allclose(d.detach().numpy(), ref, atol=1e-5)
    d.sum().backward()
    assert qt.grad is not None and torch.isfinite(qt.grad).all()
