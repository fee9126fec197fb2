"""The calibration wizard as an object: :func:`calibration.wizard.run_wizard` on its own thread,
with its messages, the frames it looks at and the state of its steps, and a stop; and the
same wizard run in the caller's thread for the command line (:func:`run_wizard_here`).

The wizard meets the world through a :class:`~calibration.wizard.WizardEnv`;
:class:`WizardTap` wraps the one given (the mock's, :class:`hil.sim.wizard_mock.MockEnv`, or
the hardware one, :class:`hil.wizard_hardware.HardwareEnv`) and keeps what passes through it:
every frame it hands the wizard in a :class:`~hil.app.events.LatestSlot` (with the board or
marker the wizard looks for in it), the corners of each view the intrinsics step kept (the
coverage of the image), each view a step takes (:class:`~hil.app.calibrate_views.ViewAlbum`:
saved with its detections drawn once the step is saved), and the joint readings of the bus
it opens (:class:`~hil.app.calibrate_person.LiveJoints`). :class:`ObservedWizardEnv`, the
page's, also publishes every message as an event, answers the wizard's "run this step?" with
yes (the person chose the steps on the page) and stops. The steps' state is the calibration
file's own (the wizard writes it after every step). :meth:`CalibrationSession.stop` ends the
wizard at its next frame or question, before the step in progress is saved.
"""

from __future__ import annotations

import itertools
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from calibration.boards import BoardSpec
from calibration.marker import ToolMarker
from calibration.wizard import WizardEnv, WizardError, WizardOptions, run_wizard
from hil.app.calibrate_person import LiveJoints, PagePerson, TappedBus, WizardStopped
from hil.app.calibrate_views import (
    Dropped,
    ViewAlbum,
    draw_marks,
    drop,
    poses_status,
    with_label,
)
from hil.app.events import EventLog, LatestSlot
from policies.robot import RobotModel

__all__ = ["CalibrationSession", "ObservedWizardEnv", "WizardController", "WizardFrame",
           "WizardStopped", "WizardTap", "draw_wizard_view", "hardware_wizard", "mock_wizard",
           "run_wizard_here"]

log = logging.getLogger("hil.app")

MESSAGES_KEPT = 200
KEPT_VIEW = "captured view "
"""How the wizard's intrinsics step says it kept the frame it was just given
(:func:`calibration.intrinsics.capture_views`' message)."""
STEP_SAVED = ": done, saved to "
"""How the wizard says a step's result is in the file (``[2/5] intrinsics: done, saved to
F``, :func:`calibration.wizard.run_wizard`)."""


@dataclass(frozen=True)
class WizardFrame:
    """A frame the wizard was given (BGR), its number, and the board (or tool marker) it
    looks for there."""

    seq: int
    image: Any
    board: BoardSpec | None
    step: str
    marker: ToolMarker | None = None


class WizardTap:
    """A :class:`~calibration.wizard.WizardEnv` that passes everything to ``inner`` and keeps
    what passes through it (see the module docstring). Its messages and questions go to
    ``inner`` (the terminal); ``stop``, once set, ends the wizard at its next frame or
    question with :class:`WizardStopped`."""

    def __init__(self, inner: WizardEnv, album: ViewAlbum | None = None,
                 stop: threading.Event | None = None, live: LiveJoints | None = None) -> None:
        self.inner = inner
        self.album = album
        self.stop = stop or threading.Event()
        self.live = live or LiveJoints()
        self.latest: LatestSlot[WizardFrame] = LatestSlot()
        self.kept_points: list[Any] = []
        self.image_size: tuple[int, int] | None = None
        self.step = ""
        self._seq = itertools.count(1)
        self._intrinsics_frame = ""  # capture_views' name of the frame given last
        self._looking_for: tuple[BoardSpec | None, ToolMarker | None] = (None, None)

    # -- what the wizard calls ---------------------------------------------------------------

    def __getattr__(self, name: str) -> Any:  # operator, and what an env adds (block_check)
        return getattr(self.inner, name)

    def say(self, text: str) -> None:
        self.inner.say(text)
        self.track(text)

    def track(self, text: str) -> None:
        """Follow the wizard through its messages: the step it is in, the view it kept, the
        step it saved."""
        if text.startswith("[") and "]" in text:  # "[2/5] intrinsics ..."
            rest = text.split("]", 1)[1]
            self.step = rest.split(":")[0].strip()
            if self.album is not None:
                if rest.strip() == self.step:  # "[2/5] intrinsics": the step begins
                    self.album.forget(self.step)
                elif STEP_SAVED in text:
                    self.album.step_saved(self.step)
        if text.strip().startswith(KEPT_VIEW):
            self._keep_last_view()

    def confirm(self, question: str) -> bool:
        self._check_stop()
        return self.inner.confirm(question)

    def open_bus(self, model: RobotModel, servo_map: Sequence[Any] | None = None) -> Any:
        self._check_stop()
        return TappedBus(self.inner.open_bus(model, servo_map), self.live)

    def intrinsics_frames(self, board: BoardSpec) -> Iterator[Any]:
        # capture_views names the k-th frame it is given "frame%05d" (from 1).
        for k, image in enumerate(self.inner.intrinsics_frames(board), 1):
            self._check_stop()
            self._intrinsics_frame = f"frame{k:05d}"
            self._show(image, board)
            yield image

    def table_board_frame(self, board: BoardSpec, T_base_board: Any) -> Any:
        self._check_stop()
        self._looking_for = (board, None)
        image = self.inner.table_board_frame(board, T_base_board)
        # The extrinsics step's view is "table"; the check lays the board too after hand-eye.
        self._take("table" if self.step == "extrinsics" else "check", image, board)
        return self._show(image, board)

    def check_frame(self, board: BoardSpec, T_base_board: Any) -> Any:
        self._check_stop()
        self._looking_for = (board, None)
        image = self.inner.check_frame(board, T_base_board)
        self._take("check", image, board)
        return self._show(image, board)

    def hand_eye_samples(self, model: RobotModel, board: BoardSpec, poses: Any) -> Any:
        self._check_stop()
        self._looking_for = (board, None)
        return self._samples(self.inner.hand_eye_samples(model, board, poses), board, None)

    def marker_samples(self, model: RobotModel, marker: Any, poses: Any) -> Any:
        self._check_stop()
        self._looking_for = (None, marker)
        return self._samples(self.inner.marker_samples(model, marker, poses), None, marker)

    def close(self) -> None:
        self.inner.close()

    def preview(self) -> None:
        """Show a frame of the camera now, with what the step looks for drawn, while the
        person answers a question (an env that has a camera to look through:
        :meth:`hil.wizard_hardware.HardwareEnv.preview_frame`). On the wizard's thread."""
        grab = getattr(self.inner, "preview_frame", None)
        image = None if grab is None else grab()
        if image is not None:
            self._show(image, *self._looking_for)

    # -- the tap -----------------------------------------------------------------------------

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise WizardStopped("stopped from the page")

    def _samples(self, source: Any, board: BoardSpec | None, marker: ToolMarker | None
                 ) -> Iterator[Any]:
        """The samples of ``source`` (hand-eye or marker views), each shown and taken."""
        it = iter(source)
        try:
            for s in it:
                self._check_stop()
                self._take(s.name, s.image, board, marker, q=s.q)
                self._show(s.image, board, marker)
                yield s
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()  # the bus it opened is closed now, not when collected

    def _take(self, name: str, image: Any, board: BoardSpec | None,
              marker: ToolMarker | None = None, corners: Any = None, q: Any = None) -> None:
        if self.album is not None and self.step:
            self.album.take(self.step, name, image, board=board, marker=marker,
                            corners=corners, q=q)

    def _show(self, image: Any, board: BoardSpec | None, marker: ToolMarker | None = None
              ) -> Any:
        self.latest.put(WizardFrame(next(self._seq), image, board, self.step, marker))
        return image

    def _keep_last_view(self) -> None:
        """The frame just given was kept as an intrinsics view: its corners, for coverage,
        and the frame, for its picture."""
        from calibration.intrinsics import detect_board

        frame = self.latest.get()
        if frame is None or frame.board is None:
            return
        view = detect_board(frame.image, frame.board, self._intrinsics_frame)
        self._take(self._intrinsics_frame, frame.image, frame.board, corners=view)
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


class ObservedWizardEnv(WizardTap):
    """The page's :class:`WizardTap`: every message (the wizard's and the env's own) an event
    and kept for the page, the wizard's "run this step?" answered yes."""

    def __init__(self, inner: WizardEnv, events: EventLog, stop: threading.Event,
                 album: ViewAlbum | None = None, live: LiveJoints | None = None) -> None:
        super().__init__(inner, album, stop, live)
        self.events = events
        self.messages: list[str] = []

    def say(self, text: str) -> None:
        self.note(text)

    def note(self, text: str) -> None:
        """A message of the wizard or of the env's own (the mock's person, the prompts)."""
        self.messages.append(text)
        del self.messages[:-MESSAGES_KEPT]
        self.track(text)
        self.events.publish("say", {"text": text, "step": self.step})

    def confirm(self, question: str) -> bool:
        self._check_stop()
        self.note(f"{question} yes")
        return True


def run_wizard_here(model: RobotModel, out: Path, env: WizardEnv, options: WizardOptions
                    ) -> tuple[Any, ViewAlbum]:
    """The wizard in this thread, talking to the person through ``env`` (the terminal), the
    views of each step saved with their detections drawn (:class:`ViewAlbum`); the
    calibration as saved and the album. ``env`` is closed at the end."""
    album = ViewAlbum(Path(out), model)
    if options.fresh or not Path(out).exists():
        album.clear()
    tap = WizardTap(env, album)
    try:
        cal = run_wizard(model, out, tap, options)
    finally:
        tap.close()
    return cal, album


EnvFactory = Callable[[Callable[[str], None]], WizardEnv]
"""Builds the wizard's env, given where its own messages go (the mock's person talks)."""


class CalibrationSession:
    """One run of the wizard for ``model`` into ``out`` (see the module docstring).
    ``person``: the person at the page whom a hardware env asks (``make_env`` gives it
    their :meth:`~hil.app.calibrate_person.PagePerson.ask`); ``None`` on the mock, whose
    world plays the person."""

    def __init__(self, model: RobotModel, out: Path, make_env: EnvFactory,
                 options: WizardOptions, *, events: EventLog | None = None,
                 person: PagePerson | None = None) -> None:
        self.model = model
        self.out = Path(out)
        self.make_env = make_env
        self.options = options
        self.events = events or EventLog()
        self._stop = threading.Event()
        self.person = person
        self.live = person.live if person is not None else LiveJoints()
        self.album = ViewAlbum(self.out, model)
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
        if self.person is not None:
            self.person.wake()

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

        if self.person is not None:
            self.person.stop, self.person.say = self._stop, person
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            if self.options.fresh or not self.out.exists():
                self.album.clear()
            inner = self.make_env(person)
            env = self.env = ObservedWizardEnv(inner, self.events, self._stop, self.album,
                                               self.live)
            if self.person is not None:
                self.person.idle = env.preview  # the camera live while the person answers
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

    def poses(self) -> dict[str, Any]:
        """The poses of the hand-eye extrinsics and of the marker step, each with its error
        (px), once done (:func:`~hil.app.calibrate_views.poses_status`; ``None`` for a step
        without such poses)."""
        saved = self._saved()
        return {step: poses_status(step, saved) for step in ("extrinsics", "marker")}

    def rests_on(self) -> dict[str, list[str]]:
        """The steps each step's result in the file was measured through (a stale step rests
        on one done again since, :func:`calibration.wizard.rests_on`)."""
        from calibration.store import STEPS, CalibrationFileError, load_calibration
        from calibration.wizard import rests_on

        try:
            cal = load_calibration(self.out, self.model)
        except (CalibrationFileError, OSError):
            return {}
        return {step: list(rests_on(cal, step)) for step in STEPS}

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

    def question(self) -> dict[str, Any] | None:
        """The question waiting for the person at the page, if any."""
        q = None if self.person is None or self.ended else self.person.pending()
        return None if q is None else q.as_dict()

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
                "poses": self.poses(),
                "rests_on": self.rests_on(),
                "extrinsics_method": self.options.extrinsics,
                "views_wanted": self.options.intrinsics_views,
                "views_dir": str(self.album.folder),
                "views_saved": [p.name for p in self.album.pictures()],
                "question": self.question(),
                "joints": self.live.status(),
                "elapsed_s": None if self._started_at is None else
                time.monotonic() - self._started_at}


def draw_wizard_view(frame: WizardFrame) -> Any:
    """A copy of the frame with the board the wizard looks for drawn where it is detected
    (its corners, in order) and the tool marker where it looks for one, and a band saying
    what is seen (:func:`~hil.app.calibrate_views.draw_marks`)."""
    img, found = draw_marks(frame.image, board=frame.board, marker=frame.marker)
    seen = []
    if frame.board is not None:
        seen.append(f"board seen, {found.board_corners} corners" if found.board_corners
                    else "no board seen")
    if frame.marker is not None:
        seen.append("marker seen" if found.marker is not None else "no marker seen")
    return with_label(img, f"{frame.step}: " + "; ".join(seen))


class WizardController:
    """Starts :class:`CalibrationSession` s, one at a time, each writing a new calibration file
    under ``root`` (``calibration-ROBOT-YYYYmmdd-HHMMSS.json``), the views of its steps drawn
    in the folder beside it. ``person``: the person at the page whom ``make_env``'s hardware
    env asks (:class:`~hil.app.calibrate_person.PagePerson`); ``None`` on the mock."""

    def __init__(self, model: RobotModel, make_env: EnvFactory, root: Path, *,
                 person: PagePerson | None = None, rig: str = "mock") -> None:
        self.model = model
        self.make_env = make_env
        self.root = Path(root)
        self.person = person
        self.rig = rig
        self.session: CalibrationSession | None = None
        self.events = EventLog()
        self._lock = threading.Lock()

    def start(self, steps: Sequence[str] | None = None, views: int = 15,
              extrinsics: str = "table") -> CalibrationSession:
        """The wizard's ``steps`` (all when ``None``), ``views`` intrinsics views, the
        ``extrinsics`` from the board lying on the table (``table``) or carried by the arm
        (``hand-eye``); :class:`WizardError` while one is running, ``ValueError`` for a bad
        step, count or method."""
        from calibration.store import STEPS
        from calibration.wizard import EXTRINSICS_METHODS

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
            if extrinsics not in EXTRINSICS_METHODS:
                raise ValueError(f"unknown extrinsics method {extrinsics!r}; use "
                                 + " or ".join(EXTRINSICS_METHODS))
            options = WizardOptions(intrinsics_views=views, fresh=True, extrinsics=extrinsics,
                                    skip=frozenset(STEPS) - set(chosen))
            stem = f"calibration-{self.model.name}-{time.strftime('%Y%m%d-%H%M%S')}"
            out, n = self.root / f"{stem}.json", 1
            while out.exists():
                n += 1
                out = self.root / f"{stem}-{n}.json"
            session = CalibrationSession(self.model, out, self.make_env, options,
                                         events=self.events, person=self.person)
            session.start()
            self.session = session
            return session

    def stop(self) -> bool:
        session = self.session
        if session is None or session.ended:
            return False
        session.stop()
        return True

    def _finished(self, doing: str) -> CalibrationSession:
        """The last session, ended (to ``doing`` something to its file); :class:`WizardError`
        while it runs or before the first."""
        session = self.session
        if session is None:
            raise WizardError(f"no calibration was made on this page yet to {doing}: "
                              "calibrate first")
        if not session.ended:
            raise WizardError(f"the wizard is running: stop it (or let it finish) to {doing}")
        return session

    def drop(self, view: str, step: str = "intrinsics") -> Dropped:
        """Drop the view (pose) ``view`` of ``step``'s result (``intrinsics``, ``extrinsics``
        hand-eye, ``marker``) from the last calibration
        (:func:`~hil.app.calibrate_views.drop`); :class:`WizardError` while the wizard runs,
        ``ValueError`` naming a step without views to drop,
        :class:`~hil.app.calibrate_views.NoSuchView` naming a view not used,
        :class:`~hil.app.calibrate_views.DropRefused` when it cannot be dropped."""
        from hil.app.calibrate_views import DROPPABLE

        if step not in DROPPABLE:
            raise ValueError(f"no views to drop in step {step!r}; the steps with views to "
                             f"drop are {', '.join(DROPPABLE)}")
        with self._lock:
            session = self._finished(f"drop {step} view {view!r}")
            dropped = drop(session.out, self.model, step, view)
        self.events.publish("view_dropped", dropped.to_dict())
        return dropped

    def redo(self, step: str) -> CalibrationSession:
        """Run the step ``step`` of the last calibration again, into its file, the other
        steps left as they are (``fkdrl calibrate wizard --redo STEP`` with the others
        skipped); :class:`WizardError` while the wizard runs or before a calibration,
        ``ValueError`` naming an unknown step."""
        from calibration.store import STEPS

        if step not in STEPS:
            raise ValueError(f"unknown step {step!r}; the steps are {', '.join(STEPS)}")
        with self._lock:
            last = self._finished(f"redo step {step!r}")
            if not last.out.exists():
                raise WizardError(f"{last.out} was not written (the wizard stopped before its "
                                  "first step): calibrate again")
            options = replace(last.options, fresh=False, redo=frozenset({step}),
                              skip=frozenset(STEPS) - {step})
            session = CalibrationSession(self.model, last.out, self.make_env, options,
                                         events=self.events, person=self.person)
            session.start()
            self.session = session
            return session

    def answer(self, seq: int, text: str) -> None:
        """Answer the wizard's question ``seq`` (the page's Continue or Done);
        :class:`ValueError` when no such question waits."""
        session = self.session
        if self.person is None or session is None or session.ended:
            raise ValueError("the wizard asks nothing now")
        self.person.answer(seq, text)

    def shutdown(self, timeout: float = 30.0) -> None:
        if self.session is not None:
            self.session.stop()
            self.session.join(timeout)

    def status(self) -> dict[str, Any]:
        from calibration.store import STEPS

        if self.session is None:
            return {"state": "idle", "robot": self.model.name, "rig": self.rig,
                    "steps": dict.fromkeys(STEPS, "pending"), "messages": [],
                    "frame_seq": None, "coverage": None, "question": None, "joints": None}
        return {**self.session.status(), "rig": self.rig}


def mock_wizard(model: RobotModel, protocol: str, root: Path, *, seed: int = 0
                ) -> WizardController:
    """The page's wizard on the mock: its own mock arm and camera, the servos mounted as the
    robot file says (as ``calibrate wizard --mock --mock-nominal-servos``), the world playing
    the person. Imports pybullet when a session starts."""

    def make_env(say: Callable[[str], None]) -> Any:  # a WizardEnv (its operator the mock's)
        from hil.sim.wizard_mock import MockEnv

        return MockEnv(model, protocol, seed=seed, print_fn=say, servo_faults=False)

    return WizardController(model, make_env, root, rig="mock")


def hardware_wizard(model: RobotModel, port: str, protocol: str, camera: str | None,
                    root: Path, *, baud: int | None = None) -> WizardController:
    """The page's wizard on an arm: the servo bus on ``port``, the ``camera`` (``None``: the
    camera steps refuse), and the person at the page
    (:class:`~hil.app.calibrate_person.PagePerson`): the questions the terminal would ask
    are asked on the page, the servo step's joint readings shown there as they come."""
    from hil.app.calibrate_person import PageOperator

    person = PagePerson()

    def make_env(say: Callable[[str], None]) -> WizardEnv:
        from hil.wizard_hardware import HardwareEnv

        return HardwareEnv(port, protocol, camera, input_fn=person.ask, print_fn=say,
                           operator=PageOperator(person), baud=baud)

    return WizardController(model, make_env, root, person=person, rig="hardware")
