"""A run in a process of its own (:class:`RunProcess`): what ``fkdrl ui`` starts.

The loop of a :class:`~hil.app.session.RunSession` shares its interpreter with whatever runs
beside it in the same process. A thread that wants the interpreter's lock waits for its holder
to run out its switch interval, so a web server answering a page (routing, JSON, drawing the
camera frame, encoding it) delays the loop's ticks. Here the session runs in a child process,
started with ``spawn`` (the parent has threads): its main thread is the loop, one relay thread
talks to the parent. The parent keeps the observer's side of the session, so a face drives a
:class:`RunProcess` as it drives a :class:`~hil.app.session.RunSession`:

- the child's events (states, episodes, ticks at ``tick_event_hz``) are published into the
  parent's :class:`~hil.app.events.EventLog` as they come (within :data:`RELAY_PERIOD_S`);
- :meth:`RunProcess.status` and :meth:`RunProcess.snapshot` are the child's, sent a few times
  a second (:data:`STATUS_PERIOD_S`), each computed on the relay thread;
- :meth:`RunProcess.run_view` asks the child for its newest frame with the tick row and the
  detection that go with it, and draws them here, on the caller's thread;
- :meth:`RunProcess.stop` is the runner's stop request in the child (its safe-stop path).

The child stops safely on its own too: SIGINT or SIGTERM (Ctrl-C at the server's terminal
reaches both processes) is its stop request, and so is the parent going away (the pipe
closes). A child that dies without saying how its run ended (killed) leaves the session
``failed``, with its exit code.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import threading
import time
from pathlib import Path
from typing import Any

from hil.app.events import EventLog
from hil.app.session import (
    ENDED,
    FAILED,
    IDLE,
    STARTING,
    STOPPING,
    TICK_EVENT_HZ,
    Rig,
    RunPlan,
    SessionError,
    SessionState,
)

RELAY_PERIOD_S = 0.05
"""How often the child's relay looks for new events and requests (s)."""

STATUS_PERIOD_S = 0.25
"""How often the child sends its status and snapshot (s); also at every state change."""

FRAME_WAIT_S = 2.0
"""How long :meth:`RunProcess.run_view` waits for the child's frame before drawing none."""

START_WAIT_S = 120.0
"""How long :meth:`RunProcess.start` waits for the child to import and say it is there."""


class RunProcess(SessionState):
    """One run of ``plan`` on ``rig`` in a child process, recorded into ``out``; its events
    go into ``events``. ``rig`` and ``plan`` are sent to the child, so they must pickle
    (:class:`~hil.app.session.MockRig` and :class:`~hil.app.session.HardwareRig` do).
    ``loop_priority``: the child's loop thread asks the kernel for this real-time
    (``SCHED_FIFO``) priority when it may (root, or ``CAP_SYS_NICE``); ``None`` asks
    nothing. Whether it was granted is in the status's ``notes`` and in the recording's
    ``run.json`` (``loop_priority``)."""

    def __init__(self, rig: Rig, plan: RunPlan, out: Path, *, events: EventLog,
                 tick_event_hz: float = TICK_EVENT_HZ,
                 loop_priority: int | None = None) -> None:
        self.rig = rig
        self.plan = plan
        self.out = Path(out)
        self.events = events
        self.tick_event_hz = tick_event_hz
        self.loop_priority = loop_priority
        self.error: str | None = None
        self._state = IDLE
        self._status: dict[str, Any] = {}
        self._snapshot: dict[str, Any] | None = None
        self._episodes: list[dict[str, Any]] = []
        self._notes: list[str] = []
        self._calibration: Any = None
        self._proc: Any = None
        self._conn: Any = None
        self._send_lock = threading.Lock()
        self._frame_lock = threading.Lock()  # one frame request at a time
        self._frame_reply: tuple[threading.Event, list[Any]] | None = None
        self._reader: threading.Thread | None = None
        self._stop_reason: str | None = None

    # -- control ------------------------------------------------------------------------

    def start(self) -> None:
        """Start the child and wait until it runs (a few seconds of imports)."""
        if self._proc is not None or self._state != IDLE:
            raise SessionError("this session was already started; one session is one run")
        import pickle

        try:
            payload = pickle.dumps((self.rig, self.plan, self.out, self.tick_event_hz,
                                    self.loop_priority))
        except Exception as err:
            raise SessionError(f"a run in its own process needs a rig that pickles: "
                               f"{type(err).__name__}: {err}") from err
        self._set_state(STARTING)
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        # Not a daemon: the run may start processes of its own (a localization process).
        self._proc = ctx.Process(target=_child_main, args=(child, payload), name="fkdrl-run")
        self._proc.start()
        child.close()
        if not self._conn.poll(START_WAIT_S) or self._recv() != ("ready",):
            self._kill()
            self._ended(FAILED, "the run's process did not start")
            return
        self._reader = threading.Thread(target=self._read, name="fkdrl-run-relay",
                                        daemon=True)
        self._reader.start()

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the child's loop to stop safely at its next tick."""
        if self._state in ENDED or self._stop_reason is not None:
            return
        self._stop_reason = reason
        self._send(("stop", reason))
        self._set_state(STOPPING)

    def join(self, timeout: float | None = None) -> bool:
        """Wait for the run to end and its child to exit; whether it has."""
        if self._reader is not None:
            self._reader.join(timeout)
        if self._proc is not None and self._state in ENDED:
            self._proc.join(5.0 if timeout is None else min(timeout, 5.0))
        return self._state in ENDED or self._proc is None

    # -- what observers read --------------------------------------------------------------

    def episodes(self) -> list[dict[str, Any]]:
        return list(self._episodes)

    def snapshot(self) -> dict[str, Any] | None:
        return self._snapshot

    def status(self) -> dict[str, Any]:
        return {**self._status, "state": self._state, "rig": self.rig.name,
                "episodes_planned": self.plan.episodes, "recording": str(self.out),
                "error": self.error or self._status.get("error"),
                "stop_requested": self._stop_reason or self._status.get("stop_requested"),
                "last_event": self.events.last_seq, "notes": list(self._notes)}

    def run_view(self) -> tuple[int, Any] | None:
        """The child's newest frame, drawn here as :meth:`RunSession.run_view` draws it;
        ``None`` before the first frame, after the run, or when the child does not answer
        within :data:`FRAME_WAIT_S`."""
        from hil.app.views import draw_run_view

        if self._state in ENDED or self._reader is None:
            return None
        with self._frame_lock:
            got = threading.Event()
            box: list[Any] = []
            self._frame_reply = (got, box)
            self._send(("frame",))
            if not got.wait(FRAME_WAIT_S) or not box or box[0] is None:
                return None
        seq, image, row, detection = box[0]
        return seq, draw_run_view(image, self._calibration, row, detection)

    # -- the parent's side of the pipe --------------------------------------------------------

    def _ended(self, state: str, error: str | None) -> None:
        self.error = error
        self._set_state(state, error=error)

    def _send(self, message: tuple[Any, ...]) -> None:
        with self._send_lock, contextlib.suppress(OSError, EOFError, ValueError):
            if self._conn is not None:
                self._conn.send(message)

    def _recv(self) -> Any:
        try:
            return self._conn.recv()
        except (OSError, EOFError):
            return None

    def _read(self) -> None:
        """The relay's parent end: the child's messages, until it says the run ended."""
        while True:
            message = self._recv()
            if message is None:  # the child died without a word
                self._proc.join(5.0)
                if self._state not in ENDED:
                    self._ended(FAILED, f"the run's process ended unexpectedly (exit code "
                                        f"{self._proc.exitcode})")
                break
            kind = message[0]
            if kind == "events":
                for name, data in message[1]:
                    if name == "state":
                        self._on_state(data)
                    else:
                        if name == "episode_finished":
                            self._episodes.append(data)
                        elif name == "note":
                            self._notes.append(str(data.get("text")))
                        self.events.publish(name, data)
            elif kind == "status":
                self._status, self._snapshot = message[1], message[2]
            elif kind == "calibration":
                self._calibration = message[1]
            elif kind == "frame":
                reply = self._frame_reply
                if reply is not None:
                    reply[1].append(message[1])
                    reply[0].set()
            elif kind == "ended":
                self._status = message[1] or self._status
                self._ended(message[2], message[3])
                break
        with contextlib.suppress(OSError):
            self._conn.close()
        self._conn = None
        reply = self._frame_reply
        if reply is not None:
            reply[0].set()

    def _on_state(self, data: dict[str, Any]) -> None:
        state = data.get("state")
        if state in ENDED:  # the parent says it once, from the child's last word
            return
        if state == STARTING and self._state == STARTING:
            return
        if self._state == STOPPING and state != STOPPING:  # a stop sent, not yet heard
            return
        self._state = str(state)
        self.events.publish("state", data)

    def _kill(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)


# -- the child ----------------------------------------------------------------------------------


def _child_main(conn: Any, payload: bytes) -> None:
    """The child: the session on this main thread, the relay on another."""
    import pickle
    import signal

    from hil.app.session import RunSession, loop_at_priority

    rig, plan, out, tick_event_hz, priority = pickle.loads(payload)
    send_lock = threading.Lock()

    def send(message: tuple[Any, ...]) -> bool:
        with send_lock:
            try:
                conn.send(message)
            except (OSError, EOFError, ValueError):
                return False
        return True

    session = RunSession(rig, plan, out, events=EventLog(), tick_event_hz=tick_event_hz)
    done = threading.Event()
    relay = threading.Thread(target=_relay, args=(conn, session, send, done),
                             name="fkdrl-run-relay", daemon=True)
    send(("ready",))
    relay.start()

    def on_signal(signum: int, frame: Any) -> None:
        del frame
        session.stop_request.request(f"{signal.Signals(signum).name} received")

    # The server's terminal sends Ctrl-C to both processes; the server stops the run too.
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    try:
        # The relay too: it takes the interpreter's lock a few times a second, and must not
        # be kept from running while it holds it.
        session.run_here(None if priority is None else
                         loop_at_priority(session, priority, also=[relay]))
    except SessionError:
        pass  # refused: the state and its error are the session's
    except BaseException:  # a bug, after the runner's safe stop: the state says it
        import logging

        logging.getLogger("hil.app").exception("the run failed")
    finally:
        done.set()
        relay.join(10.0)
        send(("ended", _status(session), session.state, session.error))
        with contextlib.suppress(OSError):
            conn.close()


def _status(session: Any) -> dict[str, Any]:
    status: dict[str, Any] = session.status()
    status.pop("last_event", None)
    return status


def _relay(conn: Any, session: Any, send: Any, done: threading.Event) -> None:
    """The child's end of the pipe: forward the session's events, its status a few times a
    second, its newest frame when asked; turn a stop or the parent's going into the
    session's stop request."""
    last, next_status, calibration_sent = 0, 0.0, False
    while True:
        finished = done.is_set()
        events, _ = session.events.since(last)
        if events:
            last = events[-1].seq
            if not send(("events", [(e.kind, e.data) for e in events])):
                session.stop("the server went away")
        if not calibration_sent and session.parts is not None:
            calibration_sent = send(("calibration", session.parts.calibration))
        now = time.monotonic()
        if any(e.kind == "state" for e in events) or now >= next_status:
            next_status = now + STATUS_PERIOD_S
            send(("status", _status(session), session.snapshot()))
        if finished:
            return
        try:
            ready = conn.poll(RELAY_PERIOD_S)
            message = conn.recv() if ready else None
        except (OSError, EOFError):
            session.stop("the server went away")
            done.wait(RELAY_PERIOD_S)
            continue
        if message is None:
            continue
        if message[0] == "stop":
            session.stop(message[1])
        elif message[0] == "frame":
            send(("frame", session.frame_marks()))
