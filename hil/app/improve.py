"""Improve a policy on the arm it runs on, as an object: ``fkdrl improve``'s rounds of run and
record, identify and/or fine-tune, export, run again, with phases, progress events and a stop.

Round ``r`` runs ``episodes_per_round`` episodes on fresh block placements with the round's
policy (on the mock: a :class:`~hil.app.session.MockRig` session, with the simulator's truth;
on hardware: a :class:`~hil.app.session.HardwareRig` one), then learns from every recording
so far and exports the next round's policy; after the last round one more session measures
the final policy. Every phase writes into its own folder and is noted in ``improve.json``
when done, so a crashed or interrupted improve continues where it stopped (a session cut off
is kept aside, renamed, and run again; a learning phase cut off is redone). One improve at a
time in a folder (:mod:`policies.locks`).

A session the runner stopped for SIGINT or SIGTERM ends the improve as that signal
(:class:`ImproveInterrupted`), not as a safe stop to learn on from. :meth:`Improve.stop`
stops the session going (the runner's safe stop) and ends the improve before its next phase.

Each phase is an event in :attr:`Improve.events` (``phase``: round, what, ``started`` or
``done``), each remark a ``note`` event (and a call of ``note``), so a face can follow.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.app.events import EventLog

if TYPE_CHECKING:
    from hil.app.session import Guard, RunSession
    from policies.robot import RobotModel

log = logging.getLogger("hil.app.improve")

STATE_FILE = "improve.json"
STATE_FORMAT = "fkdrl-improve/1"
STRATEGIES = ("finetune", "identify", "both")
# The settings a resumed improve must share with the one that started the folder.
_SAME = ("robot", "policy", "strategy", "judge", "episodes_per_round", "mock", "port",
         "protocol", "realism", "realism_seed", "seed", "algo", "updates", "probe_episodes",
         "probe_spread", "correction")
# Settings added since the first improve folders were written: what those folders ran with.
_BEFORE_DEFAULTS = {"probe_episodes": 0, "probe_spread": 10.0, "correction": "none"}
PROBE_SEED = 500
"""The probe session's seed: ``seed * 1000 + PROBE_SEED`` (rounds use ``seed * 1000 + r``)."""
MAX_SEED = (2**32 - 1 - PROBE_SEED) // 1000
"""The largest ``seed`` whose derived seeds (``seed * 1000 + r``, ``+ PROBE_SEED``) are all
within what a session's seed takes (``[0, 2**32 - 1]``)."""
SAFE_STOP = 3
"""A session's status after a safe stop (the command line's exit status 3); 0: it ran."""

SIGNAL_STOPS = {f"{sig.name} received": sig for sig in (signal.SIGINT, signal.SIGTERM)}
"""The runner's stop causes for Ctrl-C and SIGTERM (:func:`hil.runner.stop_on_signals`)."""

SessionFn = Callable[[str, Path, Path, int, bool], tuple[dict[str, Any], int]]
"""Runs one session: ``(robot file, policy, folder, seed, probe) -> (summary, status)``."""


class ImproveError(Exception):
    """An improve that cannot go on (bad input or state, a refused fine-tune); the message
    names the setting (by its command-line flag)."""


class ImproveInterrupted(Exception):
    """A session was stopped by SIGINT or SIGTERM (``signum``): the improve ends as that
    signal ends a command; the arm stopped, the recording closed and kept."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _say(text: str) -> None:
    log.info("%s", text)


@dataclass(frozen=True)
class ImprovePlan:
    """What an improve does (the flags of ``fkdrl improve``, by the same names)."""

    robot: RobotModel
    policy: Path
    out: Path
    rounds: int = 3
    episodes_per_round: int = 10
    strategy: str = "both"
    judge: str = "fk"
    updates: int = 2000
    algo: str | None = None
    seed: int = 0
    mock: bool = True
    port: str | None = None
    protocol: str | None = None
    clock: str = "wall"
    calibration: Path | None = None
    camera: str | None = None
    max_steps: int | None = None
    probe_episodes: int = 0
    probe_spread: float = 10.0
    correction: str = "none"
    go_on_after_stop: bool = False
    realism: str = "ideal"
    realism_seed: int = 0
    run: Path | None = None
    runs: Path = Path("runs")
    warmup_updates: int = 2000

    def settings(self) -> dict[str, Any]:
        """What ``improve.json`` notes, and a resumed improve must share."""
        return {"robot": self.robot.source, "policy": str(Path(self.policy).resolve()),
                "strategy": self.strategy, "judge": self.judge,
                "episodes_per_round": self.episodes_per_round, "mock": bool(self.mock),
                "port": self.port, "protocol": self.protocol, "realism": self.realism,
                "realism_seed": self.realism_seed, "seed": self.seed, "algo": self.algo,
                "updates": self.updates, "probe_episodes": self.probe_episodes,
                "probe_spread": self.probe_spread, "correction": self.correction}


# -- state ------------------------------------------------------------------------------------


def write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2), encoding="utf-8")
    os.replace(tmp, path)


def check_new_out(out: Path) -> None:
    """Refuse an ``out`` that holds other things than an improve (before its lock file is
    made in it)."""
    from policies.locks import enclosing_output, is_lock_file

    if out.exists() and not out.is_dir():
        raise ImproveError(f"--out: {out} is not a folder")
    inside = enclosing_output(out)
    if inside is not None:
        raise ImproveError(f"--out: {out} is inside {inside}; give the improve a folder of "
                           "its own")
    if (out / STATE_FILE).is_file() or not out.exists():
        return
    if not all(is_lock_file(p) for p in out.iterdir()):
        raise ImproveError(f"{out} is not empty and holds no {STATE_FILE}: choose a new --out")


def check_shape(path: Path, state: Any) -> None:
    """Refuse an ``improve.json`` that is not of the shape improve writes, naming the part."""
    def bad(what: str) -> ImproveError:
        return ImproveError(f"{path}: not an {STATE_FORMAT} file ({what}); choose a new --out")

    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise bad("format" if isinstance(state, dict) else f"a {type(state).__name__}, "
                  "not an object")
    if not isinstance(state.get("settings", {}), dict):
        raise bad("settings is not an object")
    if state.get("start") is not None and not isinstance(state["start"], dict):
        raise bad("start is not an object")
    rounds = state.get("rounds")
    if not isinstance(rounds, list):
        raise bad("rounds is not a list")
    for r, e in enumerate(rounds):
        if not isinstance(e, dict) or e.get("round") != r:
            raise bad(f"rounds[{r}] is not round {r}")
        for key in ("policy", "robot"):
            if not isinstance(e.get(key), str):
                raise bad(f"rounds[{r}].{key} is not a string")
        for key in ("probe", "session", "tuned", "learned"):
            if e.get(key) is not None and not isinstance(e[key], dict):
                raise bad(f"rounds[{r}].{key} is not an object")
        for key in ("session", "probe"):
            if e.get(key) is not None and not isinstance(e[key].get("recording"), str):
                raise bad(f"rounds[{r}].{key} names no recording")
        for key in ("tuned", "learned"):
            if e.get(key) is not None and not isinstance(e[key].get("run"), str):
                raise bad(f"rounds[{r}].{key} names no run")
        if e.get("learned") is not None and not isinstance(e["learned"].get("policy"), str):
            raise bad(f"rounds[{r}].learned names no policy")


def load_state(out: Path, settings: dict[str, Any]) -> dict[str, Any]:
    """``out``'s ``improve.json`` (made when new), refused when it was started with other
    settings."""
    path = out / STATE_FILE
    if not path.is_file():
        check_new_out(out)
        out.mkdir(parents=True, exist_ok=True)
        fresh: dict[str, Any] = {"format": STATE_FORMAT, "settings": settings, "rounds": []}
        write_json(path, fresh)
        return fresh
    from policies.jsonfile import read_json

    try:
        state: dict[str, Any] = read_json(path, allow_nan=True)
    except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
        raise ImproveError(f"{path}: not readable ({err})") from err
    check_shape(path, state)
    before: dict[str, Any] = state.get("settings") or {}
    before = {**_BEFORE_DEFAULTS, **before}
    changed = [k for k in _SAME if before.get(k) != settings.get(k)]
    if changed:
        raise ImproveError(f"{out} holds an improve started with other settings ("
                           + ", ".join(f"{k}: {before.get(k)!r} then, {settings.get(k)!r} now"
                                       for k in changed) + "); continue with the same ones "
                           "or choose a new --out")
    return state


def figures(summary: dict[str, Any], recording: Path) -> dict[str, Any]:
    """A session's figures as the round notes them (errors in mm)."""
    def mm(key: str, stat: str) -> float | None:
        v = (summary.get(key) or {}).get(stat)
        return None if v is None else float(v) * 1e3

    return {"episodes": summary.get("episodes"), "success_rate": summary.get("success_rate"),
            "true_success_rate": summary.get("true_success_rate"),
            "fk_pos_median_mm": mm("final_pos_error_fk_m", "median"),
            "true_pos_median_mm": mm("final_pos_error_true_m", "median"),
            "true_pos_mean_mm": mm("final_pos_error_true_m", "mean"),
            "mean_steps": summary.get("mean_steps"), "recording": str(recording)}


def end_if_signalled(stops: list[Any]) -> None:
    """A session the runner stopped for Ctrl-C or SIGTERM ends the improve
    (:class:`ImproveInterrupted`): the arm is stopped, the recording closed and kept, and
    the same improve runs the session again."""
    sig = next((SIGNAL_STOPS[c] for c in stops if c in SIGNAL_STOPS), None)
    if sig is not None:
        raise ImproveInterrupted(sig)


# -- the improve ------------------------------------------------------------------------------


class Improve:
    """One ``fkdrl improve`` on ``plan``: :meth:`check` it, :meth:`run` it (on the caller's
    thread), follow :attr:`events` and :attr:`state`, :meth:`stop` it.

    ``session``: runs one session (default :meth:`run_session`); ``guard``: the context each
    of its runs' lifecycles runs in (:func:`hil.runner.stop_on_signals` under a command
    line); ``on_episode``: called with each episode's result; ``note``: the remarks."""

    def __init__(self, plan: ImprovePlan, *, session: SessionFn | None = None,
                 guard: Guard | None = None,
                 on_episode: Callable[[Any], None] | None = None,
                 note: Callable[[str], None] = _say, events: EventLog | None = None) -> None:
        self.plan = plan
        self.session_fn = session or self.run_session
        self.guard = guard
        self.on_episode = on_episode
        self._note = note
        self.events = events or EventLog()
        self.state: dict[str, Any] = {}
        self.found: Path | None = None
        self.ended: str | None = None
        """Why the improve ended before its last round (a session's stop), else ``None``."""
        self.phase: dict[str, Any] | None = None
        """The newest phase event's data (round, phase, state)."""
        self._stop = threading.Event()
        self._session: RunSession | None = None

    # -- what a face calls ------------------------------------------------------------------

    def note(self, text: str) -> None:
        self.events.publish("note", {"text": text})
        self._note(text)

    def stop(self, reason: str = "stop requested") -> None:
        """Stop the session going (the runner's safe stop); end before the next phase."""
        self._stop.set()
        session = self._session
        if session is not None:
            session.stop(reason)

    def status(self) -> dict[str, Any]:
        """Where the improve stands: its rounds as ``improve.json`` notes them, the phase
        going (the newest ``phase`` event), whether a stop was asked for, how it ended."""
        return {"out": str(self.plan.out), "rounds": list(self.state.get("rounds", [])),
                "phase": self.phase,
                "stop_requested": self._stop.is_set(), "ended": self.ended}

    def check(self) -> Path | None:
        """The policy, its run and the robot checked against each other, the calibration
        and ``out`` checked, before anything is written or any session runs; the policy's
        training run (``None``: not at hand, round 0 starts from one made from the policy)."""
        self.found = self._find_run()
        self._check_calibration()
        check_new_out(self.plan.out)
        return self.found

    def run(self) -> int:
        """The rounds, holding ``out``'s lock; 0, or :data:`SAFE_STOP` when a session
        stopped (:attr:`ended` says which)."""
        from policies.locks import FolderBusyError, hold

        try:
            with hold(self.plan.out, "fkdrl improve"):
                return self._rounds()
        except FolderBusyError as err:
            raise ImproveError(str(err).replace("choose another folder",
                                                "choose another --out")) from err

    # -- the checks -------------------------------------------------------------------------

    def _check_calibration(self) -> None:
        """Refuse a calibration that every session would refuse (damaged, another robot's)
        before the first one, as the policy and its run are."""
        if self.plan.calibration is None:
            return
        from calibration.store import CalibrationFileError, load_calibration

        try:
            load_calibration(self.plan.calibration, self.plan.robot)
        except CalibrationFileError as err:
            raise ImproveError(f"--calibration: {err}") from err

    def _find_run(self) -> Path | None:
        """The policy's training run (``run``, or found under ``runs`` by the policy's run
        id), checked against the policy and the robot: the policy runs on the robot, the run
        is that arm's and the policy's, and its checkpoint reads. ``None``: not at hand."""
        from policies.algos.run_dir import RunDirError, run_id
        from policies.finetune import FinetuneError, parent_run
        from policies.onnx_policy import OnnxPolicy, PolicyLoadError

        plan = self.plan
        try:
            wanted = OnnxPolicy.load(plan.policy, plan.robot).metadata.run_id
        except PolicyLoadError as err:
            raise ImproveError(f"--policy: {err}") from err
        found: Path | None = None
        if plan.run is not None:
            if not (plan.run / "config.json").is_file():
                raise ImproveError(f"--run: {plan.run} is not a run directory (no config.json)")
            found = Path(plan.run)
        for cfg in sorted(plan.runs.glob("*/config.json")) if found is None and \
                plan.runs.is_dir() else []:
            try:
                if run_id(cfg.parent) == wanted:
                    found = cfg.parent
                    break
            except RunDirError:
                continue
        if found is None:
            return None
        flag = "--run" if plan.run is not None else f"--runs: the policy's run {found}"
        try:
            parent_run(found, plan.robot)
            have = run_id(found)
        except (FinetuneError, RunDirError) as err:
            raise ImproveError(f"{flag}: {str(err).removeprefix('parent run: ')}") from err
        if have != wanted:
            raise ImproveError(f"--run: {found} is run {have!r}; --policy {plan.policy} was "
                               f"exported from run {wanted!r}: give that run, or leave out "
                               "--run")
        return found

    # -- the phases -------------------------------------------------------------------------

    def _save(self) -> None:
        write_json(self.plan.out / STATE_FILE, self.state)

    def _phase(self, r: int | None, what: str, state: str, **data: Any) -> None:
        self.phase = {"round": r, "phase": what, "state": state, **data}
        self.events.publish("phase", self.phase)

    def _start_run(self) -> Path:
        """The run round 0 fine-tunes: the policy's own training run where it is at hand,
        else one made from the policy file (:mod:`policies.from_policy`), once, in
        ``start/run``."""
        if self.found is not None:
            return self.found
        from policies.from_policy import FromPolicyError, run_from_policy

        plan, state = self.plan, self.state
        run = plan.out / "start" / "run"
        if state.get("start") is not None and (run / "checkpoint.pt").is_file():
            return run
        if run.exists():  # made, but not noted in improve.json: made again
            shutil.rmtree(run)
        self._phase(None, "start", "started")
        self.note(f"start: {plan.policy}'s training run is not under {plan.runs}/: making one "
                  "from the policy (its actor; critics warmed up in the planning model, "
                  f"{plan.warmup_updates} updates)")
        t0 = time.monotonic()

        def progress(p: dict[str, Any]) -> None:
            frac, left = p.get("fraction"), p.get("seconds_left")
            self.note(f"  warming up the critics {0 if frac is None else frac * 100:3.0f}%"
                      + ("" if left is None else f", {left / 60:.1f} min left"))

        try:
            summary = run_from_policy(plan.policy, plan.robot, run,
                                      warmup_updates=plan.warmup_updates, progress=progress)
        except FromPolicyError as err:
            raise ImproveError(f"--policy: {err}; or pass its training run with --run DIR"
                               ) from err
        self.note(f"  made {run} in {time.monotonic() - t0:.0f} s (the policy's actor: "
                  f"{summary['lineage']['from_policy']['parity_max_abs_diff']:.1e} rad from "
                  "the file)")
        state["start"] = {"run": str(run.relative_to(plan.out)), "policy": str(plan.policy),
                          "warmup_updates": plan.warmup_updates}
        self._save()
        self._phase(None, "start", "done")
        return run

    def run_session(self, robot_ref: str, policy: Path, out: Path, seed: int,
                    probe: bool) -> tuple[dict[str, Any], int]:
        """Run and record one round's episodes, or the probe session, with the robot file
        ``robot_ref`` on the runner's side (the arm itself is the plan's): on the mock as
        ``fkdrl demo`` (the recording in ``out/recording``, its summary in
        ``out/summary.json``), on hardware as ``fkdrl run`` (the recording in ``out``);
        ``(summary, 0 or SAFE_STOP)``."""
        from hil.app.session import (
            REFUSED,
            STOPPED,
            HardwareRig,
            MockRig,
            Rig,
            RunPlan,
            RunSession,
            SessionError,
        )
        from policies.robot import load_robot

        plan = self.plan
        model = load_robot(robot_ref)
        overrides: dict[str, Any] = {}
        if plan.max_steps is not None:
            overrides["max_steps"] = plan.max_steps
        if plan.correction != "none":  # a probe session's poses are never corrected
            overrides["correction"] = plan.correction
        probe_deg = plan.probe_spread if probe else None
        episodes = plan.probe_episodes if probe else plan.episodes_per_round
        rig: Rig
        if plan.mock:
            rig = MockRig(model, protocol=plan.protocol or "feetech", policy_path=policy,
                          calibration_path=plan.calibration, realtime=plan.clock == "wall",
                          arm=plan.robot, realism=plan.realism,
                          realism_seed=plan.realism_seed,
                          calibrate_into=out / "calibration.json",
                          runner_overrides=overrides, probe_deg=probe_deg, note=self.note)
            recording, picture, verb = out / "recording", out / "contact_sheet.png", "demo"
        else:
            assert plan.port is not None
            rig = HardwareRig(model, port=plan.port,
                              protocol=plan.protocol or model.servos[0].family,
                              policy_path=policy, calibration_path=plan.calibration,
                              camera=plan.camera, runner_overrides=overrides,
                              probe_deg=probe_deg)
            recording, picture, verb = out, out / "contact_sheet.png", "run"
        session = RunSession(rig, RunPlan(episodes=episodes, seed=seed), recording, verb=verb,
                             picture=picture, on_episode=self.on_episode, note=self.note,
                             summary_file=out / "summary.json" if plan.mock else None)
        self._session = session
        if plan.mock:
            out.mkdir(parents=True, exist_ok=True)
        try:
            state = session.run_here(guard=self.guard)
        except SessionError as err:
            raise ImproveError(str(err)) from err
        finally:
            self._session = None
        if state == REFUSED:
            raise ImproveError(session.error or "refused")
        summary = session.summary or {}
        return summary, SAFE_STOP if state == STOPPED else 0

    def _identify(self, recordings: list[Path], rd: Path) -> tuple[Any, dict[str, Any]]:
        """The planning robot of ``identify``/``both``: a corrected file where the
        recordings observed the tool, else the robot file; and what was done."""
        from calibration.kinematics_id import (
            IdentificationError,
            Prior,
            identify_kinematics,
            write_corrected_robot,
        )
        from calibration.recorded_poses import RecordedPosesError, poses_from_recordings

        robot = self.plan.robot
        try:
            poses = poses_from_recordings(robot, recordings)
        except RecordedPosesError as err:
            self.note(f"  kinematics not identified: {err}")
            return robot, {"kinematics": None, "why": str(err)}
        try:
            rotations = poses.rotations if poses.rotation_count else None
            result = identify_kinematics(robot, poses.q, poses.positions, rotations=rotations,
                                         base="known", prior=Prior())
        except IdentificationError as err:
            self.note(f"  kinematics not identified: {err}")
            return robot, {"kinematics": None, "why": str(err)}
        corrected = write_corrected_robot(result, rd / "robot.yaml",
                                          derived_from=poses.description())
        self.note(f"  kinematics identified from {len(poses)} observed tool poses: residual "
                  f"median {result.residual_before.median_mm:.2f} -> "
                  f"{result.residual_after.median_mm:.2f} mm")
        return corrected, {"kinematics": str(rd / "robot.yaml"), "samples": len(poses),
                           "residual_mm": {"before": result.residual_before.to_dict(),
                                           "after": result.residual_after.to_dict()}}

    def _learn(self, r: int, parent: Path) -> dict[str, Any]:
        """Round ``r``'s learning, in two phases each noted in the round when done (so a
        failure in the second keeps the first): identify and fine-tune (``tuned``), then
        export."""
        from policies.export import ExportError, export_run
        from policies.finetune import FinetuneSettings, finetune

        plan, state = self.plan, self.state
        out = plan.out
        entry = state["rounds"][r]
        rd = out / f"round-{r}"
        run = rd / "run"
        tuned = entry.get("tuned")
        if tuned is None or not (run / "actor.pt").is_file():
            recordings = [out / e["session"]["recording"] for e in state["rounds"][:r + 1]]
            probes = [out / e["probe"]["recording"] for e in state["rounds"][:r + 1]
                      if e.get("probe")]
            identify = plan.strategy in ("identify", "both")
            what: dict[str, Any] = {}
            robot = plan.robot
            if identify:
                robot, what = self._identify(recordings + probes, rd)
            # finetune and both: the recorded transitions in the batches, and a residual
            # head on the actor fitted to what the recorded episodes missed as the judge
            # measured it (policies.residual); identify: the planning model only.
            tune = plan.strategy != "identify"
            settings = FinetuneSettings(judge=plan.judge, arrival=identify,
                                        real_ratio=0.25 if tune else 0.0, residual=tune)
            if run.exists():  # fine-tuned, but not noted in improve.json: fine-tuned again
                shutil.rmtree(run)
            t0 = time.monotonic()

            def progress(p: dict[str, Any]) -> None:
                # A line every log_seconds, also when the output goes to a file.
                frac, left = p.get("fraction"), p.get("seconds_left")
                self.note(f"  fine-tuning {0 if frac is None else frac * 100:3.0f}%"
                          + ("" if left is None else f", {left / 60:.1f} min left"))

            # Written into round-R/run.partial and renamed to round-R/run when whole (a
            # cut-off fine-tune's work folder is replaced); the run's id and lineage name
            # round-R/run.
            summary = finetune(parent, recordings, run, robot=robot, algo=plan.algo,
                               settings=settings, updates=plan.updates, progress=progress,
                               probes=probes)
            self.note(f"  fine-tuned {summary['updates']} updates on "
                      f"{summary['lineage']['transitions']} recorded steps in "
                      f"{time.monotonic() - t0:.0f} s -> {run}")
            head = summary["lineage"].get("residual")
            if head:
                self.note(f"  residual head fitted to {head['episodes']} episodes (judged miss "
                          f"median {head['miss_mm_median']:.2f} mm): rms per joint "
                          + " ".join(f"{a:.2f}" for a in head["target_rms_deg"]) + " -> "
                          + " ".join(f"{b:.2f}" for b in head["left_rms_deg"]) + " deg")
            tuned = {**what, "run": str(run.relative_to(out)),
                     "robot": robot.source.removeprefix("builtin:"),
                     "transitions": summary["lineage"]["transitions"],
                     "updates": summary["updates"]}
            entry["tuned"] = tuned
            self._save()
        nxt = out / f"round-{r + 1}"
        nxt.mkdir(parents=True, exist_ok=True)
        try:
            export_run(run, nxt / "policy.onnx")
        except ExportError as err:
            raise ImproveError(f"round {r}: the fine-tuned run {run} did not export: {err}. "
                               "The recordings and that run are kept: run the same command "
                               "to export it again, or export it yourself (fkdrl export --run "
                               f"{run} --out FILE.onnx) and start a new improve from that file"
                               ) from err
        self.note(f"  exported -> {nxt / 'policy.onnx'}")
        return {**tuned, "policy": str((nxt / "policy.onnx").relative_to(out))}

    def _stopped(self) -> bool:
        if self._stop.is_set():
            self.ended = "stopped"
            return True
        return False

    def _rounds(self) -> int:
        """The rounds, under the lock."""
        from policies.finetune import FinetuneError

        plan = self.plan
        out = plan.out
        state = self.state = load_state(out, plan.settings())
        parent = None if state["rounds"] and state["rounds"][0].get("learned") else \
            self._start_run()
        rounds = state["rounds"]
        for r in range(plan.rounds + 1):
            if r == len(rounds):
                prev = rounds[r - 1]["learned"] if r else None
                rounds.append({"round": r,
                               "policy": prev["policy"] if prev else
                               str(Path(plan.policy).resolve()),
                               "robot": prev["robot"] if prev else
                               plan.robot.source.removeprefix("builtin:"),
                               "session": None, "learned": None})
                self._save()
            entry = rounds[r]
            rd = out / f"round-{r}"
            rd.mkdir(parents=True, exist_ok=True)
            policy = Path(entry["policy"])
            policy = policy if policy.is_absolute() else out / policy
            phases = [("probe", True)] if r == 0 and plan.probe_episodes else []
            for key, probe in [*phases, ("session", False)]:
                if entry.get(key) is not None:
                    continue
                if self._stopped():
                    return SAFE_STOP
                folder = rd / key
                if folder.exists():  # cut off last time: kept aside, run again
                    folder.rename(rd / f"{key}.incomplete-{time.strftime('%Y%m%dT%H%M%S')}")
                count = plan.probe_episodes if probe else plan.episodes_per_round
                self.note(f"round {r}: {count} {'probe ' if probe else ''}episodes with "
                          f"{policy}")
                self._phase(r, key, "started")
                seed = plan.seed * 1000 + (PROBE_SEED if probe else r)
                summary, code = self.session_fn(entry["robot"], policy, folder, seed, probe)
                stops = [st.get("cause") for st in summary.get("safe_stops", [])]
                end_if_signalled(stops)
                if code != 0 and not (plan.go_on_after_stop and code == SAFE_STOP):
                    self.ended = (f"round {r}: the {key} stopped (exit {code}); run the same "
                                  "command to run it again, or add --go-on-after-stop to "
                                  "learn from what it recorded")
                    self._phase(r, key, "stopped", code=code)
                    return SAFE_STOP
                recording = folder / "recording" if plan.mock else folder
                entry[key] = figures(summary, recording.relative_to(out))
                if code != 0:
                    entry[key]["safe_stops"] = stops
                    self.note(f"round {r}: the {key} stopped safely "
                              f"({'; '.join(map(str, stops))}); learning from what it "
                              "recorded (--go-on-after-stop)")
                self._save()
                self._phase(r, key, "done", figures=entry[key])
            if r == plan.rounds:
                break
            if entry["learned"] is None:
                if self._stopped():
                    return SAFE_STOP
                recorded = sum(int(e[k].get("episodes") or 0) for e in rounds[:r + 1]
                               for k in ("probe", "session") if e.get(k))
                self.note(f"round {r}: learning ({plan.strategy}) from {recorded} recorded "
                          "episodes")
                self._phase(r, "learn", "started")
                assert parent is not None  # round 0: the start run; later: the last round's
                try:
                    entry["learned"] = self._learn(r, parent)
                except FinetuneError as err:
                    raise ImproveError(f"round {r}: fine-tuning refused: {err}") from err
                self._save()
                self._phase(r, "learn", "done", learned=entry["learned"])
            parent = out / entry["learned"]["run"]
        return 0

