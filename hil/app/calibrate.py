"""The calibration wizard as an object: :func:`calibration.wizard.run_wizard` on its own thread,
with its messages, the frames it looks at and the state of its steps, and a stop.

The wizard meets the world through a :class:`~calibration.wizard.WizardEnv`;
:class:`ObservedWizardEnv` wraps the one given (the mock's, :class:`hil.sim.wizard_mock.MockEnv`,
or a hardware one) and shows observers what passes through it: every message as an event,
every frame it hands the wizard in a :class:`~hil.app.events.LatestSlot` (with the board the
wizard looks for in it), and the corners of each view the intrinsics step kept, for the
coverage of the image. The steps' state is the calibration file's own (the wizard writes it
after every step). :meth:`CalibrationSession.stop` ends the wizard at its next frame or
question, before the step in progress is saved.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.boards import BoardSpec
from calibration.wizard import WizardEnv, WizardError, WizardOptions, run_wizard
from hil.app.events import EventLog, LatestSlot
from policies.robot import RobotModel

log = logging.getLogger("hil.app")

MESSAGES_KEPT = 200
KEPT_VIEW = "captured view "
"""How the wizard's intrinsics step says it kept the frame it was just given
(:func:`calibration.intrinsics.capture_views`' message)."""


@dataclass(frozen=True)
class WizardFrame:
    """A frame the wizard was given (BGR), its number, and the board it looks for there."""

    seq: int
    image: Any
    board: BoardSpec | None
    step: str


class WizardStopped(WizardError):
    """The wizard was stopped from outside (the page's Stop)."""


class ObservedWizardEnv:
    """A :class:`~calibration.wizard.WizardEnv` that shows what passes through it (see the
    module docstring) and answers the wizard's questions with yes (the person started the
    steps from the page)."""

    def __init__(self, inner: WizardEnv, events: EventLog, stop: threading.Event) -> None:
        self.inner = inner
        self.events = events
        self.stop = stop
        self.latest: LatestSlot[WizardFrame] = LatestSlot()
        self.messages: list[str] = []
        self.kept_points: list[Any] = []
        self.image_size: tuple[int, int] | None = None
        self.step = ""
        self._seq = itertools.count(1)

    # -- what the wizard calls ---------------------------------------------------------------

    def __getattr__(self, name: str) -> Any:  # operator, and what a hardware env adds
        return getattr(self.inner, name)

    def say(self, text: str) -> None:
        self.note(text)
        if text.strip().startswith(KEPT_VIEW):
            self._keep_last_view()

    def note(self, text: str) -> None:
        """A message of the wizard or of the env's own (the mock's person)."""
        self.messages.append(text)
        del self.messages[:-MESSAGES_KEPT]
        if text.startswith("[") and "]" in text:  # "[2/5] intrinsics ..."
            self.step = text.split("]", 1)[1].split(":")[0].strip()
        self.events.publish("say", {"text": text, "step": self.step})

    def confirm(self, question: str) -> bool:
        self._check_stop()
        self.note(f"{question} yes")
        return True

    def open_bus(self, model: RobotModel, servo_map: Sequence[Any] | None = None) -> Any:
        self._check_stop()
        return self.inner.open_bus(model, servo_map)

    def intrinsics_frames(self, board: BoardSpec) -> Iterator[Any]:
        for image in self.inner.intrinsics_frames(board):
            self._check_stop()
            self._show(image, board)
            yield image

    def table_board_frame(self, board: BoardSpec, T_base_board: Any) -> Any:
        self._check_stop()
        return self._show(self.inner.table_board_frame(board, T_base_board), board)

    def check_frame(self, board: BoardSpec, T_base_board: Any) -> Any:
        self._check_stop()
        return self._show(self.inner.check_frame(board, T_base_board), board)

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec, poses: Any) -> Any:
        self._check_stop()
        return self.inner.hand_eye_samples(model, board, poses)

    def marker_samples(self, model: RobotModel, marker: Any, poses: Any) -> Any:
        self._check_stop()
        return self.inner.marker_samples(model, marker, poses)

    def close(self) -> None:
        self.inner.close()

    # -- the tap -----------------------------------------------------------------------------

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise WizardStopped("stopped from the page")

    def _show(self, image: Any, board: BoardSpec | None) -> Any:
        self.latest.put(WizardFrame(next(self._seq), image, board, self.step))
        return image

    def _keep_last_view(self) -> None:
        """The frame just given was kept as an intrinsics view: its corners, for coverage."""
        from calibration.intrinsics import detect_board

        frame = self.latest.get()
        if frame is None or frame.board is None:
            return
        view = detect_board(frame.image, frame.board)
        if view is not None:
            self.kept_points.append(view.image_points)
            self.image_size = view.image_size

    def coverage(self) -> dict[str, Any] | None:
        """The image cells the kept views' corners cover (rows x cols counts, fraction)."""
        from calibration.intrinsics import coverage_of

        points, size = list(self.kept_points), self.image_size
        if not points or size is None:
            return None
        cov = coverage_of(points, size)
        return {"views": len(points), "grid": cov.grid.tolist(), "fraction": cov.fraction,
                "warnings": cov.warnings()}


EnvFactory = Callable[[Callable[[str], None]], WizardEnv]
"""Builds the wizard's env, given where its own messages go (the mock's person talks)."""


class CalibrationSession:
    """One run of the wizard for ``model`` into ``out`` (see the module docstring)."""

    def __init__(self, model: RobotModel, out: Path, make_env: EnvFactory,
                 options: WizardOptions, *, events: EventLog | None = None) -> None:
        self.model = model
        self.out = Path(out)
        self.make_env = make_env
        self.options = options
        self.events = events or EventLog()
        self._stop = threading.Event()
        self.env: ObservedWizardEnv | None = None
        self.state = "idle"
        self.error: str | None = None
        self._thread: threading.Thread | None = None
        self._started_at: float | None = None

    def start(self) -> None:
        if self._thread is not None:
            raise WizardError("this wizard was already started")
        self._set_state("running")
        self._started_at = time.monotonic()
        self._thread = threading.Thread(target=self._main, name="fkdrl-wizard", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
        return self.ended

    @property
    def ended(self) -> bool:
        return self.state in ("done", "stopped", "failed")

    def _set_state(self, state: str) -> None:
        self.state = state
        self.events.publish("wizard_state", {"state": state, "error": self.error})

    def _main(self) -> None:
        env: ObservedWizardEnv | None = None

        def person(text: str) -> None:  # the env's own messages (the mock's person)
            if env is not None:
                env.note(text)

        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            inner = self.make_env(person)
            env = self.env = ObservedWizardEnv(inner, self.events, self._stop)
            try:
                run_wizard(self.model, self.out, env, self.options)
            finally:
                env.close()
            state = "done"
        except WizardStopped as err:
            self.error, state = str(err), "stopped"
        except Exception as err:  # the wizard's refusal, or a bug: said on the page
            log.exception("the wizard failed")
            self.error, state = f"{type(err).__name__}: {err}", "failed"
        self._set_state(state)

    def _saved(self) -> dict[str, Any]:
        """The calibration file as the wizard last wrote it (``{}`` before the first step)."""
        try:
            saved = json.loads(self.out.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return saved if isinstance(saved, dict) else {}

    def intrinsics(self) -> dict[str, Any] | None:
        """The intrinsics step's figures once done: RMS (px), each view's reprojection error
        (px, by view name) and the views it rejected as outliers."""
        camera = self._saved().get("camera")
        report = camera.get("report") if isinstance(camera, dict) else None
        if not isinstance(report, dict):
            return None
        return {k: report.get(k) for k in ("rms_px", "views_used", "views_rejected")}

    def steps(self) -> dict[str, str]:
        """Each step's state as the calibration file says (``pending`` before the file)."""
        from calibration.store import STEPS

        steps = dict.fromkeys(STEPS, "pending")
        saved = self._saved().get("steps")
        if not isinstance(saved, dict):
            saved = {}
        steps.update({k: str(v) for k, v in saved.items() if k in steps})
        if self.env is not None and not self.ended and self.env.step in steps \
                and steps[self.env.step] != "done":
            steps[self.env.step] = "running"
        return steps

    def status(self) -> dict[str, Any]:
        env = self.env
        frame = None if env is None else env.latest.get()
        return {"state": self.state, "error": self.error, "robot": self.model.name,
                "calibration": str(self.out), "steps": self.steps(),
                "step": None if env is None else env.step,
                "messages": [] if env is None else env.messages[-40:],
                "frame_seq": None if frame is None else frame.seq,
                "coverage": None if env is None else env.coverage(),
                "intrinsics": self.intrinsics(),
                "views_wanted": self.options.intrinsics_views,
                "elapsed_s": None if self._started_at is None else
                time.monotonic() - self._started_at}


def draw_wizard_view(frame: WizardFrame) -> Any:
    """A copy of the frame with the board the wizard looks for drawn where it is detected
    (its corners, in order), or a band saying it is not seen."""
    import cv2

    from calibration.intrinsics import detect_board

    img = np.ascontiguousarray(frame.image).copy()
    view = None if frame.board is None else detect_board(frame.image, frame.board)
    if view is not None and frame.board is not None:
        pts = view.image_points.reshape(-1, 1, 2).astype(np.float32)
        if frame.board.kind == "chessboard":
            cv2.drawChessboardCorners(img, (frame.board.cols, frame.board.rows), pts, True)
        else:
            for p in pts[:, 0]:
                cv2.circle(img, (round(float(p[0])), round(float(p[1]))), 3, (0, 200, 0), -1)
    text = f"{frame.step}: " + (f"board seen, {len(view.image_points)} corners"
                                if view is not None else "no board seen")
    band = np.full((28, img.shape[1], 3), 255, dtype=np.uint8)
    cv2.putText(band, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    return np.vstack([img, band])


class WizardController:
    """Starts :class:`CalibrationSession` s, one at a time, each writing a new calibration file
    under ``root`` (``calibration-ROBOT-YYYYmmdd-HHMMSS.json``)."""

    def __init__(self, model: RobotModel, make_env: EnvFactory, root: Path) -> None:
        self.model = model
        self.make_env = make_env
        self.root = Path(root)
        self.session: CalibrationSession | None = None
        self.events = EventLog()
        self._lock = threading.Lock()

    def start(self, steps: Sequence[str] | None = None, views: int = 15) -> CalibrationSession:
        """The wizard's ``steps`` (all when ``None``), ``views`` intrinsics views;
        :class:`WizardError` while one is running, ``ValueError`` for a bad step or count."""
        from calibration.store import STEPS

        with self._lock:
            if self.session is not None and not self.session.ended:
                raise WizardError("the wizard is running: stop it first")
            chosen = list(STEPS) if steps is None else list(steps)
            unknown = sorted(set(chosen) - set(STEPS))
            if unknown or not chosen:
                raise ValueError(f"unknown steps {unknown}; the steps are {', '.join(STEPS)}"
                                 if unknown else "choose at least one step")
            if not 4 <= views <= 100:
                raise ValueError(f"views must be in [4, 100], got {views}")
            options = WizardOptions(intrinsics_views=views, fresh=True,
                                    skip=frozenset(STEPS) - set(chosen))
            stem = f"calibration-{self.model.name}-{time.strftime('%Y%m%d-%H%M%S')}"
            out, n = self.root / f"{stem}.json", 1
            while out.exists():
                n += 1
                out = self.root / f"{stem}-{n}.json"
            session = CalibrationSession(self.model, out, self.make_env, options,
                                         events=self.events)
            session.start()
            self.session = session
            return session

    def stop(self) -> bool:
        session = self.session
        if session is None or session.ended:
            return False
        session.stop()
        return True

    def shutdown(self, timeout: float = 30.0) -> None:
        if self.session is not None:
            self.session.stop()
            self.session.join(timeout)

    def status(self) -> dict[str, Any]:
        from calibration.store import STEPS

        if self.session is None:
            return {"state": "idle", "robot": self.model.name, "steps": dict.fromkeys(
                STEPS, "pending"), "messages": [], "frame_seq": None, "coverage": None}
        return self.session.status()
