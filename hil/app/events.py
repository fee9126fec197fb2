"""What a running sequence tells its observers, without ever waiting on them.

:class:`EventLog` is a bounded, numbered log: the control loop appends (one lock held for a
``deque.append``), an observer asks for the events after the last number it saw and learns
when it fell behind (the oldest are dropped, never the loop delayed). :class:`LatestSlot`
holds only the newest value of something produced faster than anyone reads it (a tick, a
camera frame): a reference assignment for the producer, a read for the consumer.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

T = TypeVar("T")

EVENT_LOG_SIZE = 2000
"""Events kept: at the session's 10 Hz of tick events, over three minutes of a run."""


@dataclass(frozen=True)
class Event:
    """One thing that happened: ``seq`` (1, 2, ... in the order published), ``kind``
    (``state``, ``episode_started``, ``episode_finished``, ``tick``, ...), ``t`` (monotonic
    s) and ``data`` (JSON-ready once cleaned: :func:`hil.recorder._clean` turns NaN into
    null). ``data`` is the producer's object, never copied: it must not change after it was
    published (the runner's tick rows are fresh dicts)."""

    seq: int
    kind: str
    t: float
    data: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "kind": self.kind, "t": self.t, "data": self.data}


class EventLog:
    """A bounded log of :class:`Event` s, safe to publish to from any thread."""

    def __init__(self, size: int = EVENT_LOG_SIZE,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1, got {size!r}")
        self._events: collections.deque[Event] = collections.deque(maxlen=size)
        self._cond = threading.Condition()
        self._seq = 0
        self.clock = clock

    def publish(self, kind: str, data: dict[str, Any] | None = None) -> Event:
        with self._cond:
            self._seq += 1
            event = Event(self._seq, kind, self.clock(), data or {})
            self._events.append(event)
            self._cond.notify_all()
        return event

    @property
    def last_seq(self) -> int:
        return self._seq

    def since(self, seq: int, timeout: float = 0.0, kinds: frozenset[str] | None = None
              ) -> tuple[list[Event], bool]:
        """The events numbered above ``seq`` (of ``kinds`` only, when given), waiting up to
        ``timeout`` s for one when there is none yet; and whether some after ``seq`` were
        already dropped (the observer fell behind). A ``seq`` above the last one published
        (the observer followed an earlier log, before a restart) reads from the start."""
        deadline = time.monotonic() + timeout
        with self._cond:
            if seq > self._seq:
                seq = 0
            while self._seq <= seq:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self._cond.wait(remaining)
            events = [e for e in self._events if e.seq > seq]
            dropped = bool(self._events) and self._events[0].seq > seq + 1
        if kinds is not None:
            events = [e for e in events if e.kind in kinds]
        return events, dropped


class LatestSlot(Generic[T]):
    """The newest value put, or ``None``. ``put`` is one assignment (atomic in CPython):
    the producer never takes a lock that a reader could hold."""

    def __init__(self) -> None:
        self._value: T | None = None

    def put(self, value: T) -> None:
        self._value = value

    def get(self) -> T | None:
        return self._value
