"""Fixed-rate scheduling and per-phase loop timing, on an injectable monotonic clock.

:class:`RateScheduler` releases ticks at ``t0 + k * period``: deadlines are computed from the
start, never from the previous wake-up, so sleep overshoot does not accumulate (no drift). A
tick that starts after its deadline has passed by a whole period is an *overrun*; the
scheduler then skips the missed deadlines instead of bursting to catch up, so the servos never
get a rush of commands.

:class:`PhaseTimer` times named phases of each tick (read, fk, camera, inference, write, ...).
Both report summaries as plain dataclasses (:class:`LoopStats`).
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np

Clock = Callable[[], float]
Sleep = Callable[[float], None]


@dataclass(frozen=True)
class LoopStats:
    """Summary of a loop: requested and achieved rate (Hz), tick-start jitter against the
    deadlines (s: p50, p99, max), overruns, and per-phase durations (s: median, p99)."""

    requested_hz: float
    achieved_hz: float
    ticks: int
    overruns: int
    jitter_p50: float
    jitter_p99: float
    jitter_max: float
    phases: dict[str, dict[str, float]] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {
            "requested_hz": self.requested_hz, "achieved_hz": self.achieved_hz,
            "ticks": self.ticks, "overruns": self.overruns, "jitter_p50_s": self.jitter_p50,
            "jitter_p99_s": self.jitter_p99, "jitter_max_s": self.jitter_max,
            "phases_s": self.phases,
        }


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


class RateScheduler:
    """Releases ticks at a fixed rate ``rate_hz`` on ``clock`` (monotonic seconds)."""

    def __init__(self, rate_hz: float, clock: Clock = time.monotonic,
                 sleep: Sleep = time.sleep) -> None:
        if not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"rate must be a positive number of Hz, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.period = 1.0 / self.rate_hz
        self.clock = clock
        self.sleep = sleep
        self._t0: float | None = None
        self._k = 0
        self.ticks = 0
        self.overruns = 0
        self.lateness: list[float] = []
        self._first_tick: float | None = None
        self._last_tick: float | None = None
        self._segment_ticks = 0
        self._closed_span = 0.0
        self._closed_intervals = 0

    def start(self) -> None:
        """Set the time origin: the first tick is released immediately.

        Calling it again starts a new segment (for example the next episode, after a pause
        that must not count as an overrun); the statistics cover all segments.
        """
        if self._first_tick is not None and self._last_tick is not None:
            self._closed_span += self._last_tick - self._first_tick
            self._closed_intervals += max(self._segment_ticks - 1, 0)
        self._first_tick = self._last_tick = None
        self._segment_ticks = 0
        self._t0 = self.clock()
        self._k = 0

    def wait(self) -> float:
        """Block until the next deadline and return the tick's start time (clock seconds)."""
        if self._t0 is None:
            self.start()
        assert self._t0 is not None
        deadline = self._t0 + self._k * self.period
        now = self.clock()
        if now < deadline:
            self.sleep(deadline - now)
            now = self.clock()
        late = now - deadline
        if late >= self.period:
            # Missed one or more whole periods: count it, and re-align to the next deadline
            # on the original grid (still no drift) instead of bursting.
            self.overruns += 1
            missed = int(late // self.period)
            self._k += missed
            deadline += missed * self.period
            late = now - deadline
        self.lateness.append(max(late, 0.0))
        self._k += 1
        self.ticks += 1
        self._segment_ticks += 1
        if self._first_tick is None:
            self._first_tick = now
        self._last_tick = now
        return now

    @property
    def achieved_hz(self) -> float:
        """Tick intervals per second of loop time (first to last tick of each segment)."""
        span, intervals = self._closed_span, self._closed_intervals
        if self._first_tick is not None and self._last_tick is not None:
            span += self._last_tick - self._first_tick
            intervals += max(self._segment_ticks - 1, 0)
        if intervals == 0:
            return math.nan
        return intervals / span if span > 0 else math.inf

    def stats(self, phases: PhaseTimer | None = None) -> LoopStats:
        return LoopStats(
            requested_hz=self.rate_hz, achieved_hz=self.achieved_hz, ticks=self.ticks,
            overruns=self.overruns, jitter_p50=_percentile(self.lateness, 50),
            jitter_p99=_percentile(self.lateness, 99),
            jitter_max=max(self.lateness) if self.lateness else math.nan,
            phases=phases.summary() if phases is not None else {},
        )


class PhaseTimer:
    """Durations (s) of named phases, one list per phase over the ticks."""

    def __init__(self, clock: Clock = time.monotonic) -> None:
        self.clock = clock
        self.durations: dict[str, list[float]] = {}
        self.last: dict[str, float] = {}

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as phase ``name`` (recorded even when it raises)."""
        start = self.clock()
        try:
            yield
        finally:
            self.add(name, self.clock() - start)

    def add(self, name: str, seconds: float) -> None:
        self.durations.setdefault(name, []).append(seconds)
        self.last[name] = seconds

    def reset_last(self) -> None:
        """Forget the previous tick's phases (call at the start of each tick)."""
        self.last = {}

    def summary(self) -> dict[str, dict[str, float]]:
        """``{phase: {"median": s, "p99": s, "count": n}}``."""
        return {name: {"median": _percentile(v, 50), "p99": _percentile(v, 99),
                       "count": float(len(v))}
                for name, v in self.durations.items()}


class FakeClock:
    """A manual monotonic clock for tests: ``sleep`` advances it, ``advance`` too."""

    def __init__(self, start: float = 0.0) -> None:
        self.now = start

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.now += seconds

    def advance(self, seconds: float) -> None:
        self.now += seconds


# -- the scheduler's priority -------------------------------------------------------------------


def real_time_priority(priority: int, threads: Sequence[threading.Thread] = ()) -> str:
    """Ask the kernel to schedule the calling thread, and ``threads`` (started, of this
    process), first-in first-out at real-time ``priority`` (1-99, ``SCHED_FIFO``): no
    ordinary process on the machine then delays their wake-ups. Threads started afterwards
    by the calling one inherit the policy (:func:`normal_priority` gives one back). Needs
    root or ``CAP_SYS_NICE``; what happened, in words (a refusal is not an error: the
    threads go on as they were)."""
    import os

    if not 1 <= priority <= 99:
        raise ValueError(f"a real-time priority is 1-99, got {priority!r}")
    param = os.sched_param(priority)
    ids = [0, *(t.native_id for t in threads if t.native_id is not None and t.is_alive())]
    try:
        for tid in ids:
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
    except (AttributeError, OSError) as err:
        for tid in ids:  # all or none: give back what was granted before the refusal
            with contextlib.suppress(AttributeError, OSError):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        return f"the loop runs at normal priority (real-time priority {priority} refused: {err})"
    beside = f", with {', '.join(t.name for t in threads)}" if threads else ""
    return f"the loop runs at real-time priority {priority} (SCHED_FIFO){beside}"


def normal_priority() -> None:
    """Give the calling thread the ordinary policy back where it inherited a real-time one
    (a worker started by the loop: it must not compete with the loop or starve the
    machine); elsewhere nothing."""
    import os

    try:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError):
        pass
