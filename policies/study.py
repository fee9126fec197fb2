"""A study: many independent training runs of ``fkdrl train``, one per (robot, algorithm, seed).

A study measures the paper's comparison (DDPG/TD3/SAC against FK-DDPG/FK-TD3/FK-SAC on the
4-DOF and 7-DOF arms, averaged over seeds) together with the baselines that separate its
ingredients: the *update-matched* plain algorithm (as many gradient updates per environment
step as the FK variant performs, no planning) and the *FK-gradient* variant (``fkg-*``).
Every run is the code path of ``fkdrl train``: :func:`policies.algos.config.build_config`
then :func:`policies.algos.trainer.train` with its deterministic evaluation on the run's fixed
seeded target set; after training, the best actor is tested on ``test_episodes`` episodes of
the fixed seeded test set of ``fkdrl eval`` (seed 12345, the paper's "100 trials"), which is
not the set the best actor was selected on.

Layout of a study directory::

    study.json                       the manifest (below), rewritten atomically
    study.lock                       held (flock) while an invocation runs, naming it
                                     (:mod:`policies.locks`, the lock of every output folder)
    workers.lock                     held (shared flock) by every local worker while it lives
    runs/ROBOT/LABEL/seedS/          a finished run: config.json, metrics.csv, actor.pt,
                                     summary.json, result.json (what the report reads)
    work/ROBOT/LABEL/seedS/          a run in progress (or killed); never read by the report

``LABEL`` is the algorithm, or ``ALGO-um`` for the update-matched baseline of a plain one.

Resuming. A run is finished when ``runs/.../result.json`` describes it (:func:`check_result`:
the robot, algorithm and seed of its directory and of the manifest, the manifest's number of
test episodes, rates in [0, 1]) and the run's ``config.json``, ``metrics.csv`` and
``actor.pt`` are there; a run that fails this is named and trained again. The run trains in
``work/``, writes ``result.json`` there (atomically), drops its checkpoint and replay buffer
(useless once the run is over) and is moved into ``runs/`` by one directory rename. A study
that is killed leaves finished runs in ``runs/`` and at most ``workers`` directories in
``work/``; the next invocation skips the finished ones and resumes the others from their last
checkpoint (:func:`resumable`: a checkpoint of the same run configuration). A study stopped
with SIGINT or SIGTERM loses no training (each worker saves after its round in progress,
:func:`init_worker`); one killed outright loses what its runs trained since their last
periodic checkpoint (every ``checkpoint_minutes`` of training, 2 by default). A run that was
trained and tested but not yet moved into ``runs/`` is moved there. A run's
budget is the whole run's, over all the invocations it took, and a resumed run is the run that
was not interrupted (:mod:`policies.algos.trainer`, "Resuming"): the same updates, weights and
evaluation figures, whenever and however often it was killed; only its wall-clock figures
differ (``summary.minutes`` and the ``time_s`` column count the training seconds that were
kept, not those lost after the last checkpoint). ``result.json`` says where a run was resumed
(``resumed_from``: its episodes, steps and updates then; ``null`` for a run trained in one
go). A work directory without a usable checkpoint (none yet, another configuration) is
emptied and its run started from scratch; one whose checkpoint turns out damaged starts again
too, and its ``result.json`` says why (``restarted``). Ray tasks train in a temporary
directory of their node, so an interrupted Ray run starts again from scratch.

Workers die with their study. A local worker asks the kernel to kill it when the study's
process ends (``PR_SET_PDEATHSIG`` on Linux) and, on every system, watches its parent's pid
and exits once it changes, so a study killed with SIGKILL (an out-of-memory kill, a closed
terminal) leaves no worker training on. Each worker holds ``workers.lock`` (shared) while it
lives, and an invocation, once it holds ``study.lock``, waits for that lock to be free before
it starts anything, so it never runs beside a killed invocation's workers.

Results that last. A study directory holds actors and TensorBoard files and is not meant for
the repository; :func:`collect_results` (``fkdrl study --results-into DIR``, after every
finished run) copies the manifest and each finished run's ``result.json``, ``metrics.csv``
and ``config.json`` into a folder that is (:class:`ResultsDir`), which ``fkdrl report``
reads as it reads the study.

Engines. Local worker processes by default (``concurrent.futures`` with the ``spawn`` start
method: no fork of a process that holds torch threads), each limited to one torch thread;
or a Ray cluster (:func:`run_study` with ``ray_address``). A Ray task trains into a temporary
directory on its node and returns the finished run's files, so the driver writes the same
``runs/`` layout whether or not the nodes share a filesystem. Scheduling is the pool's or
Ray's; this module only lists the runs and collects their results.

This module imports no torch at module level: the spawn workers import it inside
:func:`train_one`.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import math
import os
import platform
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

from policies.jsonfile import read_json

STUDY_FORMAT = "fkdrl-study/1"
TEST_SEED = 12345
"""Seed of the test episodes: that of ``fkdrl eval``, so a run's test figure can be re-measured
with ``fkdrl eval --run DIR``."""
PLAIN = ("ddpg", "td3", "sac")
UM_SUFFIX = "-um"
KEEP_FILES = ("config.json", "metrics.csv", "actor.pt", "summary.json", "result.json")
"""What a finished run keeps (its checkpoint, buffer and state are dropped), besides the
TensorBoard scalars (``tb/``) that training writes when TensorBoard is installed."""


FINISHED_FILES = ("config.json", "metrics.csv", "actor.pt")
"""What a finished run holds beside ``result.json``: its configuration (``fkdrl eval --run``),
its evaluation curve (the report) and its best actor."""
SEED_DIR = re.compile(r"seed(0|[1-9][0-9]*)")


class StudyError(ValueError):
    """A study cannot be run as asked (bad option, a directory holding another study)."""


@dataclass(frozen=True)
class Rejected:
    """A directory under ``runs/`` that is not a finished run of the study, and why."""

    path: Path
    why: str

    def line(self) -> str:
        return f"rejected {self.path}: {self.why}"


# -- what a study is ------------------------------------------------------------------------


@dataclass(frozen=True)
class Budget:
    """The budget of each run, as in ``fkdrl train`` (several: whichever ends first);
    ``until_success``: a run also stops at the first evaluation with at least that success
    rate, the budget being then its cap (``fkdrl train --until-success``)."""

    steps: int | None = None
    episodes: int | None = None
    minutes: float | None = None
    until_success: float | None = None

    def __post_init__(self) -> None:
        if self.steps is None and self.episodes is None and self.minutes is None:
            raise StudyError("give a budget per run: steps, episodes or minutes")
        for name in ("steps", "episodes", "minutes"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise StudyError(f"budget {name} must be > 0, got {v}")
        if self.until_success is not None and not 0 < self.until_success <= 1:
            raise StudyError(f"until_success must be a fraction in (0, 1], got "
                             f"{self.until_success!r:.40}")

    def describe(self) -> str:
        parts = []
        if self.steps is not None:
            parts.append(f"{self.steps:,} env steps")
        if self.episodes is not None:
            parts.append(f"{self.episodes:,} episodes")
        if self.minutes is not None:
            parts.append(f"{self.minutes:g} min")
        until = ("" if self.until_success is None else
                 f", until {self.until_success * 100:g}% eval success")
        return " or ".join(parts) + " per run" + until


@dataclass(frozen=True)
class RunSpec:
    """One training run of a study."""

    robot: str
    algo: str
    seed: int
    update_matched: bool = False

    @property
    def label(self) -> str:
        """The algorithm as the study names it: ``td3``, ``fk-td3``, ``td3-um``."""
        return self.algo + (UM_SUFFIX if self.update_matched else "")

    @property
    def robot_name(self) -> str:
        """The robot as the study names it: a built-in name, or a robot file's stem."""
        return robot_name(self.robot)

    @property
    def key(self) -> str:
        """The run's place in the study: ``arm4/td3-um/seed0``."""
        return f"{self.robot_name}/{self.label}/seed{self.seed}"


def robot_name(robot: str) -> str:
    """``arm4`` -> ``arm4``; ``robots/my_arm.yaml`` -> ``my_arm``."""
    return Path(robot).stem if Path(robot).suffix in (".yaml", ".yml") or "/" in robot \
        else robot


def parse_label(label: str) -> tuple[str, bool]:
    """``td3-um`` -> ``("td3", True)``; ``fk-td3`` -> ``("fk-td3", False)``."""
    from policies.algos.config import ALGOS

    um = label.endswith(UM_SUFFIX)
    algo = label[: -len(UM_SUFFIX)] if um else label
    if algo not in ALGOS:
        raise StudyError(f"unknown algorithm {repr(label)[:40]}; choose from {list(ALGOS)} or a "
                         f"plain one with {UM_SUFFIX!r} (update-matched), e.g. td3{UM_SUFFIX}")
    if um and algo not in PLAIN:
        raise StudyError(f"{label!r}: the update-matched baseline exists for the plain "
                         f"algorithms {list(PLAIN)} only")
    return algo, um


@dataclass(frozen=True)
class StudySpec:
    """The runs of a study and how each is trained (written to ``study.json``)."""

    robots: tuple[str, ...]
    labels: tuple[str, ...]
    seeds: tuple[int, ...]
    budget: Budget
    env: str = "fk"
    preset: str = "fast"
    overrides: tuple[str, ...] = ()
    test_episodes: int = 100

    def __post_init__(self) -> None:
        for name in ("robots", "labels", "seeds"):
            values = getattr(self, name)
            if not values:
                raise StudyError(f"a study needs at least one of {name}")
            if len(set(values)) != len(values):
                raise StudyError(f"{name} lists a value twice: {list(values)}")
        for label in self.labels:
            parse_label(label)
        names = [robot_name(r) for r in self.robots]
        if len(set(names)) != len(names):
            raise StudyError(f"robots {list(self.robots)} share a name ({names}); a study "
                             f"keys its runs by robot name")
        if self.env not in ("fk", "pybullet"):
            raise StudyError(f"unknown env {self.env!r}; choose 'fk' or 'pybullet'")
        if self.test_episodes < 1:
            raise StudyError(f"test_episodes must be >= 1, got {self.test_episodes}")

    def runs(self) -> list[RunSpec]:
        """Every run, seed-major (the first seed of every algorithm first), so that a study
        stopped early holds whole seeds of the comparison rather than whole algorithms."""
        out = []
        for seed in self.seeds:
            for robot in self.robots:
                for label in self.labels:
                    algo, um = parse_label(label)
                    out.append(RunSpec(robot, algo, seed, um))
        return out

    def training(self) -> dict[str, Any]:
        """What must match between invocations of one study (the runs may grow)."""
        return {"budget": asdict(self.budget), "env": self.env, "preset": self.preset,
                "overrides": list(self.overrides), "test_episodes": self.test_episodes}

    def to_dict(self) -> dict[str, Any]:
        return {"robots": list(self.robots), "algorithms": list(self.labels),
                "seeds": list(self.seeds), **self.training()}


def with_update_matched(labels: Iterable[str]) -> tuple[str, ...]:
    """``labels`` plus the update-matched baseline of each plain algorithm among them, each
    placed after its algorithm: ``td3, fk-td3`` -> ``td3, td3-um, fk-td3``."""
    labels = list(labels)
    out: list[str] = []
    for label in labels:
        if label not in out:
            out.append(label)
        if label in PLAIN and label + UM_SUFFIX not in labels:
            out.append(label + UM_SUFFIX)
    return tuple(out)


def build_run_config(study: StudySpec, run: RunSpec) -> Any:
    """The :class:`~policies.algos.config.TrainConfig` of one run (as ``fkdrl train`` builds
    it); raises :class:`StudyError` naming the run on a bad setting."""
    from policies.algos.config import ConfigError, build_config, check_budget
    from policies.onnx_policy import PolicyLoadError, check_trainable
    from policies.robot import RobotModelError, load_robot

    try:
        model = load_robot(run.robot)
        cfg = build_config(robot=model, algo=run.algo, env=study.env, preset=study.preset,
                           seed=run.seed, overrides=list(study.overrides),
                           update_matched=run.update_matched)
        check_trainable(cfg.task, cfg.step)
        check_budget(cfg, steps=study.budget.steps, episodes=study.budget.episodes)
    except (ConfigError, RobotModelError, PolicyLoadError) as err:
        raise StudyError(f"{run.key}: {err}") from err
    return cfg


# -- one run (runs in a worker process) -----------------------------------------------------


def write_json_atomic(path: Path, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` so that a reader sees the old file or the new one,
    never half of one (a temporary file in the same folder, flushed, then renamed)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def limit_threads() -> None:
    """One thread for every math library, set before torch is imported (training sets torch's
    own count from the run configuration, one by default)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"


PR_SET_PDEATHSIG = 1
"""``prctl`` option: the signal the kernel sends this process when its parent thread ends
(``<linux/prctl.h>``; see prctl(2))."""
PARENT_POLL_S = 0.5
"""How often a worker checks that its study still runs (where no death signal is set)."""
WORKER_GRACE_S = 10.0
"""How long an invocation waits for a killed invocation's workers to go (they poll their
parent every :data:`PARENT_POLL_S`) before it refuses to start."""

_worker_lock: Any = None
"""A worker's open ``workers.lock``: kept open (so locked) for the life of the process."""


def die_with_parent(parent_pid: int, poll_s: float = PARENT_POLL_S) -> None:
    """Make this process end when ``parent_pid`` (its parent) does.

    On Linux the kernel sends SIGKILL at once (``PR_SET_PDEATHSIG``; it fires when the parent
    *thread* that started this process ends, which for the study is its main thread). On
    every system a daemon thread polls ``os.getppid()``: a process whose parent died is
    re-parented, so its parent pid changes. A worker's state is its run's work directory,
    which the next invocation restarts, so nothing is lost by exiting without cleanup."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before the death signal was set
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(poll_s)
        os._exit(1)

    threading.Thread(target=watch, name="fkdrl-study-parent", daemon=True).start()


_stop_asked = False
"""Set in a local worker by SIGTERM or SIGINT (:func:`init_worker`): its run stops after the
round in progress, with a checkpoint."""


def _ask_stop(signum: int, frame: object) -> None:
    global _stop_asked
    del signum, frame
    _stop_asked = True


def _stopping() -> bool:
    return _stop_asked


def init_worker(parent_pid: int, lock_path: str) -> None:
    """Initializer of a local worker: one thread per math library, die with the study, hold
    ``workers.lock`` (shared) for as long as this process lives, and take SIGTERM (the
    study's stop) and SIGINT (Ctrl-C, which reaches every process of the terminal's group) as
    a request to end the run after its round in progress, with a checkpoint, so that a
    stopped study loses no training. SIGKILL, and the study's death (``die_with_parent``),
    end it at once: the run then resumes from its last periodic checkpoint."""
    global _worker_lock
    limit_threads()
    die_with_parent(parent_pid)
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, _ask_stop)
    fh = open(lock_path, "a+", encoding="utf-8")  # noqa: SIM115 -- held until the process ends
    fcntl.flock(fh, fcntl.LOCK_SH)
    _worker_lock = fh


RESUMABLE_FORMAT = 2
"""The checkpoint format (``state.json``'s ``format``) a study resumes from: one that holds
the trainer's whole state (:data:`policies.algos.trainer.CHECKPOINT_FORMAT`). A checkpoint of
an earlier fkdrl resumes with new episodes, so its run is trained again from scratch."""


def resumable(run_dir: Path, cfg: Any) -> bool:
    """Whether ``run_dir`` holds a checkpoint of a run trained with ``cfg`` (a
    :class:`~policies.algos.config.TrainConfig`) that resumes as the uninterrupted run: its
    ``config.json`` is ``cfg``'s (versions and run id aside), ``state.json`` says format
    :data:`RESUMABLE_FORMAT`, and ``checkpoint.pt`` and ``buffer.npz`` (or, a save killed
    between its renames, ``checkpoint.pt.tmp``) are there. Read without torch."""
    run_dir = Path(run_dir)
    try:
        data = read_json(run_dir / "config.json")
        state = read_json(run_dir / "state.json")
    except (OSError, ValueError):
        return False
    if not isinstance(data, dict) or not isinstance(state, dict) or \
            state.get("format") != RESUMABLE_FORMAT:
        return False
    data.pop("versions", None)
    data.pop("run_id", None)
    if data != json.loads(json.dumps(cfg.to_dict())):
        return False
    return (run_dir / "buffer.npz").is_file() and any(
        (run_dir / n).is_file() for n in ("checkpoint.pt", "checkpoint.pt.tmp"))


def train_one(study: dict[str, Any], run: dict[str, Any], run_dir: str) -> dict[str, Any]:
    """Train one run into ``run_dir`` (empty, or holding that run's checkpoint, from which it
    resumes), test its best actor and write ``result.json``; drops the checkpoint and buffer.
    Returns the result. The budget is the whole run's (:func:`policies.algos.trainer.train`
    with ``whole_run``), so a run resumed any number of times ends as the uninterrupted one.

    Arguments are plain dicts so the call pickles for a process pool and for Ray alike."""
    from policies.algos.trainer import CheckpointError, train
    from policies.evaluate import evaluate_run

    spec = study_from_dict(study)
    rs = RunSpec(**run)
    cfg = build_run_config(spec, rs)
    out = Path(run_dir)
    resume = out.is_dir() and resumable(out, cfg)
    resumed_from: dict[str, Any] | None = None
    if resume:  # state.json: the checkpoint's counters, a readable copy
        before = read_json(out / "state.json")
        resumed_from = {k: before.get(k) for k in ("episodes", "env_steps", "updates")}
    else:
        out.mkdir(parents=True, exist_ok=False)
    t0 = time.monotonic()
    b = spec.budget

    def go(resume: bool) -> dict[str, Any]:
        return train(cfg, out, steps=b.steps, episodes=b.episodes, minutes=b.minutes,
                     progress=False, until_success=b.until_success, resume=resume,
                     whole_run=True, stop=_stopping)

    restarted = None
    try:
        summary = go(resume)
    except CheckpointError as err:
        # A checkpoint that cannot be resumed (damaged on disk): the run starts again rather
        # than fail at every invocation; its result says why.
        restarted, resumed_from = str(err), None
        shutil.rmtree(out)
        out.mkdir(parents=True)
        summary = go(False)
    if summary["stopped"] == "interrupted":  # the study is stopping: no result, the checkpoint
        raise StudyError(f"{rs.key}: stopped by a signal at {summary['episodes']:,} "
                         "episodes; its checkpoint is kept for the next invocation")
    train_wall = time.monotonic() - t0
    test = evaluate_run(out, episodes=spec.test_episodes, env=spec.env, seed=TEST_SEED)
    test.pop("run", None)
    summary.pop("run", None)
    result = {"run": asdict(rs), "key": rs.key, "label": rs.label, "summary": summary,
              "test": test, "train_wall_s": round(train_wall, 2),
              "wall_s": round(time.monotonic() - t0, 2), "host": platform.node(),
              "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "resumed_from": resumed_from, "restarted": restarted}
    for name in ("checkpoint.pt", "buffer.npz", "state.json"):
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()
    write_json_atomic(out / "result.json", result)
    return result


def _check_number(value: Any, name: str, lo: float, hi: float = math.inf,
                  integer: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or (
            integer and not isinstance(value, int)):
        raise StudyError(f"result.json: {name} must be {'an integer' if integer else 'a number'}"
                         f", got {value!r:.40}")
    if not (math.isfinite(value) and lo <= value <= hi):
        bound = f"in [{lo:g}, {hi:g}]" if math.isfinite(hi) else f">= {lo:g}"
        raise StudyError(f"result.json: {name} must be {bound}, got {value!r}")


def check_result(res: Any, run: RunSpec, study: StudySpec) -> None:
    """Refuse (:class:`StudyError`, naming the field) a ``result.json`` that is not the result
    of ``run`` of ``study``: another robot, algorithm or seed than its directory, another
    number of test episodes than the manifest, a rate outside [0, 1], a count or a time that
    is negative or not a number, a missing field."""
    if not isinstance(res, dict):
        raise StudyError(f"result.json holds a {type(res).__name__}, not a run's result")
    try:
        said = res["run"]
        if not isinstance(said, dict):
            raise StudyError("result.json: run must be an object")
        for name, want in (("robot", run.robot_name), ("algo", run.algo), ("seed", run.seed),
                           ("update_matched", run.update_matched)):
            got = robot_name(str(said["robot"])) if name == "robot" else said[name]
            if got != want or type(got) is not type(want):
                raise StudyError(f"result.json says {name} {got!r}, its directory "
                                 f"{run.key} is {want!r}")
        for name, want in (("key", run.key), ("label", run.label)):
            if res[name] != want:
                raise StudyError(f"result.json says {name} {res[name]!r}, its directory is "
                                 f"{want!r}")
        test, summary = res["test"], res["summary"]
        if not isinstance(test, dict) or not isinstance(summary, dict):
            raise StudyError("result.json: test and summary must be objects")
        _check_number(test["success_rate"], "test.success_rate", 0.0, 1.0)
        _check_number(test["average_reward"], "test.average_reward", -math.inf)
        _check_number(test["pos_error_mm"]["p50"], "test.pos_error_mm.p50", 0.0)
        if test["episodes"] != study.test_episodes:
            raise StudyError(f"result.json: tested on {test['episodes']!r} episodes, the study "
                             f"on {study.test_episodes}")
        _check_number(summary["best_eval_success"], "summary.best_eval_success", 0.0, 1.0)
        _check_number(summary["env_steps"], "summary.env_steps", 0, integer=True)
        _check_number(summary["updates"], "summary.updates", 0, integer=True)
        _check_number(summary["minutes"], "summary.minutes", 0.0)
        _check_number(res["train_wall_s"], "train_wall_s", 0.0)
    except KeyError as err:
        raise StudyError(f"result.json: missing field {err}") from None
    except TypeError as err:
        raise StudyError(f"result.json: a field of the wrong kind ({err})") from None


def _collect_files(run_dir: Path) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    for path in sorted(run_dir.rglob("*")):
        if path.is_file():
            files[path.relative_to(run_dir).as_posix()] = path.read_bytes()
    return files


def train_one_remote(study: dict[str, Any], run: dict[str, Any]) -> dict[str, Any]:
    """Ray task: :func:`train_one` in a temporary directory of the node; returns the result
    and the finished run's files (a few hundred kB), so no shared filesystem is needed."""
    limit_threads()
    with tempfile.TemporaryDirectory(prefix="fkdrl-study-") as tmp:
        run_dir = Path(tmp) / "run"
        result = train_one(study, run, str(run_dir))
        return {"result": result, "files": _collect_files(run_dir)}


# -- the study directory --------------------------------------------------------------------


def study_from_dict(data: dict[str, Any]) -> StudySpec:
    try:
        return StudySpec(robots=tuple(data["robots"]), labels=tuple(data["algorithms"]),
                         seeds=tuple(int(s) for s in data["seeds"]),
                         budget=Budget(**data["budget"]), env=data["env"],
                         preset=data["preset"], overrides=tuple(data["overrides"]),
                         test_episodes=int(data["test_episodes"]))
    except (KeyError, TypeError, ValueError) as err:
        if isinstance(err, StudyError):
            raise
        raise StudyError(f"study definition: missing or bad field ({err})") from err


def machine() -> dict[str, Any]:
    """The computer a study ran on: what its timings mean."""
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    mem_gib = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("MemTotal:"):
                mem_gib = round(int(line.split()[1]) / 2**20, 1)
    return {"host": platform.node(), "cpu_count": os.cpu_count(), "cpu_model": model,
            "memory_gib": mem_gib, "system": f"{platform.system()} {platform.release()}",
            "python": platform.python_version()}


def versions() -> dict[str, str]:
    from policies.algos.trainer import versions as train_versions

    return train_versions()


class StudyDir:
    """A study directory: its manifest, finished runs and runs in progress."""

    finished_files: tuple[str, ...] = FINISHED_FILES
    """What a finished run holds beside ``result.json`` (:class:`ResultsDir`: fewer)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.after_commit: Callable[[RunSpec], None] | None = None
        """Called with every run :meth:`commit` has moved into ``runs/``."""

    @property
    def manifest_path(self) -> Path:
        return self.root / "study.json"

    def run_dir(self, run: RunSpec) -> Path:
        return self.root / "runs" / run.key

    def work_dir(self, run: RunSpec) -> Path:
        return self.root / "work" / run.key

    def check_place(self) -> None:
        """Refuse a study directory inside a training run (or a run's own directory) or
        inside another study: its files would be taken for the run's, or for the other
        study's runs."""
        root = self.root.resolve()
        for folder in (root, *root.parents):
            if (folder / "config.json").is_file() and any(
                    (folder / name).exists() for name in ("metrics.csv", "checkpoint.pt",
                                                          "actor.pt")):
                raise StudyError(f"{self.root} is inside the training run {folder}; give the "
                                 "study a directory of its own")
            if folder != root and (folder / "study.json").is_file():
                raise StudyError(f"{self.root} is inside the study {folder}; give the study "
                                 "a directory of its own")

    def finished(self, run: RunSpec, study: StudySpec) -> bool:
        """Whether ``run`` is a finished run of ``study`` (:meth:`read_result` accepts it)."""
        try:
            self.read_result(run, study)
        except StudyError:
            return False
        return True

    def run_of(self, run_dir: Path, study: StudySpec) -> RunSpec:
        """The run of ``study`` that ``runs/ROBOT/LABEL/seedS`` stands for; :class:`StudyError`
        saying why when it stands for none."""
        robot, label, seed_dir = Path(run_dir).relative_to(self.root / "runs").parts
        m = SEED_DIR.fullmatch(seed_dir)
        if m is None:
            raise StudyError(f"{seed_dir!r} is not a seed directory (seed0, seed1, ...)")
        seed = int(m.group(1))
        robots = {robot_name(r): r for r in study.robots}
        if robot not in robots:
            raise StudyError(f"robot {robot!r} is not in the study ({', '.join(robots)})")
        if label not in study.labels:
            raise StudyError(f"algorithm {label!r} is not in the study "
                             f"({', '.join(study.labels)})")
        if seed not in study.seeds:
            raise StudyError(f"seed {seed} is not in the study "
                             f"({', '.join(map(str, study.seeds))})")
        algo, um = parse_label(label)
        return RunSpec(robots[robot], algo, seed, um)

    def read_result(self, run: RunSpec, study: StudySpec, run_dir: Path | None = None
                    ) -> dict[str, Any]:
        """``result.json`` of the finished ``run`` (in ``run_dir``, by default its place in
        ``runs/``), checked (:func:`check_result`) with the run's other files present;
        :class:`StudyError` saying why otherwise."""
        run_dir = self.run_dir(run) if run_dir is None else run_dir
        path = run_dir / "result.json"
        if not path.is_file():
            raise StudyError("no result.json")
        try:
            res = read_json(path, allow_nan=True)
        except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
            raise StudyError(f"result.json is damaged ({err})") from err
        check_result(res, run, study)
        missing = [n for n in self.finished_files if not (run_dir / n).is_file()
                   or (run_dir / n).stat().st_size == 0]
        if missing:
            raise StudyError(f"missing or empty {', '.join(missing)}")
        return dict(res)

    def scan(self, study: StudySpec) -> tuple[list[dict[str, Any]], list[Rejected]]:
        """Every directory ``runs/ROBOT/LABEL/SEED``: the results of the finished runs of
        ``study`` (in a stable order) and the directories rejected, each with why."""
        accepted: list[dict[str, Any]] = []
        rejected: list[Rejected] = []
        for run_dir in sorted((self.root / "runs").glob("*/*/*")):
            if not run_dir.is_dir():
                continue
            try:
                accepted.append(self.read_result(self.run_of(run_dir, study), study))
            except StudyError as err:
                rejected.append(Rejected(run_dir, str(err)))
        return accepted, rejected

    def read_manifest(self) -> dict[str, Any] | None:
        if not self.manifest_path.exists():
            return None
        try:
            data = read_json(self.manifest_path, allow_nan=True)
        except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
            raise StudyError(f"{self.manifest_path}: not a readable study manifest "
                             f"({err})") from err
        if not isinstance(data, dict) or data.get("format") != STUDY_FORMAT:
            format_ = data.get("format") if isinstance(data, dict) else None
            raise StudyError(f"{self.manifest_path}: not a study manifest (format "
                             f"{repr(format_)[:40]}, expected {STUDY_FORMAT!r})")
        # The parts every reader takes as they are written: a manifest of another shape is
        # damage, named here rather than met as a TypeError deep in the report.
        for key, kind in (("study", dict), ("invocations", list)):
            if not isinstance(data.get(key), kind):
                raise StudyError(f"{self.manifest_path}: not a study manifest ({key} is "
                                 f"{type(data.get(key)).__name__}, not {kind.__name__})")
        if not all(isinstance(inv, dict) for inv in data["invocations"]):
            raise StudyError(f"{self.manifest_path}: not a study manifest (an invocation is "
                             "not an object)")
        return data

    def spec(self) -> StudySpec:
        data = self.read_manifest()
        if data is None:
            raise StudyError(f"{self.root} is not a study (no study.json)")
        return study_from_dict(data["study"])

    def begin(self, study: StudySpec, invocation: dict[str, Any]) -> dict[str, Any]:
        """Create or extend the manifest for this invocation. The training settings (budget,
        env, preset, overrides) must equal the recorded ones; robots, algorithms and seeds
        may grow (the manifest keeps the union)."""
        self.root.mkdir(parents=True, exist_ok=True)
        data = self.read_manifest()
        if data is None:
            data = {"format": STUDY_FORMAT, "study": study.to_dict(),
                    "created": invocation["started"], "invocations": []}
        else:
            old = study_from_dict(data["study"])
            if old.training() != study.training():
                diff = sorted(k for k, v in study.training().items() if old.training()[k] != v)
                raise StudyError(f"{self.root} holds a study trained with other settings "
                                 f"({', '.join(diff)} differ from study.json); use another "
                                 f"--out or the original settings")
            merged = StudySpec(
                robots=_union(old.robots, study.robots), labels=_union(old.labels, study.labels),
                seeds=_union(old.seeds, study.seeds), budget=old.budget, env=old.env,
                preset=old.preset, overrides=old.overrides, test_episodes=old.test_episodes)
            data["study"] = merged.to_dict()
        data["invocations"].append(invocation)
        write_json_atomic(self.manifest_path, data)
        return data

    def end(self, status: str, counts: dict[str, int]) -> None:
        data = self.read_manifest()
        if data is None:
            return
        data["invocations"][-1].update(
            ended=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), status=status, **counts)
        write_json_atomic(self.manifest_path, data)

    @property
    def workers_lock_path(self) -> Path:
        return self.root / "workers.lock"

    @contextlib.contextmanager
    def lock(self, grace_s: float = WORKER_GRACE_S, clock: Callable[[], float] = time.monotonic,
             sleep: Callable[[float], None] = time.sleep) -> Iterator[None]:
        """Hold the folder's lock (:func:`policies.locks.hold`: ``study.lock``, naming this
        process, released by the kernel if it dies; held by another process, a
        :class:`StudyError` naming that one), once no worker of an earlier invocation holds
        ``workers.lock``: waits up to ``grace_s`` for such workers to exit (a killed study's
        workers do within a second), then refuses."""
        from policies.locks import FolderBusyError, hold

        with contextlib.ExitStack() as stack:
            try:
                stack.enter_context(hold(self.root, "fkdrl study"))
            except FolderBusyError as err:
                raise StudyError(str(err)) from None
            self._wait_for_old_workers(grace_s, clock, sleep)
            yield

    def _wait_for_old_workers(self, grace_s: float, clock: Callable[[], float],
                              sleep: Callable[[float], None]) -> None:
        try:
            # Only a study's workers create it (other writers share this lock: no new file).
            wl = self.workers_lock_path.open(encoding="utf-8")
        except FileNotFoundError:
            return
        with wl:
            deadline = clock() + grace_s
            while True:
                try:
                    fcntl.flock(wl, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if clock() >= deadline:
                        raise StudyError(
                            f"{self.root}: workers of an earlier fkdrl study are still "
                            f"running (they hold {self.workers_lock_path}); wait for them to "
                            "exit") from None
                    sleep(0.1)
            # Free again for this invocation's workers (which take it shared).
            fcntl.flock(wl, fcntl.LOCK_UN)

    def prepare(self, run: RunSpec, study: StudySpec | None = None) -> Path:
        """The work directory for ``run``: kept when it holds that run's checkpoint (of
        ``study``'s settings; the run resumes from it), otherwise emptied (a killed attempt's
        leftovers removed)."""
        work = self.work_dir(run)
        if study is not None and work.is_dir() and resumable(work, build_run_config(study, run)):
            return work
        if work.exists():
            shutil.rmtree(work)
        work.parent.mkdir(parents=True, exist_ok=True)
        return work

    def commit(self, run: RunSpec) -> None:
        """Move a finished work directory into ``runs/`` (one rename)."""
        work, final = self.work_dir(run), self.run_dir(run)
        if not (work / "result.json").is_file():
            raise StudyError(f"{work}: run ended without result.json")
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # a leftover that is no finished run (named when found): replace it
            shutil.rmtree(final)
        work.rename(final)
        for folder in (work.parent, work.parent.parent):  # work/ROBOT/LABEL, work/ROBOT
            with contextlib.suppress(OSError):  # not empty: another run is in it
                folder.rmdir()
        if self.after_commit is not None:
            self.after_commit(run)

    def write_remote(self, run: RunSpec, files: dict[str, bytes]) -> None:
        """Write a Ray task's returned files as the finished run."""
        work = self.prepare(run)
        work.mkdir()
        for rel, data in files.items():
            path = work / rel
            if path.resolve().parent != work.resolve() and work.resolve() not in \
                    path.resolve().parents:
                raise StudyError(f"{run.key}: refusing file outside the run: {rel!r}")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        self.commit(run)

    def results(self) -> list[dict[str, Any]]:
        """``result.json`` of every finished run of the study in the manifest, in a stable
        order (those :meth:`scan` rejects left out)."""
        return self.scan(self.spec())[0]


# -- results kept in the repository -------------------------------------------------------


COLLECTED_FILES = ("result.json", "metrics.csv", "config.json")
"""What :func:`collect_results` keeps of a finished run: its result, its evaluation curve and
its configuration (kilobytes; the actor, ``summary.json`` and TensorBoard scalars stay)."""


class ResultsDir(StudyDir):
    """A folder of collected results (:func:`collect_results`): the study's manifest, marked
    ``collected``, and the :data:`COLLECTED_FILES` of every finished run under
    ``runs/ROBOT/LABEL/seedS/`` as in the study, so :mod:`policies.report` reads it as it reads
    the study. It holds no actor, so nothing trains or tests from it."""

    finished_files = ("config.json", "metrics.csv")


def open_results(root: Path) -> StudyDir:
    """The study at ``root``, or the folder of results collected from one."""
    sd = StudyDir(root)
    manifest = sd.read_manifest()
    return ResultsDir(root) if manifest is not None and "collected" in manifest else sd


def check_results_place(root: Path, into: Path) -> None:
    """Refuse (:class:`StudyError`) a results folder that is the study, lies inside it or
    holds it, or is a study itself."""
    study, dest = Path(root).resolve(), Path(into).resolve()
    if dest == study or study in dest.parents or dest in study.parents:
        raise StudyError(f"results folder {into}: give it a place outside the study {root} "
                         "(and not one that holds it)")
    manifest = StudyDir(dest).read_manifest()
    if manifest is not None and "collected" not in manifest:
        raise StudyError(f"results folder {into} is a study, not a folder of collected results")


def _copy_atomic(src: Path, dest: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(src.read_bytes())
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def collect_results(root: Path, into: Path) -> int:
    """Copy the study's manifest and every finished run's :data:`COLLECTED_FILES` from the
    study ``root`` into ``into`` (a folder committed to the repository, say), each file
    replaced atomically; a run collected before and no longer in the study is kept. Returns
    the number of finished runs copied. Nothing is copied of a run in progress or rejected."""
    check_results_place(root, into)
    sd = StudyDir(root)
    manifest = sd.read_manifest()
    if manifest is None:
        raise StudyError(f"{root} is not a study (no study.json)")
    results, _ = sd.scan(sd.spec())
    dest_root = Path(into)
    dest_root.mkdir(parents=True, exist_ok=True)
    for res in results:
        src, dest = sd.root / "runs" / res["key"], dest_root / "runs" / res["key"]
        dest.mkdir(parents=True, exist_ok=True)
        for name in COLLECTED_FILES:
            _copy_atomic(src / name, dest / name)
    manifest["collected"] = {"from": os.fspath(root), "updated": _now(),
                             "runs_finished": len(results)}
    write_json_atomic(dest_root / "study.json", manifest)
    return len(results)


def _union(a: Sequence[Any], b: Sequence[Any]) -> tuple[Any, ...]:
    return tuple(list(a) + [x for x in b if x not in a])


# -- progress -------------------------------------------------------------------------------


@dataclass
class Progress:
    """Runs done / running / left and an estimate of the time left.

    On a terminal one line is redrawn; otherwise one line per finished or failed run (a log
    that reads well in a file). The estimate is the mean duration of the runs finished in
    this invocation times the runs still to do, over the number of workers."""

    total: int
    skipped: int
    workers: int
    stream: TextIO = field(default_factory=lambda: sys.stderr)
    clock: Callable[[], float] = time.monotonic
    done: int = 0
    failed: int = 0
    running: int = 0
    durations: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = self.clock()

    @property
    def left(self) -> int:
        return self.total - self.skipped - self.done - self.failed - self.running

    def eta_s(self) -> float | None:
        if not self.durations:
            return None
        mean = sum(self.durations) / len(self.durations)
        return mean * (self.left + 0.5 * self.running) / max(1, self.workers)

    def line(self) -> str:
        eta = self.eta_s()
        left = "estimating" if eta is None else f"~{_hms(eta)} left"
        parts = [f"runs {self.skipped + self.done}/{self.total} done"]
        if self.skipped:
            parts[0] += f" ({self.skipped} before)"
        parts.append(f"{self.running} running")
        parts.append(f"{self.left} to start")
        if self.failed:
            parts.append(f"{self.failed} FAILED")
        return ", ".join(parts) + f" | {_hms(self.clock() - self.start)} elapsed, {left}"

    def draw(self) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + self.line())
            self.stream.flush()

    def event(self, text: str) -> None:
        if self.tty:
            self.stream.write("\r\x1b[2K" + text + "\n" + self.line())
        else:
            self.stream.write(f"{text} | {self.line()}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def describe_result(res: dict[str, Any]) -> str:
    t, s = res["test"], res["summary"]
    return (f"{res['key']}: test success {t['success_rate'] * 100:.0f}%, reward "
            f"{t['average_reward']:.2f} ({s['env_steps']:,} steps, {s['updates']:,} updates, "
            f"{res['train_wall_s'] / 60:.1f} min)")


# -- running a study ------------------------------------------------------------------------


Submit = Callable[[RunSpec], Any]


def run_study(root: Path, study: StudySpec, *, workers: int = 1, ray_address: str | None = None,
              command: Sequence[str] = (), stream: TextIO | None = None,
              stop_after: int | None = None, results_into: Path | None = None
              ) -> dict[str, int]:
    """Run every unfinished run of ``study`` in ``root``; returns the counts
    ``{"total", "skipped", "done", "failed"}``.

    ``workers``: local processes (or, with Ray, the CPUs of a ``local`` cluster).
    ``ray_address``: ``None`` for local workers, ``"local"`` to start a Ray instance here,
    otherwise the address of a running cluster (``ray.init(address=...)``).
    ``stop_after``: stop starting runs after that many have finished in this invocation
    (the test of resuming uses it as a controlled interruption).
    ``results_into``: a folder kept up to date with :func:`collect_results` (the finished runs
    when the invocation starts, every run as it finishes, and the manifest when the invocation
    ends, however it ends); a failed copy is said on ``stream`` and leaves the run finished."""
    from policies.algos.config import check_budget

    if workers < 1:
        raise StudyError(f"workers must be >= 1, got {workers}")
    sd = StudyDir(root)
    sd.check_place()
    if results_into is not None:
        check_results_place(root, results_into)
    runs = study.runs()
    notes = []
    for run in runs:  # refuse a bad setting before anything trains
        cfg = build_run_config(study, run)
        note = check_budget(cfg, steps=study.budget.steps, episodes=study.budget.episodes)
        if note is not None and note not in notes:
            notes.append(note)
    out = stream or sys.stderr
    with sd.lock():
        for note in notes:
            out.write(f"note: {note}\n")
        todo = []
        for run in runs:
            try:
                sd.read_result(run, study)
            except StudyError as err:
                if sd.work_dir(run).is_dir() and _finished(sd, run, study):
                    # Trained and tested, then stopped before its move into runs/: kept.
                    sd.commit(run)
                    out.write(f"{run.key}: finished before the study was stopped; moved into "
                              "runs/\n")
                    continue
                todo.append(run)
                if sd.run_dir(run).exists():  # not a finished run: say so, train it again
                    out.write(f"{Rejected(sd.run_dir(run), str(err)).line()}; training it "
                              "again\n")
        invocation = {"command": list(command), "started": _now(), "workers": workers,
                      "engine": "local" if ray_address is None else f"ray:{ray_address}",
                      "machine": machine(), "versions": versions(),
                      "runs_total": len(runs), "runs_skipped": len(runs) - len(todo)}
        sd.begin(study, invocation)
        collect = None
        if results_into is not None:
            collect = _collector(sd.root, Path(results_into), out)
            collect(None)  # the runs finished before this invocation
            sd.after_commit = collect
        progress = Progress(len(runs), len(runs) - len(todo), workers, stream=out)
        status = "interrupted"
        try:
            if todo:
                if ray_address is None:
                    _run_local(sd, study, todo, workers, progress, stop_after)
                else:
                    _run_ray(sd, study, todo, workers, ray_address, progress, stop_after)
            status = "failed" if progress.failed else (
                "complete" if progress.done + progress.skipped == progress.total else "stopped")
        finally:
            progress.close()
            sd.end(status, {"runs_done": progress.done, "runs_failed": progress.failed})
            if collect is not None:  # the manifest copy, with how this invocation ended
                collect(None)
    return {"total": progress.total, "skipped": progress.skipped, "done": progress.done,
            "failed": progress.failed}


def _finished(sd: StudyDir, run: RunSpec, study: StudySpec) -> bool:
    """Whether ``run``'s work directory holds the run finished (its ``result.json`` written,
    its checkpoint dropped)."""
    try:
        sd.read_result(run, study, sd.work_dir(run))
    except StudyError:
        return False
    return True


def _collector(root: Path, into: Path, out: TextIO) -> Callable[[RunSpec | None], None]:
    """:func:`collect_results` as :attr:`StudyDir.after_commit`: a copy that fails is said on
    ``out``, and the run it followed stays finished (the next copy takes it along)."""
    def collect(run: RunSpec | None) -> None:
        try:
            collect_results(root, into)
        except (OSError, StudyError) as err:
            out.write(f"warning: results not copied into {into}: {err}\n")

    return collect


def _now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _finish(progress: Progress, run: RunSpec, started: float, outcome: Callable[[], Any]
            ) -> None:
    progress.running -= 1
    try:
        res = outcome()
    except Exception as err:  # a run's failure is reported, the other runs go on
        progress.failed += 1
        progress.event(f"{run.key}: FAILED: {type(err).__name__}: {err}")
        return
    progress.done += 1
    progress.durations.append(progress.clock() - started)
    progress.event(describe_result(res["result"] if "files" in res else res))


def _run_local(sd: StudyDir, study: StudySpec, todo: list[RunSpec], workers: int,
               progress: Progress, stop_after: int | None) -> None:
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    study_d = study.to_dict()
    pending = list(todo)
    while pending:
        # A worker that dies (killed, out of memory) breaks the whole pool: its runs are
        # reported failed and the study goes on in a new pool.
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                   initializer=init_worker,
                                   initargs=(os.getpid(), str(sd.workers_lock_path)))
        active: dict[Future[Any], tuple[RunSpec, float]] = {}
        try:
            while pending or active:
                stopping = stop_after is not None and progress.done + progress.failed >= \
                    stop_after
                while pending and len(active) < workers and not stopping:
                    run = pending.pop(0)
                    work = sd.prepare(run, study)
                    if work.exists():
                        progress.event(f"{run.key}: resuming from its checkpoint")
                    active[pool.submit(train_one, study_d, asdict(run), str(work))] = (
                        run, progress.clock())
                    progress.running += 1
                if not active:
                    return
                progress.draw()
                finished, _ = wait(active, timeout=1.0, return_when=FIRST_COMPLETED)
                broken = False
                for fut in finished:
                    run, started = active.pop(fut)
                    broken = broken or isinstance(fut.exception(), BrokenProcessPool)

                    def outcome(fut: Future[Any] = fut, run: RunSpec = run) -> Any:
                        res = fut.result()
                        sd.commit(run)
                        return res

                    _finish(progress, run, started, outcome)
                if broken:
                    for run, _ in active.values():  # their worker may be alive: run again
                        progress.running -= 1
                        pending.insert(0, run)
                    active.clear()
                    break
        except BaseException:
            # Interrupted (Ctrl-C, SIGTERM): stop the workers too, so that no run goes on
            # writing into work/ after the study has stopped. A worker takes SIGTERM as the
            # request to end its run after the round in progress with a checkpoint (the next
            # invocation resumes it), and the shutdown below waits for that.
            # concurrent.futures has no public call for this before Python 3.14.
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
            raise
        finally:
            for fut in active:
                fut.cancel()
            pool.shutdown(wait=True, cancel_futures=True)


def _run_ray(sd: StudyDir, study: StudySpec, todo: list[RunSpec], workers: int, address: str,
             progress: Progress, stop_after: int | None) -> None:
    try:
        import ray
    except ImportError as err:
        raise StudyError("--ray needs Ray: pip install 'fkdrl-hil[cluster]'") from err
    started_here = not ray.is_initialized()
    if started_here:
        if address == "local":
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    active: dict[Any, tuple[RunSpec, float]] = {}
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(train_one_remote)
        study_d = study.to_dict()
        pending = list(todo)
        # Ray schedules; keeping at most `workers` tasks in flight lets the study stop
        # cleanly (stop_after, Ctrl-C) without a queue of tasks to cancel.
        limit = workers if address == "local" else max(workers, 1)
        while pending or active:
            stopping = stop_after is not None and progress.done + progress.failed >= stop_after
            while pending and len(active) < limit and not stopping:
                run = pending.pop(0)
                active[remote.remote(study_d, asdict(run))] = (run, progress.clock())
                progress.running += 1
            if not active:
                break
            progress.draw()
            ready, _ = ray.wait(list(active), num_returns=1, timeout=1.0)
            for ref in ready:
                run, started = active.pop(ref)

                def outcome(ref: Any = ref, run: RunSpec = run) -> Any:
                    out = ray.get(ref)
                    sd.write_remote(run, out["files"])
                    return out

                _finish(progress, run, started, outcome)
    except BaseException:
        # Interrupted (Ctrl-C, SIGTERM) or failed: end the tasks in flight, as the local
        # engine ends its workers, so none trains on for a study that has stopped (a task's
        # files only ever reach the study through this driver, so none could write there).
        _cancel(ray, list(active))
        raise
    finally:
        if started_here:
            ray.shutdown()


def _cancel(ray: Any, refs: list[Any]) -> None:
    """``ray.cancel(ref, force=True)`` for each task of ``refs`` (its worker process is
    killed); one that already ended, or a cluster that went away, is no error here."""
    for ref in refs:
        with contextlib.suppress(Exception):
            ray.cancel(ref, force=True)


__all__ = ["Budget", "Progress", "Rejected", "ResultsDir", "RunSpec", "StudyDir", "StudyError",
           "StudySpec", "build_run_config", "check_result", "collect_results", "die_with_parent",
           "machine", "open_results", "parse_label", "resumable", "run_study", "train_one",
           "train_one_remote", "with_update_matched", "write_json_atomic"]
