"""Fine-tuning a trained run on recorded episodes of the real arm.

:func:`finetune` continues a run written by ``fkdrl train`` (its actor, critics, optimisers)
in a new run directory, with:

* the recorded steps as MDP transitions (:func:`real_transitions`): the observation at each
  step's start from the measured joints, the policy's raw action, the next observation, and
  reward and done recomputed with the task's reward from the judged pose (``judge="fk"``:
  forward kinematics of the measured joints, the paper's; ``"camera"``: the tool pose the
  camera observed, steps without an observation left out);
* a planning model: the run's robot file (nominal), or a corrected file of the same arm from
  kinematic identification (``robot``), optionally with an arrival model fitted to the
  recorded steps (``arrival=True``: where the arm's joints settle when commanded,
  :mod:`policies.arrival`); the FK environment, the FK planner and the FK-gradient actor loss
  all step through it;
* every update's batch drawn ``real_ratio`` from the real transitions and the rest from the
  model's; FK planning (the paper's Algorithm 1) starts from the *real* unfinished
  transitions and stores what it plans with the model's;
* optionally (``residual=True``) a residual head on the actor, fitted after the updates to
  what the recorded episodes missed as the judge measured it (:mod:`policies.residual`),
  written as ``residual.json`` and exported with the actor in the same graph.

The new run records its parent, the recordings (directory and sha256 of every episode file
read) and the settings in ``lineage.json``; ``fkdrl export`` copies it into the ONNX metadata
(``fkdrl.lineage``). Recordings are only read.

The new run is written into a sibling work folder, ``OUT.partial``, held by a lock naming the
writer (:func:`policies.locks.hold`), and renamed to ``OUT`` when whole: ``OUT`` is a complete run or
absent. An interrupted fine-tune's work folder is replaced by the next one; one whose writer is
alive is refused, naming it. A fine-tune whose networks or losses went non-finite is not
renamed into place.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import shutil
import time
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from policies.algos.config import ALGOS, TrainConfig
from policies.algos.run_dir import (
    RunDirError,
    load_rule_state,
    load_run_robot,
    load_weights,
    read_config,
    run_id,
)
from policies.arrival import ArrivalError, ArrivalModel, fit_arrival
from policies.episodes import (
    RecordingError,
    Transitions,
    episode_tables,
    episode_transitions,
    load_run,
)
from policies.jsonfile import read_json
from policies.locks import LOCK_NAME, enclosing_output, hold, is_lock_file
from policies.locks import FolderBusyError as FolderBusyError  # where it was first
from policies.residual import (
    RESIDUAL_FILE,
    ResidualError,
    ResidualPrior,
    ResidualSamples,
    fit_residual,
    residual_samples,
)
from policies.robot import RobotModel
from policies.task import ReachTask

if TYPE_CHECKING:
    from policies.algos.trainer import Progress

JUDGES = ("fk", "camera")
LINEAGE_FILE = "lineage.json"
PARTIAL_SUFFIX = ".partial"
"""A run is written into ``OUT.partial`` and renamed to ``OUT`` when whole."""
LOCK_FILE = LOCK_NAME
"""The lock file :func:`hold` holds in a folder (:data:`policies.locks.LOCK_NAME`)."""
RUN_FILES = frozenset({"config.json", "lineage.json", "arrival.json", "residual.json",
                       "metrics.csv",
                       "checkpoint.pt", "checkpoint.pt.tmp", "buffer.npz", "state.json",
                       "actor.pt", "summary.json", "tb"})
"""What a run directory holds (:mod:`policies.algos.trainer`): a work folder holding nothing
else (but lock files) is an unfinished run's, replaced by the next writer."""


class FinetuneError(ValueError):
    """Fine-tuning cannot start (the message names the run, recording or setting)."""


def _unfinished(work: Path) -> bool:
    """Whether ``work`` holds nothing but what a run writes (an unfinished run's folder)."""
    return all(p.name in RUN_FILES or is_lock_file(p) for p in work.iterdir())


def _check_out(out: Path) -> None:
    """Refuse an ``out`` that holds anything: a run, an unfinished one of an earlier version
    (written in place), or other files."""
    if not out.exists():
        return
    if not out.is_dir():
        raise FinetuneError(f"{out} is not a directory")
    if (out / "config.json").exists():
        if not (out / "checkpoint.pt").is_file():
            raise FinetuneError(f"{out} holds an unfinished run written in place by an earlier "
                                "fkdrl (config.json, no checkpoint.pt): remove it or choose a "
                                "new directory")
        raise FinetuneError(f"{out} already holds a run; choose a new directory")
    if any(out.iterdir()):
        raise FinetuneError(f"{out} is not empty; choose a new directory")


@contextlib.contextmanager
def writing_run(out: str | Path, what: str) -> Iterator[Path]:
    """The work folder ``OUT.partial`` to write a new run into, held (:func:`hold`) and
    emptied of an interrupted writer's leftovers; renamed to ``out`` when the body returns.
    Refused (:class:`FinetuneError`) where ``out`` holds anything, the work folder's writer is
    alive, or the work folder holds files no run writes. When the body raises, the work folder
    stays, and the next writer replaces it."""
    out = Path(out)
    work = out.with_name(out.name + PARTIAL_SUFFIX)
    inside = enclosing_output(out, ("run", "study", "recording"))
    if inside is not None:
        raise FinetuneError(f"{out} is inside {inside}; give the new run a folder of its own")
    _check_out(out)
    if work.exists() and (not work.is_dir() or not _unfinished(work)):
        raise FinetuneError(f"{work} holds files no run writes (it is where {out} is written "
                            "until whole): move it away")
    with hold(work, what):
        try:
            _check_out(out)  # again, holding the lock: a writer may have finished meanwhile
        except FinetuneError:
            if all(is_lock_file(p) for p in work.iterdir()):  # made by this hold only
                shutil.rmtree(work)
            raise
        for p in work.iterdir():
            if is_lock_file(p):
                continue
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()
        yield work
        if out.exists():
            out.rmdir()  # empty (checked above); a rename onto it is not portable
        # Renamed while held: a writer that opens the old lock file fails until then, and
        # one that starts after finds the run in place.
        work.rename(out)
        for p in out.iterdir():
            if is_lock_file(p):
                with contextlib.suppress(OSError):
                    p.unlink()


def _non_finite(trainer: Any) -> str | None:
    """What went non-finite in a trained run: a loss in its metrics, a network or optimiser
    tensor, or no actor kept (``None``: all is well)."""
    import torch

    metrics = Path(trainer.dir) / "metrics.csv"
    if metrics.is_file():
        with metrics.open(newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                for k in ("critic_loss", "actor_loss", "fk_loss"):
                    text = row.get(k) or ""
                    with contextlib.suppress(ValueError):
                        if text and not math.isfinite(float(text)):
                            return f"{k} was {text} at update {row.get('updates')}"
    for name, module in trainer.rule.modules().items():
        if isinstance(module, torch.nn.Module):
            for key, v in module.state_dict().items():
                if torch.is_floating_point(v) and not bool(torch.isfinite(v).all()):
                    return f"{name}.{key} holds non-finite values"
    if not (Path(trainer.dir) / "actor.pt").is_file():
        return "no evaluation kept an actor (actor.pt)"
    return None


@dataclass(frozen=True)
class RealData:
    """Transitions from recordings, as the planning model sees them.

    ``obs``/``next_obs``: ``(N, n + 12)`` with ``p_e`` the planning model's FK of the measured
    joints; ``action``: ``(N, n)`` normalised policy actions; ``reward``, ``terminated``:
    recomputed by the judge; ``command``: ``(N, n)`` written goals (rad) for the arrival model.
    ``files``: ``(path, sha256)`` of every episode file read; ``left_out``: steps the judge
    could not judge (camera: no observation)."""

    obs: npt.NDArray[np.float64]
    action: npt.NDArray[np.float64]
    reward: npt.NDArray[np.float64]
    next_obs: npt.NDArray[np.float64]
    terminated: npt.NDArray[np.bool_]
    command: npt.NDArray[np.float64]
    files: tuple[tuple[str, str], ...]
    episodes: int
    left_out: int

    def __len__(self) -> int:
        return len(self.reward)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _judged(task: ReachTask, tr: Transitions, judge: str) -> tuple[Any, Any, Any, Any, Any]:
    """``(obs, next_obs, reward, terminated, keep)`` of one episode's transitions: the
    observations with the planning model's FK, the judged reward and success, and which
    steps the judge could judge (``camera``: the steps with an observation)."""
    n = task.n
    q, q_next = tr.obs[:, :n], tr.next_obs[:, :n]
    p_g = tr.obs[:, n + 6:]
    p_e, p_next = task.tool_pose(q), task.tool_pose(q_next)
    obs = np.concatenate([q, p_e, p_g], axis=1)
    next_obs = np.concatenate([q_next, p_next, p_g], axis=1)
    if judge == "fk":
        d_prev, d = task.distance(p_e, p_g), task.distance(p_next, p_g)
        keep = np.ones(len(tr), bool)
    else:
        seen = np.all(np.isfinite(tr.next_p_obs[:, :3]), axis=1)
        obs_pose = np.where(np.isfinite(tr.next_p_obs), tr.next_p_obs, p_next)
        d = task.distance(obs_pose, p_g)
        # Before the first step, or after a step the camera missed: the FK distance.
        d_prev = task.distance(p_e, p_g)
        for k in range(1, len(tr)):
            if tr.episode[k] == tr.episode[k - 1] and seen[k - 1]:
                d_prev[k] = d[k - 1]
        keep = seen
    reward = task.reward(d, d_prev)
    return obs, next_obs, reward, task.success(d), keep


def is_probe_recording(directory: str | Path) -> bool:
    """Whether a recording is of a probe session (``fkdrl run/demo --probe``): its steps
    identify the arm; they are not the policy's."""
    try:
        return load_run(directory).meta.get("probe") is not None
    except RecordingError:
        return False


def real_transitions(task: ReachTask, directories: Sequence[str | Path], judge: str = "fk",
                     *, probes: bool = False) -> RealData:
    """The transitions of every episode of the recordings (complete, stopped and interrupted
    episodes as far as they go), as seen by ``task``'s robot and judged by ``judge``. Raises
    :class:`FinetuneError` naming the file for an episode file that cannot be read (garbage,
    a Parquet file without its footer), and naming the recording when one is not a recording
    of this robot, none holds a step, or it is a probe recording and ``probes`` is not set
    (or the other way round)."""
    if judge not in JUDGES:
        raise FinetuneError(f"judge must be one of {list(JUDGES)}, got {judge!r}")
    for directory in directories:
        is_probe = is_probe_recording(directory)
        if is_probe and not probes:
            raise FinetuneError(f"{str(directory)!r} is a probe recording (fkdrl run --probe): "
                                "its steps identify the arm, they are not the policy's; pass "
                                "it as a probe (--probes)")
        if probes and not is_probe:
            raise FinetuneError(f"{str(directory)!r} is not a probe recording: pass it with "
                                "the episodes")
    given: dict[Path, str | Path] = {}
    for directory in directories:
        key = Path(directory).resolve()
        if key in given:
            raise FinetuneError(f"{str(directory)!r} is given twice (as {str(given[key])!r}): "
                                "its episodes would be learnt twice; give each recording once")
        given[key] = directory
    n = task.n
    parts: dict[str, list[Any]] = {k: [] for k in ("obs", "action", "reward", "next_obs",
                                                   "terminated", "command")}
    files: list[tuple[str, str]] = []
    seen: dict[str, str] = {}
    episodes = left_out = 0
    for directory in directories:
        try:
            tables = list(episode_tables(directory, robot=task.model.name, strict=True))
        except RecordingError as err:
            raise FinetuneError(f"{err}: move it out of the recording (or repair it) to "
                                "fine-tune on the rest" if "cannot be read" in str(err)
                                else str(err)) from err
        for e, table in tables:
            tr = episode_transitions(table, e.status)
            if tr.obs.shape[1] != n + 12:
                raise FinetuneError(f"{str(e.path)!r} records {tr.obs.shape[1] - 12} joints; "
                                    f"robot {task.model.name!r} has {n}")
            digest = _sha256(e.path)
            files.append((str(e.path), digest))
            if not len(tr):
                continue
            if digest in seen:
                raise FinetuneError(f"{str(e.path)!r} is the same episode as {seen[digest]!r} "
                                    f"(sha256 {digest[:12]}...): it would be learnt twice; "
                                    "give each recording once")
            seen[digest] = str(e.path)
            episodes += 1
            obs, next_obs, reward, term, keep = _judged(task, tr, judge)
            left_out += int((~keep).sum())
            parts["obs"].append(obs[keep])
            parts["next_obs"].append(next_obs[keep])
            parts["action"].append(task.action_from_joints(tr.action[keep]))
            parts["reward"].append(reward[keep])
            parts["terminated"].append(term[keep])
            parts["command"].append(tr.command[keep])
    if not parts["obs"] or not sum(len(r) for r in parts["reward"]):
        raise FinetuneError(
            f"no recorded step to learn from in {', '.join(repr(str(d)) for d in directories)}"
            + (f" ({left_out} steps without a camera observation)" if left_out else ""))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return RealData(obs=cat["obs"], action=cat["action"], reward=cat["reward"],
                    next_obs=cat["next_obs"], terminated=cat["terminated"].astype(bool),
                    command=cat["command"], files=tuple(files), episodes=episodes,
                    left_out=left_out)


@dataclass(frozen=True)
class FinetuneSettings:
    """``judge``: how the recorded steps are rewarded; ``real_ratio``: share of each batch
    from the real transitions (0..1); ``arrival``: fit and plan with an arrival model;
    ``keep_model_buffer``: start the model transitions from the parent's replay buffer (only
    when the planning model is the parent's own); ``residual``: after the updates, fit a
    residual head on the actor to what the recorded episodes missed, as ``judge`` measured
    it (:mod:`policies.residual`; exported in the same graph), with ``residual_prior``."""

    judge: str = "fk"
    real_ratio: float = 0.25
    arrival: bool = False
    keep_model_buffer: bool = True
    residual: bool = False
    residual_prior: ResidualPrior = dataclasses.field(default_factory=ResidualPrior)

    def __post_init__(self) -> None:
        if self.judge not in JUDGES:
            raise FinetuneError(f"judge must be one of {list(JUDGES)}, got {self.judge!r}")
        if not (0.0 <= self.real_ratio <= 1.0):
            raise FinetuneError(f"real_ratio must be within [0, 1], got {self.real_ratio!r}")


def _root(model: RobotModel) -> str:
    """The sha256 of the arm's original robot file (a corrected file names it)."""
    return model.derived_from.sha256 if model.derived_from is not None else model.sha256


@dataclass(frozen=True)
class ParentRun:
    """A run to fine-tune, read and checked: its config, robot and checkpoint (``state``)."""

    directory: Path
    cfg: TrainConfig
    model: RobotModel
    state: Any


def parent_run(parent: str | Path, robot: RobotModel | None = None) -> ParentRun:
    """Read run ``parent`` (config, robot file, checkpoint) and check that ``robot`` (the
    planning model, or the arm a policy runs on) is its arm; :class:`FinetuneError` names
    what is wrong (a missing or truncated checkpoint, another robot)."""
    directory = Path(parent)
    try:
        cfg = read_config(directory)
        model = load_run_robot(directory, cfg)
        state = load_weights(directory / "checkpoint.pt")
    except RunDirError as err:
        raise FinetuneError(f"parent run: {err}") from err
    if robot is not None:
        _check_same_arm(model, robot)
    return ParentRun(directory, cfg, model, state)


def _check_same_arm(parent: RobotModel, robot: RobotModel) -> None:
    if robot.name != parent.name or robot.joint_names != parent.joint_names:
        raise FinetuneError(f"planning robot {robot.name!r} {list(robot.joint_names)} is not "
                            f"the run's robot {parent.name!r} {list(parent.joint_names)}")
    if _root(robot) != _root(parent):
        raise FinetuneError(
            f"planning robot {robot.source} is neither the run's robot file nor a corrected "
            f"copy of the same original (sha256 {_root(parent)[:12]}...)")


def _config(parent_cfg: TrainConfig, robot: RobotModel, algo: str | None,
            arrival: bool) -> TrainConfig:
    algo = algo or parent_cfg.algo
    if algo not in ALGOS:
        raise FinetuneError(f"unknown algorithm {algo!r}; choose one of {list(ALGOS)}")
    if algo.split("-")[-1] != parent_cfg.rule:
        raise FinetuneError(
            f"--algo {algo}: the run was trained with {parent_cfg.algo!r}, whose critics and "
            f"optimisers are {parent_cfg.rule.upper()}'s; fine-tune with a "
            f"{parent_cfg.rule}-based algorithm")
    family = algo.split("-")[0] if "-" in algo else "plain"
    return dataclasses.replace(
        parent_cfg, robot=robot.source.removeprefix("builtin:"), robot_sha256=robot.sha256,
        algo=algo, planning=family == "fk", update_matched=False,
        fk_weight=(parent_cfg.fk_weight or 1.0) if family == "fkg" else 0.0,
        arrival=arrival, learning_starts=0)


def finetune(parent: str | Path, recordings: Sequence[str | Path], out: str | Path, *,
             robot: RobotModel | None = None, algo: str | None = None,
             settings: FinetuneSettings | None = None, updates: int | None = None,
             minutes: float | None = None, progress: bool | Progress = True,
             probes: Sequence[str | Path] = ()) -> dict[str, Any]:
    """Fine-tune run ``parent`` on ``recordings`` into the new run directory ``out`` (see the
    module docstring). ``probes``: probe recordings (``fkdrl run --probe``), fitted by the
    arrival model beside the recorded steps and not learnt from as transitions. Budget:
    ``updates`` gradient updates and/or ``minutes``; ``progress`` as
    :meth:`policies.algos.trainer.Trainer.run` takes it. Returns the new run's summary (with
    ``lineage``). ``out`` is written whole or not at all (:func:`writing_run`); everything
    that can be refused (the parent, the robot, the recordings, the settings) is refused
    before anything is written."""
    s = settings or FinetuneSettings()
    out_dir = Path(out)
    if updates is None and minutes is None:
        raise FinetuneError("give a budget: updates and/or minutes")
    found = parent_run(parent, robot)
    parent_dir, parent_cfg, parent_model = found.directory, found.cfg, found.model
    model = robot or parent_model
    _check_out(out_dir)
    cfg = _config(parent_cfg, model, algo, s.arrival)
    task = ReachTask(model, cfg.task)
    real = real_transitions(task, recordings, s.judge)
    if probes and not s.arrival:
        raise FinetuneError("probe recordings serve the arrival model only: fit one "
                            "(arrival=True, --arrival) or leave them out")
    probe = real_transitions(task, probes, "fk", probes=True) if probes else None
    samples: ResidualSamples | None = None
    if s.residual:
        try:
            samples = residual_samples(task, recordings, s.judge, prior=s.residual_prior)
        except ResidualError as err:
            raise FinetuneError(f"residual head: {err}") from err
    used = recordings_used_for(s, cfg)
    if not used:
        raise FinetuneError(
            f"real_ratio 0 (--real-ratio 0) draws none of the {len(real)} recorded steps into "
            "a batch, and with neither an arrival model (--arrival) nor FK planning (an fk-* "
            "algorithm) nothing else learns from them: give a real ratio above 0, or fit the "
            "arrival model to fine-tune in the planning model only")

    arrival_model: ArrivalModel | None = None
    if s.arrival:
        fitted = [real] if probe is None else [real, probe]
        try:
            arrival_model = fit_arrival(
                model, np.concatenate([d.command for d in fitted]),
                np.concatenate([d.next_obs[:, :task.n] for d in fitted]),
                np.concatenate([d.obs[:, :task.n] for d in fitted]))
        except ArrivalError as err:
            raise FinetuneError(f"arrival model: {err}: record more episodes") from err
    lineage = {
        "parent": {"run_id": run_id(parent_dir), "directory": str(parent_dir),
                   "algorithm": parent_cfg.algo, "robot_sha256": parent_cfg.robot_sha256},
        "recordings": [str(Path(r)) for r in recordings],
        "episode_files": [{"path": p, "sha256": h} for p, h in real.files],
        "episodes": real.episodes, "transitions": len(real), "judge": s.judge,
        "left_out_steps": real.left_out, "real_ratio": s.real_ratio,
        "recordings_used_for": used,
        "probes": None if probe is None else {
            "recordings": [str(Path(r)) for r in probes],
            "episode_files": [{"path": p, "sha256": h} for p, h in probe.files],
            "episodes": probe.episodes, "steps": len(probe)},
        "planning_robot": {"name": model.name, "source": model.source, "sha256": model.sha256},
        "arrival": None if arrival_model is None else {
            "residual_deg": [math.degrees(v) for v in arrival_model.residual_rad],
            "samples": arrival_model.samples},
        "algorithm": cfg.algo,
        "residual": None,
    }
    with writing_run(out_dir, "fkdrl finetune") as work:
        summary = _train(cfg, model, found, s, real, arrival_model, lineage, work, out_dir,
                         updates=updates, minutes=minutes, progress=progress,
                         samples=samples)
    return summary


def recordings_used_for(settings: FinetuneSettings, cfg: TrainConfig) -> list[str]:
    """What the recorded steps serve in a fine-tune (empty: nothing)."""
    used = []
    if settings.real_ratio > 0:
        used.append("batches")
    if settings.arrival:
        used.append("arrival model")
    if settings.residual:
        used.append("residual head")
    if cfg.planning:
        used.append("planning starts")
    return used


def _train(cfg: TrainConfig, model: RobotModel, parent: ParentRun, s: FinetuneSettings,
           real: RealData, arrival_model: ArrivalModel | None, lineage: dict[str, Any],
           work: Path, out: Path, *, updates: int | None, minutes: float | None,
           progress: bool | Progress, samples: ResidualSamples | None = None
           ) -> dict[str, Any]:
    """Train the fine-tune in ``work`` (the run ``out`` once renamed): config and lineage
    name ``out``; a run gone non-finite is refused. ``samples``: fit the residual head to
    them on the trained actor (``actor.pt``), into ``residual.json``."""
    from policies.algos.buffer import ReplayBuffer
    from policies.algos.trainer import Trainer, TrainError, versions

    if arrival_model is not None:
        arrival_model.save(work / "arrival.json")
    data = cfg.to_dict()
    data["versions"] = versions()
    data["run_id"] = f"{out.name}-{time.strftime('%Y%m%dT%H%M%S')}"
    (work / "config.json").write_text(json.dumps(data, indent=2, sort_keys=True),
                                      encoding="utf-8")
    (work / LINEAGE_FILE).write_text(json.dumps(lineage, indent=2), encoding="utf-8")
    task = ReachTask(model, cfg.task)
    trainer = Trainer(cfg, work, model)
    try:
        load_rule_state(trainer.rule, parent.state, parent.directory / "checkpoint.pt")
        if s.keep_model_buffer and model.sha256 == parent.model.sha256 and not s.arrival \
                and (parent.directory / "buffer.npz").is_file():
            buffer = parent.directory / "buffer.npz"
            try:
                trainer.buffer.load(buffer)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
                # not a buffer numpy wrote (truncated, a bad CRC, pickled objects, ...)
                raise FinetuneError(f"parent run: {buffer} cannot be read "
                                    f"({type(err).__name__}: {str(err)[:120]}); move it away "
                                    "to fine-tune without the parent's model transitions"
                                    ) from err
        real_buf = ReplayBuffer(len(real), task.obs_dim, task.act_dim)
        real_buf.add(real.obs, real.action, real.reward, real.next_obs, real.terminated)
        trainer.real_buffer, trainer.real_ratio = real_buf, s.real_ratio
        if trainer.planner is not None:
            trainer.planner.start_from = real_buf
        try:
            summary = trainer.run(None, None, minutes, progress, updates=updates)
            bad = _non_finite(trainer)
        except TrainError as err:
            # The trainer stops at the first non-finite loss ("DIR: WHAT not finite at update
            # N; ..."): what it keeps is not made a run here.
            if "not finite" not in str(err):
                raise FinetuneError(f"the fine-tuning stopped: {err}") from err
            bad = str(err).removeprefix(f"{work}: ").split(";")[0]
    finally:
        trainer.env.close()
    if bad is not None:
        raise FinetuneError(f"the fine-tuning diverged ({bad}), so {out} is not written (the "
                            f"attempt stays in {work} for a look, replaced by the next "
                            "fine-tune); try fewer updates, another real ratio or more "
                            "recorded episodes")
    if samples is not None:
        lineage["residual"] = _fit_head(cfg, task, work, samples, s.residual_prior)
        (work / LINEAGE_FILE).write_text(json.dumps(lineage, indent=2), encoding="utf-8")
    summary["run"] = str(out)
    (work / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    summary["lineage"] = lineage
    return summary


def _fit_head(cfg: TrainConfig, task: ReachTask, work: Path, samples: ResidualSamples,
              prior: ResidualPrior) -> dict[str, Any]:
    """Fit the residual head on the run's kept actor (``actor.pt``) and write it; what the
    lineage notes of it."""
    from policies.algos.run_dir import actor_policy, load_actor

    actor = actor_policy(load_actor(work, cfg, task), task)
    head = fit_residual(task, actor, samples, prior)
    head.save(work / RESIDUAL_FILE)
    return {"file": RESIDUAL_FILE, **head.fit}


def read_lineage(run_dir: str | Path) -> dict[str, Any] | None:
    """A fine-tuned run's ``lineage.json`` (``None`` for a run trained from scratch)."""
    p = Path(run_dir) / LINEAGE_FILE
    if not p.is_file():
        return None
    try:
        data = read_json(p)
    except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
        raise RunDirError(f"{p}: not readable lineage ({err})") from err
    if not isinstance(data, dict):  # a fine-tune's provenance, damaged: never dropped quietly
        raise RunDirError(f"{p}: not a lineage (a JSON object), got {type(data).__name__}")
    return data
