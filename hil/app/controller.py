"""One rig, one run at a time: what a face holds between requests (:class:`RunController`)."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from hil.app.events import EventLog
from hil.app.run_process import RunProcess
from hil.app.session import ENDED, Rig, RunPlan, RunSession, SessionError, real_time_rig


class RunController:
    """Starts :class:`~hil.app.session.RunSession` s on ``rig``, one at a time, each recorded
    in a new folder under ``runs_root`` (``ui-YYYYmmdd-HHMMSS``, suffixed when taken).

    ``run_in``: ``"thread"`` runs each session on a thread of this process; ``"process"`` in
    a child process of its own (:class:`~hil.app.run_process.RunProcess`), so that nothing
    this process does (a web server's requests) takes the loop's interpreter, the rig then
    sent to the child (it must pickle). ``loop_priority``: with ``"process"``, the real-time
    priority the child's loop asks for (``None``: none); the rig then locates in a process
    of its own too, unless its config file says where (:func:`real_time_rig`)."""

    def __init__(self, rig: Rig, runs_root: Path, *, seed: int = 0,
                 run_in: str = "thread", loop_priority: int | None = None) -> None:
        if run_in not in ("thread", "process"):
            raise ValueError(f"run_in must be 'thread' or 'process', got {run_in!r}")
        self.rig = rig
        self.runs_root = Path(runs_root)
        self.seed = seed
        self.run_in = run_in
        self.loop_priority = loop_priority
        self.session: RunSession | RunProcess | None = None
        #: One log for all the runs, so a follower's event numbers go on across them.
        self.events = EventLog()
        self._lock = threading.Lock()
        self._runs = 0

    def _new_folder(self) -> Path:
        stem = f"ui-{time.strftime('%Y%m%d-%H%M%S')}"
        path, n = self.runs_root / stem, 1
        while path.exists():
            n += 1
            path = self.runs_root / f"{stem}-{n}"
        return path

    def start(self, episodes: int, *, calibration: Path | None = None,
              **plan: Any) -> RunSession | RunProcess:
        """A new run of ``episodes`` episodes, with ``calibration`` instead of the rig's own
        when given; :class:`SessionError` while one is going or the calibration is refused."""
        with self._lock:
            if self.session is not None and not self.session.ended:
                raise SessionError("a run is going: stop it first")
            rig = self.rig
            if calibration is not None:
                rig = rig.with_calibration(Path(calibration))
                rig.check()
            try:
                run_plan = RunPlan(episodes=episodes, seed=self.seed + self._runs, **plan)
            except (TypeError, ValueError) as err:
                raise SessionError(str(err)) from err
            self._runs += 1
            self.runs_root.mkdir(parents=True, exist_ok=True)
            session: RunSession | RunProcess
            if self.run_in == "process" and self.loop_priority is not None:
                rig = real_time_rig(rig)
            if self.run_in == "process":
                session = RunProcess(rig, run_plan, self._new_folder(), events=self.events,
                                     loop_priority=self.loop_priority)
            else:
                session = RunSession(rig, run_plan, self._new_folder(), events=self.events)
            session.start()
            self.session = session
            return session

    def stop(self, reason: str = "stop requested") -> bool:
        """Stop the run going, if any (the runner's safe stop); whether there was one."""
        session = self.session
        if session is None or session.state in ENDED:
            return False
        session.stop(reason)
        return True

    def shutdown(self, timeout: float = 60.0) -> None:
        """Stop the run going and wait for its safe stop and its summary."""
        session = self.session
        if session is not None:
            session.stop("the server is shutting down")
            session.join(timeout)

    def status(self) -> dict[str, Any]:
        session = self.session
        if session is None:
            return {"state": "idle", "rig": self.rig.name, "runs_root": str(self.runs_root)}
        return {**session.status(), "runs_root": str(self.runs_root)}
