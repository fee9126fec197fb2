"""The calibration wizard's world on the mock robot (a :class:`calibration.wizard.WizardEnv`):
the PyBullet world plays the person. It turns the limp joints, holds the board in front of the
virtual camera, lays the table board down and puts the block on the table, so the whole wizard
runs unattended. Imports pybullet."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.boards import BoardSpec
from calibration.camera import FloatArray
from calibration.handeye import HandEyeSample
from calibration.marker import ToolMarker
from calibration.store import Calibration
from policies.robot import RobotModel, ServoSpec


class MockOperator:
    """Turns the limp joints of the mock robot the way a person would (and says nothing)."""

    def __init__(self, mock: Any, say: Callable[[str], None], step_deg: float = 2.0) -> None:
        self.mock = mock
        self.model: RobotModel = mock.model
        self._say = say
        self.step = math.radians(step_deg)
        self.q = self.model.home_q.copy()

    def say(self, text: str) -> None:
        self._say(f"  (mock) {text}")

    def _put(self, q: npt.NDArray[np.float64]) -> None:
        # The person holds the arm still at q; with the physics not stepping in lock-step
        # mode, the joints stay exactly where they were put.
        self.q = np.asarray(q, dtype=np.float64).copy()
        with self.mock.world_lock:
            self.mock.world.reset_joints(self.q)
            self.mock.world.set_joint_motors(self.mock.joint_targets(), self.model.max_speed,
                                             self.mock.torque_enabled())

    def _path(self, j: int, to: float, sample: Callable[[], None]) -> None:
        start = self.q[j]
        n = max(1, math.ceil(abs(to - start) / self.step))
        for a in np.linspace(start, to, n + 1)[1:]:
            q = self.q.copy()
            q[j] = a
            self._put(q)
            sample()

    def hold_reference_pose(self, q_ref: npt.NDArray[np.float64]) -> None:
        self._put(q_ref)

    def hold_pose(self, q: npt.NDArray[np.float64]) -> None:
        """Move the limp arm to ``q`` (rad) and hold it there."""
        self._put(q)

    def turn_positive(self, joint: int, name: str, sample: Callable[[], None]) -> None:
        upper = self.model.joints[joint].upper
        self._path(joint, min(self.q[joint] + math.radians(25.0), upper - 1e-3), sample)

    def sweep(self, joint: int, name: str, lower: float, upper: float,
              sample: Callable[[], None]) -> None:
        start = self.q[joint]
        self._path(joint, lower, sample)
        self._path(joint, upper, sample)
        self._path(joint, start, sample)

    def park(self) -> None:
        """Out of the camera's way: the arm folded up and turned away from the workspace."""
        q = self.model.home_q.copy()
        q[0] = self.model.joints[0].upper * 0.95
        self._put(q)


class MockEnv:
    """The mock robot (lock-step) and the mock world's virtual camera, with lens distortion
    (:func:`hil.sim.camera.default_virtual_camera`). With ``servo_faults`` the servos have
    random zero offsets and the last one is mounted reversed, so the servo step has something
    to find; without, they are mounted as the robot file says (like the demo's mock robot).
    The tool carries the mock's marker (:func:`hil.sim.camera.mock_tool_marker`).
    ``true_*`` attributes hold what the calibration should recover."""

    def __init__(self, model: RobotModel, protocol: str = "feetech", seed: int = 0,
                 print_fn: Callable[[str], None] = print, *, servo_faults: bool = True,
                 block_placements: int = 10) -> None:
        from hil.mock import FaultConfig, MockRobot
        from hil.sim.camera import default_virtual_camera, mock_tool_marker

        rng = np.random.default_rng(seed)
        n = model.n_joints
        nominal = model.servos
        if servo_faults:
            offsets = tuple(int(v) for v in rng.integers(-300, 301, n))
            flipped = n - 1  # the last servo is mounted the other way round
        else:
            offsets, flipped = (0,) * n, -1
        self.true_servo_map = tuple(
            ServoSpec(s.joint, s.id, s.family, s.model, s.ticks_per_rev,
                      -s.direction if k == flipped else s.direction,
                      (s.zero_ticks + offsets[k]) % s.ticks_per_rev)
            for k, s in enumerate(nominal))
        base_map = tuple(ServoSpec(s.joint, s.id, s.family, s.model, s.ticks_per_rev,
                                   t.direction, s.zero_ticks)
                         for s, t in zip(nominal, self.true_servo_map, strict=True))
        self.mock = MockRobot(model, protocol, realtime=False, timing=False, seed=seed,
                              servo_map=base_map, faults=FaultConfig(zero_offset=offsets))
        self.model = model
        self.protocol = protocol
        self.print = print_fn
        self.rng = rng
        self.block_placements = block_placements
        self.operator = MockOperator(self.mock, self.say)
        self.true_marker = mock_tool_marker(model)
        self.camera = default_virtual_camera(self.mock.world, lock=self.mock.world_lock,
                                             marker=self.true_marker)
        self.true_camera = self.camera.intrinsics
        self.true_T_base_cam = self.camera.T_base_cam
        self._boards: dict[BoardSpec, Any] = {}

    def say(self, text: str) -> None:
        self.print(text)

    def confirm(self, question: str) -> bool:
        return True

    def open_bus(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None = None) -> Any:
        from hil.bus import open_bus

        return open_bus(self.mock.url, self.protocol, model, servo_map)

    def _board(self, board: BoardSpec) -> Any:
        if board not in self._boards:
            far = np.eye(4)
            far[:3, 3] = [0.0, 0.0, -50.0]
            from hil.sim.camera import SimBoard

            self._boards[board] = SimBoard(self.mock.world, board, far, self.mock.world_lock)
        return self._boards[board]

    def _hide_boards(self) -> None:
        for b in self._boards.values():
            b.hide()

    def intrinsics_frames(self, board: BoardSpec) -> Iterator[npt.NDArray[np.uint8]]:
        from hil.sim.camera import random_board_poses

        self.operator.park()
        self._hide_boards()
        sb = self._board(board)
        for T in random_board_poses(self.camera.intrinsics.without_distortion(),
                                    self.camera.T_base_cam, board, 200, self.rng):
            sb.set_pose(T)
            img = self.camera.render()
            for _ in range(3):  # held still for three frames
                yield img
        sb.hide()

    def table_board_frame(self, board: BoardSpec, T_base_board: FloatArray
                          ) -> npt.NDArray[np.uint8]:
        from hil.sim.camera import PAPER_THICKNESS

        self.operator.park()
        self._hide_boards()
        T = np.asarray(T_base_board, dtype=np.float64).copy()
        T[2, 3] += PAPER_THICKNESS
        self._board(board).set_pose(T)
        with self.mock.world_lock:
            self.mock.world.place_block(3.0, 3.0, 0.0)  # far off the table, out of view
        return self.camera.render()

    def check_frame(self, board: BoardSpec, T_base_board: FloatArray) -> npt.NDArray[np.uint8]:
        return self.table_board_frame(board, T_base_board)

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec,
                         servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """The person carries ``board`` on the tool (:func:`hil.sim.camera.tool_board_mount`)
        through poses that keep it in view (:func:`hil.sim.camera.carried_board_poses`);
        the joints are read through the servo bus with ``servo_map``, as on the real arm."""
        from hil.sim.camera import carried_board_poses, tool_board_mount
        from policies.kinematics import fk

        self._hide_boards()
        with self.mock.world_lock:
            self.mock.world.place_block(3.0, 3.0, 0.0)  # far off the table, out of view
        T_ee_board = tool_board_mount()
        sb = self._board(board)
        bus = self.open_bus(model, servo_map)
        try:
            bus.set_torque(False)
            poses = carried_board_poses(model, self.camera.intrinsics, self.camera.T_base_cam,
                                        board, T_ee_board, self.rng)
            for k, q in enumerate(poses):
                self.operator.hold_pose(q)
                sb.set_pose(fk(model, q) @ T_ee_board)
                image = self.camera.render()
                yield HandEyeSample(f"pose{k:02d}", image,
                                    np.asarray(bus.read_joint_positions(), dtype=np.float64))
        finally:
            bus.close()
            sb.hide()
            self.operator.park()

    def marker_samples(self, model: RobotModel, marker: ToolMarker,
                       servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """The person turns the limp arm through poses that show the tool marker to the camera
        (:func:`hil.sim.camera.marker_facing_poses`, chosen with the mount the mock's marker
        truly has, :attr:`true_marker`, as a person sees where they glued it); the joints are
        read through the servo bus with ``servo_map``."""
        from hil.sim.camera import marker_facing_poses

        self._hide_boards()
        with self.mock.world_lock:
            self.mock.world.place_block(3.0, 3.0, 0.0)  # far off the table, out of view
        bus = self.open_bus(model, servo_map)
        try:
            bus.set_torque(False)
            poses = marker_facing_poses(model, self.camera.intrinsics, self.camera.T_base_cam,
                                        self.true_marker, self.rng)
            for k, q in enumerate(poses):
                self.operator.hold_pose(q)
                image = self.camera.render()
                yield HandEyeSample(f"marker{k:02d}", image,
                                    np.asarray(bus.read_joint_positions(), dtype=np.float64))
        finally:
            bus.close()
            self.operator.park()

    def block_check(self, cal: Calibration, model: RobotModel) -> dict[str, Any]:
        """Block localization with the calibration just made, against the simulator's truth."""
        from calibration.localize import locate_block
        from policies.targets import fold_quarter_turn, sample_blocks

        self._hide_boards()
        self.operator.park()
        errs, yaws, found = [], [], 0
        xy, yaw = sample_blocks(model, self.rng, self.block_placements)
        for p, a in zip(xy, yaw, strict=True):
            with self.mock.world_lock:
                self.mock.world.place_block(float(p[0]), float(p[1]), float(a))
            det = locate_block(self.camera.render(), cal, model)
            if det.found:
                found += 1
                errs.append(float(np.linalg.norm(det.xy - p)) * 1000.0)
                yaws.append(abs(math.degrees(float(fold_quarter_turn(det.yaw - a)))))
        return {"placements": len(xy), "found": found,
                "mean_mm": float(np.mean(errs)) if errs else float("nan"),
                "max_mm": float(np.max(errs)) if errs else float("nan"),
                "median_yaw_deg": float(np.median(yaws)) if yaws else float("nan")}

    def close(self) -> None:
        self.mock.close()
