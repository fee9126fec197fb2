"""The calibration wizard's world on real hardware: a servo bus, a camera and a person at the
terminal (a :class:`calibration.wizard.WizardEnv`), or at the page (``input_fn`` and
``operator`` from :mod:`hil.app.calibrate_person`)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.boards import BoardSpec
from calibration.camera import FloatArray
from calibration.handeye import HandEyeSample
from calibration.intrinsics import detect_board
from calibration.marker import ToolMarker
from calibration.servos import Operator
from calibration.wizard import WizardError
from policies.robot import RobotModel, ServoSpec

STILL_TOLERANCE_DEG = 0.5
"""Largest change of a joint reading while a hand-eye view is taken."""


class HardwareEnv:
    """A real bus on ``port`` (``protocol``), a camera from ``camera`` (see
    :func:`hil.camera.open_source`) and a person: at the terminal by default; ``input_fn``
    asks them a question and returns their answer, ``operator`` guides the servo step
    (default: the terminal's, :class:`calibration.servos.TerminalOperator`). ``baud``: the
    bus's baud rate (default the family's usual one)."""

    def __init__(self, port: str | None, protocol: str, camera: str | None,
                 input_fn: Callable[[str], str] = input,
                 print_fn: Callable[[str], None] = print,
                 operator: Operator | None = None, baud: int | None = None) -> None:
        from calibration.servos import TerminalOperator

        self.port, self.protocol, self.camera, self.baud = port, protocol, camera, baud
        self.input, self.print = input_fn, print_fn
        self.operator: Operator = operator or TerminalOperator(input_fn=input_fn,
                                                               print_fn=print_fn)
        self._source: Any = None

    def say(self, text: str) -> None:
        self.print(text)

    def confirm(self, question: str) -> bool:
        answer = self.input(f"{question} [Y/n] ").strip().lower()
        return answer in ("", "y", "yes")

    def open_bus(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None = None) -> Any:
        from hil.bus import open_bus
        from hil.bus.config import BusConfig

        if not self.port:
            raise WizardError("the servo step needs --port (or skip it with --skip servos)")
        config = None if self.baud is None else BusConfig(baudrate=self.baud)
        return open_bus(self.port, self.protocol, model, servo_map, config)

    def _frames(self) -> Iterator[npt.NDArray[np.uint8]]:
        from hil.camera import open_source

        if not self.camera:
            raise WizardError("camera steps need --camera (or skip them)")
        if self._source is None:
            self._source = open_source(self.camera)
        misses = 0
        while misses < 100:
            frame = self._source.read()
            misses = 0 if frame is not None else misses + 1
            if frame is not None:
                yield frame
        raise WizardError(f"camera {self.camera!r} stopped giving frames")

    def preview_frame(self) -> npt.NDArray[np.uint8] | None:
        """A frame of the camera now, to show the person while they answer a question (at
        the page); ``None`` without a camera or when it gave none this time."""
        from hil.camera import open_source

        if not self.camera:
            return None
        if self._source is None:
            self._source = open_source(self.camera)
        frame: npt.NDArray[np.uint8] | None = self._source.read()
        return frame

    def intrinsics_frames(self, board: BoardSpec) -> Iterable[npt.NDArray[np.uint8]]:
        return self._frames()

    def _board_frame(self, board: BoardSpec, tries: int = 100) -> npt.NDArray[np.uint8]:
        for k, frame in enumerate(self._frames()):
            if detect_board(frame, board) is not None or k >= tries:
                return frame
        raise WizardError("camera stopped")

    def table_board_frame(self, board: BoardSpec, T_base_board: FloatArray
                          ) -> npt.NDArray[np.uint8]:
        o = T_base_board[:3, 3]
        ax = T_base_board[:3, 0]
        self.input(f"Lay the {board.kind} board face up with its origin corner at x={o[0]:.3f}, "
                   f"y={o[1]:.3f} m and its x axis towards ({ax[0]:+.2f}, {ax[1]:+.2f}) in the "
                   "base frame (see docs/calibration.md), then press Enter ")
        return self._board_frame(board)

    def check_frame(self, board: BoardSpec, T_base_board: FloatArray) -> npt.NDArray[np.uint8]:
        self.input("Leave (or put back) the table board where it was, then press Enter ")
        return self._board_frame(board)

    def _fresh_frame(self, flush: int = 5) -> npt.NDArray[np.uint8]:
        """A frame taken now: cameras queue a few frames, so the oldest ones are dropped."""
        frames = self._frames()
        frame = next(frames)
        for _ in range(flush):
            frame = next(frames)
        return frame

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec,
                         servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """Torque off; at each Enter, a fresh frame and the joint readings (read before and
        after the frame: a pose whose readings differ by more than
        :data:`STILL_TOLERANCE_DEG` was not held still and is taken again). Ends on ``done``."""
        return self._limp_samples(model, servo_map, "pose",
                                  "Torque is off: move the arm by hand (the board fixed to the "
                                  "tool) so that the camera sees the whole board, and hold it "
                                  "still.")

    def marker_samples(self, model: RobotModel, marker: ToolMarker,
                       servo_map: Sequence[ServoSpec] | None) -> Iterator[HandEyeSample]:
        """As :meth:`hand_eye_samples`, showing the tool marker instead of a board."""
        return self._limp_samples(model, servo_map, "marker",
                                  f"Torque is off: move the arm by hand so that the camera sees "
                                  f"the marker (id {marker.id}) on the tool, face on or tilted "
                                  "up to 60 degrees, and hold it still.")

    def _limp_samples(self, model: RobotModel, servo_map: Sequence[ServoSpec] | None,
                      prefix: str, intro: str) -> Iterator[HandEyeSample]:
        bus = self.open_bus(model, servo_map)
        try:
            bus.set_torque(False)
            self.print(intro)
            k = 0
            while True:
                answer = self.input(f"pose {k + 1}: press Enter to take it, or type done ")
                if answer.strip().lower() in ("done", "d", "q", "quit"):
                    return
                q0 = np.asarray(bus.read_joint_positions(), dtype=np.float64)
                frame = self._fresh_frame()
                q1 = np.asarray(bus.read_joint_positions(), dtype=np.float64)
                moved = float(np.degrees(np.max(np.abs(q1 - q0))))
                if moved > STILL_TOLERANCE_DEG:
                    self.print(f"  the arm moved {moved:.1f} deg while the view was taken: "
                               "hold it still and press Enter again")
                    continue
                yield HandEyeSample(f"{prefix}{k:02d}", frame, (q0 + q1) / 2.0)
                k += 1
        finally:
            bus.close()

    def close(self) -> None:
        if self._source is not None:
            self._source.close()
