"""Train with Stable-Baselines3, export with fkdrl: the worked example of docs/policies.md.

An SB3 actor maps the raw observation to a normalised action in [-1, 1], as the fkdrl actors
do, so ``policies.export.export_policy`` writes it as an fkdrl policy that the on-robot loader
accepts and that acts exactly as SB3 predicts.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from policies.export import export_policy
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.task import ReachTask, StepSemantics

sb3 = pytest.importorskip("stable_baselines3")


def test_an_sb3_actor_exports_as_an_fkdrl_policy(tmp_path: Path) -> None:
    import policies.envs  # noqa: F401  (registers the fkdrl/... ids)

    env = gym.make("fkdrl/Reach-v0", robot="arm4")
    model = sb3.TD3("MlpPolicy", env, learning_starts=50, seed=0, device="cpu",
                    policy_kwargs={"net_arch": [64, 64]})
    model.learn(total_timesteps=80)  # a few updates: the export is what is tested
    robot = load_robot("arm4")
    task = ReachTask(robot)
    out = tmp_path / "sb3-arm4.onnx"
    export_policy(model.policy.actor, task, out, algorithm="sb3-td3", run_id="sb3-example",
                  env="fk", step=StepSemantics(), versions={"stable-baselines3": sb3.__version__},
                  parity_samples=500)
    policy = OnnxPolicy.load(out, robot)  # the runner's loader: robot, hash, limits checked
    obs, _ = env.reset(seed=3)
    action, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(policy.act(obs), task.joints_from_action(action), atol=1e-5)
    assert policy.metadata.algorithm == "sb3-td3"
