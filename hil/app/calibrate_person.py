"""The person at the page, for the wizard on an arm: the questions the wizard asks a person
(press Enter when the arm is in the reference pose, take this pose or type done) shown on the
page and answered there, and the joint readings the wizard takes shown as they come.

:class:`PagePerson` is the terminal's ``input`` turned inside out: the wizard's thread asks
and waits; the page reads the question (:meth:`PagePerson.pending`) and answers it
(:meth:`PagePerson.answer`). A stop (the page's Stop, the server ending) ends the wait with
:class:`WizardStopped`. :class:`PageOperator` is the servo step's
:class:`~calibration.servos.Operator` on it: while the person turns a joint it samples the
bus, and while they hold a pose it reads it too, so the page shows the joints live.
:class:`TappedBus` passes a bus through and keeps its newest reading in :class:`LiveJoints`.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration.wizard import WizardError

SAMPLE_HZ = 50.0
"""How often a joint is read while the person turns it (the terminal operator's rate)."""
READ_WHILE_WAITING_HZ = 10.0
"""How often the joints are read while the person holds a pose (for the page only)."""


class WizardStopped(WizardError):
    """The wizard was stopped from outside (the page's Stop)."""


@dataclass(frozen=True)
class JointReading:
    """One reading of the bus: ticks and angles (deg, through the servo map the bus was
    opened with: the robot file's before the servo step's result) in joint order."""

    seq: int
    t: float
    joints: tuple[str, ...]
    ticks: tuple[int, ...]
    deg: tuple[float, ...]

    def as_dict(self, now: float) -> dict[str, Any]:
        return {"seq": self.seq, "age_s": now - self.t, "joints": list(self.joints),
                "ticks": list(self.ticks), "deg": [round(d, 2) for d in self.deg]}


class LiveJoints:
    """The newest joint reading (one assignment per reading, read by the page's thread) and
    the bus open now, which only the wizard's thread reads through (:meth:`read_now`)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.latest: JointReading | None = None
        self.bus: TappedBus | None = None
        self._seq = itertools.count(1)

    def record(self, names: tuple[str, ...], ticks: Any, rad: Any) -> None:
        self.latest = JointReading(next(self._seq), self.clock(), names,
                                   tuple(int(v) for v in ticks),
                                   tuple(math.degrees(float(v)) for v in rad))

    def read_now(self) -> None:
        """Read the open bus once (on the wizard's thread, the only one using it)."""
        bus = self.bus
        if bus is not None:
            bus.read_ticks()

    def status(self) -> dict[str, Any] | None:
        r = self.latest
        return None if r is None else r.as_dict(self.clock())


class TappedBus:
    """A servo bus passed through, each reading of its positions kept in ``live``."""

    def __init__(self, inner: Any, live: LiveJoints) -> None:
        self.inner = inner
        self.live = live
        self._names = tuple(s.joint for s in inner.servo_map)
        live.bus = self

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def read_ticks(self) -> npt.NDArray[np.int64]:
        ticks: npt.NDArray[np.int64] = self.inner.read_ticks()
        self.live.record(self._names, ticks, self.inner.joint_map.radians_from_ticks(ticks))
        return ticks

    def read_joint_positions(self) -> npt.NDArray[np.float64]:
        q: npt.NDArray[np.float64] = self.inner.joint_map.radians_from_ticks(self.read_ticks())
        return q

    def close(self) -> None:
        if self.live.bus is self:
            self.live.bus = None
        self.inner.close()

    def __enter__(self) -> TappedBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Question:
    """A question waiting for the person: ``seq`` numbers it (an answer names the one it
    answers), ``choices`` are what the page offers (``""``: the terminal's Enter)."""

    seq: int
    text: str
    choices: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "text": self.text, "choices": list(self.choices)}


class PagePerson:
    """The person at the page (see the module docstring). :meth:`ask` has ``input``'s
    signature, for :class:`hil.wizard_hardware.HardwareEnv` and the operator."""

    def __init__(self, stop: threading.Event | None = None,
                 say: Callable[[str], None] | None = None) -> None:
        self.stop = stop or threading.Event()
        self.say = say or (lambda text: None)
        self.live = LiveJoints()
        #: Called while a question waits (on the wizard's thread): the camera shown live.
        self.idle: Callable[[], None] | None = None
        self._cond = threading.Condition()
        self._question: Question | None = None
        self._answer: str | None = None
        self._seq = itertools.count(1)

    def pending(self) -> Question | None:
        return self._question

    def answer(self, seq: int, text: str) -> None:
        """Answer question ``seq`` with ``text``; :class:`ValueError` when it is not the one
        waiting (answered already, or never asked)."""
        with self._cond:
            q = self._question
            if q is None or q.seq != seq:
                raise ValueError(f"question {seq} is not waiting for an answer"
                                 + ("" if q is None else f" (question {q.seq} is)"))
            self._answer = text
            self._question = None
            self._cond.notify_all()

    def post(self, text: str) -> Question:
        """Show ``text`` and return at once (:meth:`answered` says when it was answered)."""
        prompt = text.strip()
        low = prompt.lower()
        choices = ("", "done") if "type done" in low else ("",)
        with self._cond:
            self._answer = None
            self._question = Question(next(self._seq), prompt, choices)
            question = self._question
        self.say(f"? {prompt}")
        return question

    def answered(self, question: Question) -> str | None:
        """The answer to ``question``, or ``None`` while it waits; :class:`WizardStopped`
        once a stop was asked for (the question is withdrawn)."""
        with self._cond:
            if self.stop.is_set():
                if self._question is question:
                    self._question = None
                raise WizardStopped("stopped from the page")
            if self._question is question:
                return None
            return self._answer if self._answer is not None else ""

    def wait(self, question: Question, timeout: float) -> str | None:
        """:meth:`answered`, waiting up to ``timeout`` s for the answer."""
        with self._cond:
            if self._question is question and not self.stop.is_set():
                self._cond.wait(timeout)
        return self.answered(question)

    def wake(self) -> None:
        """Wake a waiting :meth:`ask` (after a stop)."""
        with self._cond:
            self._cond.notify_all()

    def ask(self, text: str) -> str:
        """Ask ``text`` and wait for the answer (``input``'s signature); while waiting, the
        joints are read (the person sees them move on the page) and :attr:`idle` called."""
        question = self.post(text)
        period = 1.0 / READ_WHILE_WAITING_HZ
        while True:
            got = self.wait(question, period)
            if got is not None:
                self.say(f"  answer: {got or 'Enter'}")
                return got
            self.live.read_now()
            if self.idle is not None:
                self.idle()


class PageOperator:
    """The servo step's :class:`~calibration.servos.Operator` for a person at the page: the
    terminal operator's prompts, asked through ``person``, sampling while they move."""

    def __init__(self, person: PagePerson, rate_hz: float = SAMPLE_HZ,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.person = person
        self.period = 1.0 / rate_hz
        self.sleep = sleep

    def say(self, text: str) -> None:
        self.person.say(text)

    def _sample_until_answer(self, prompt: str, sample: Callable[[], None]) -> None:
        question = self.person.post(prompt)
        while self.person.answered(question) is None:
            sample()
            self.sleep(self.period)
        sample()

    def hold_reference_pose(self, q_ref: npt.NDArray[np.float64]) -> None:
        deg = ", ".join(f"{math.degrees(v):.0f}" for v in q_ref)
        self.person.ask(f"Put the arm in the reference pose (joint angles {deg} deg) and "
                        "press Continue")

    def turn_positive(self, joint: int, name: str, sample: Callable[[], None]) -> None:
        self._sample_until_answer(f"Turn joint {name!r} about 20-30 degrees in its POSITIVE "
                                  "sense (right-hand rule about its axis), then press Continue",
                                  sample)

    def sweep(self, joint: int, name: str, lower: float, upper: float,
              sample: Callable[[], None]) -> None:
        self._sample_until_answer(
            f"Turn joint {name!r} slowly to both ends of its range (the model allows "
            f"{math.degrees(lower):.0f}..{math.degrees(upper):.0f} deg), then press Continue",
            sample)
