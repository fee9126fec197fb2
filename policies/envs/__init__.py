"""Gymnasium environments of the reach task: the FK model (vectorised) and the PyBullet world.

Both share :mod:`policies.task` (observation, action scaling, reward, success) and pass
``gymnasium.utils.env_checker.check_env``; Stable-Baselines3 trains on them unchanged.

Importing this package registers their Gymnasium ids (``gymnasium.make("fkdrl/Reach-v0",
robot="arm4", render_mode="rgb_array")``, :mod:`policies.envs.registration`): one explicit,
idempotent call below, as Gymnasium expects of a package that provides environments.
"""

from policies.envs.fk_env import FKReachEnv, FKReachVecEnv, model_step
from policies.envs.registration import register_envs

register_envs()

__all__ = ["FKReachEnv", "FKReachVecEnv", "model_step", "register_envs"]
