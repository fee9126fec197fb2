"""The PyBullet reach environment by robot name, with an ``rgb_array`` render: what
``gymnasium.make("fkdrl/ReachPyBullet-v0")`` builds (:mod:`policies.envs.registration`).
A module of its own so that registering the ids imports no pybullet."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from policies.envs.pybullet_env import PyBulletReachEnv
from policies.envs.registration import (
    RENDER_FPS,
    RENDER_MODES,
    WorkspaceCamera,
    check_render_mode,
    robot_model,
)
from policies.robot import RobotModel


class PyBulletReachRenderEnv(PyBulletReachEnv):
    """:class:`PyBulletReachEnv` by robot name, with ``render_mode="rgb_array"``: the
    environment's own world seen by :class:`WorkspaceCamera`, the target marked."""

    metadata: dict[str, Any] = {"render_modes": list(RENDER_MODES),  # noqa: RUF012
                                "render_fps": RENDER_FPS}

    def __init__(self, robot: RobotModel | str = "arm4", render_mode: str | None = None,
                 **kwargs: Any) -> None:
        check_render_mode(render_mode)
        super().__init__(robot_model(robot), **kwargs)
        self.render_mode = render_mode
        self._camera: WorkspaceCamera | None = None

    def render(self) -> npt.NDArray[np.uint8] | None:
        if self.render_mode is None:
            return None
        if self._camera is None:
            self._camera = WorkspaceCamera(self.task.model, self.world.client)
        return self._camera.render(self._goal[:3])
