"""Gymnasium ids for the reach environments, with an ``rgb_array`` render.

::

    import gymnasium as gym
    import policies.envs  # registers the ids below (register_envs)

    env = gym.make("fkdrl/Reach-v0", robot="arm4", render_mode="rgb_array")
    env = gym.make("fkdrl/ReachPyBullet-arm7-v0")
    env = gym.make("policies.envs:fkdrl/Reach-v0")  # imports the module itself

=====================================  ===========================================================
``fkdrl/Reach-v0``                     the FK model (:class:`~policies.envs.fk_env.FKReachEnv`);
                                       ``robot`` a built-in name, a robot YAML or a RobotModel
``fkdrl/ReachPyBullet-v0``             the PyBullet world
                                       (:class:`~policies.envs.pybullet_env.PyBulletReachEnv`)
``fkdrl/Reach-ROBOT-v0``,              the same for each built-in robot (``arm4``, ``arm7``)
``fkdrl/ReachPyBullet-ROBOT-v0``
=====================================  ===========================================================

Other keyword arguments go to the environment (``config=TaskConfig(...)``; for PyBullet
``realism="worn"``, ``block_collision=True``, ...). The environments end their own episodes
(``truncated`` after the task's ``max_steps``), so no time limit is added.

``render_mode="rgb_array"``: ``render()`` returns ``(H, W, 3)`` uint8 RGB from a fixed camera
looking at the arm and its workspace from the front-right, above the table, with the target position marked
by a green sphere. The PyBullet environment draws its own world; the FK environment poses the
arm in a PyBullet world kept for drawing only (so rendering it needs the ``sim`` extra, and it
costs nothing when not asked for).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from policies.envs.fk_env import FKReachEnv
from policies.kinematics import frame_positions
from policies.robot import RobotModel, builtin_robots, load_robot

RENDER_MODES = ("rgb_array",)
RENDER_SIZE = (480, 360)
"""Width and height (px) of a rendered frame."""
RENDER_FPS = 4
"""Frames per second a video of one frame per MDP step plays at (episodes are 16 steps)."""

ENV_IDS = ("fkdrl/Reach-v0", "fkdrl/ReachPyBullet-v0")
"""The robot-generic ids (``robot=`` keyword, default arm4)."""


def robot_model(robot: RobotModel | str) -> RobotModel:
    """``robot`` as a model: a built-in name or a robot YAML path is loaded."""
    return robot if isinstance(robot, RobotModel) else load_robot(robot)


class WorkspaceCamera:
    """A fixed pinhole camera over ``model``'s workspace in a PyBullet client, drawing a
    visual-only marker (no collision shape: the physics never sees it) at the target."""

    def __init__(self, model: RobotModel, client: int) -> None:
        import pybullet as pb

        self.client = client
        ws = model.workspace
        # The arm's size: its frames' farthest distance from the base, at home and stretched.
        size = max(float(np.max(np.linalg.norm(frame_positions(model, q), axis=-1)))
                   for q in (model.home_q, np.zeros(model.n_joints)))
        look_at = np.array([0.5 * np.mean(ws.x), 0.5 * np.mean(ws.y),
                            model.table_height + 0.3 * size])
        # Front-right and above, looking between the base and the workspace: the arm and the
        # targets in one view.
        eye = look_at + np.array([1.0, -1.4, 0.9]) * size
        w, h = RENDER_SIZE
        self.view = pb.computeViewMatrix(eye.tolist(), look_at.tolist(), [0, 0, 1])
        self.projection = pb.computeProjectionMatrixFOV(fov=45, aspect=w / h, nearVal=0.01,
                                                        farVal=10.0)
        shape = pb.createVisualShape(pb.GEOM_SPHERE, radius=0.012, rgbaColor=[0.1, 0.8, 0.2, 1],
                                     physicsClientId=client)
        self.marker = pb.createMultiBody(baseMass=0, baseVisualShapeIndex=shape,
                                         baseCollisionShapeIndex=-1,
                                         basePosition=[0, 0, -10], physicsClientId=client)

    def render(self, target_position: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        import pybullet as pb

        pb.resetBasePositionAndOrientation(self.marker, np.asarray(target_position).tolist(),
                                           [0, 0, 0, 1], physicsClientId=self.client)
        w, h = RENDER_SIZE
        _, _, rgba, _, _ = pb.getCameraImage(w, h, self.view, self.projection,
                                             renderer=pb.ER_TINY_RENDERER,
                                             physicsClientId=self.client)
        image = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)
        return np.ascontiguousarray(image[..., :3])


class FKReachRenderEnv(FKReachEnv):
    """:class:`FKReachEnv` by robot name, with ``render_mode="rgb_array"``."""

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES),  # noqa: RUF012
                                "render_fps": RENDER_FPS}

    def __init__(self, robot: RobotModel | str = "arm4", render_mode: str | None = None,
                 **kwargs: Any) -> None:
        check_render_mode(render_mode)
        super().__init__(robot_model(robot), **kwargs)
        self.render_mode = render_mode
        self._world: Any = None
        self._camera: WorkspaceCamera | None = None

    def render(self) -> npt.NDArray[np.uint8] | None:
        if self.render_mode is None:
            return None
        from policies.world import SimWorld

        if self._world is None:
            self._world = SimWorld(self.task.model)
            self._world.place_block(100.0, 100.0, 0.0)  # out of view: the FK task has none
            self._camera = WorkspaceCamera(self.task.model, self._world.client)
        assert self._camera is not None
        n = self.task.n
        self._world.reset_joints(self._obs[:n])
        return self._camera.render(self._obs[n + 6:n + 9])

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None
        super().close()


def make_fk(**kwargs: Any) -> FKReachRenderEnv:
    """Entry point of ``fkdrl/Reach-*``."""
    return FKReachRenderEnv(**kwargs)


def make_pybullet(**kwargs: Any) -> Any:
    """Entry point of ``fkdrl/ReachPyBullet-*`` (imports pybullet only now):
    :class:`policies.envs.pybullet_render.PyBulletReachRenderEnv`."""
    from policies.envs.pybullet_render import PyBulletReachRenderEnv

    return PyBulletReachRenderEnv(**kwargs)


def check_render_mode(render_mode: str | None) -> None:
    """Refuse a render mode the environments do not have, naming those they have."""
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"render_mode must be one of {list(RENDER_MODES)} or None, got "
                         f"{render_mode!r}")


def env_ids() -> list[str]:
    """Every id :func:`register_envs` registers."""
    ids = list(ENV_IDS)
    for name in builtin_robots():
        ids += [f"fkdrl/Reach-{name}-v0", f"fkdrl/ReachPyBullet-{name}-v0"]
    return ids


def register_envs() -> None:
    """Register the ids of the module docstring with Gymnasium (again: a no-op)."""
    import gymnasium

    here = __name__
    specs: dict[str, tuple[str, dict[str, str]]] = {
        "fkdrl/Reach-v0": (f"{here}:make_fk", {}),
        "fkdrl/ReachPyBullet-v0": (f"{here}:make_pybullet", {})}
    for name in builtin_robots():
        specs[f"fkdrl/Reach-{name}-v0"] = (f"{here}:make_fk", {"robot": name})
        specs[f"fkdrl/ReachPyBullet-{name}-v0"] = (f"{here}:make_pybullet", {"robot": name})
    for env_id, (entry, kwargs) in specs.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry, kwargs=kwargs)


__all__ = [
    "ENV_IDS",
    "FKReachRenderEnv",
    "WorkspaceCamera",
    "check_render_mode",
    "env_ids",
    "make_fk",
    "make_pybullet",
    "register_envs",
    "robot_model",
]
