"""Diagnostics from recordings: how the arm followed its commands, and where the tool was.

Reads run directories of the episode format (:mod:`policies.episodes`) and measures, at the
end of every MDP step (the tick marked ``step_end``, where the runner saw the arm settle):

* per joint, the **steady-state error** ``e = q - command`` (measured minus commanded, rad):
  median and 95th percentile of ``|e|``, and the mean signed ``e`` (a load that pulls a joint
  down, sag, shows as a signed mean; noise does not). In encoder ticks too when the encoder
  resolution is known: the recorded ``ticks`` beside ``q`` give it (``run.json`` does not
  carry it), as ``ticks_per_rev = 2 pi / |dq / dticks|``.
* the **deadband seen**: among the steps whose commanded change keeps the direction of the
  joint's last approach (a reversal moves through the gear play first: that is backlash), the
  largest commanded change between consecutive step ends that left the joint still and the
  smallest that moved it (in its direction, by more than the floor; only a change of at
  least the floor counts as moving it). "Still" is a measured motion no larger than the floor,
  1.5 encoder ticks (a settled magnetic encoder flickers by one tick), or
  :data:`DEFAULT_MOTION_FLOOR` when the resolution is unknown.
* the **backlash seen**: the median signed error of the steps whose joint approached from
  above minus that of the steps that approached from below. The approach side is the sign of
  the latest commanded change larger than the motion floor (this step's included): a gear
  train with play ``b`` and no load to take it up leaves the link ``b / 2`` behind its
  command on either side, so the difference is ``b``. Where a load holds the link on one side
  of its play the difference is near zero, however worn the gears.
* the **camera-versus-FK tool error** ``|p_obs - p_e|`` (position, and rotation where the
  observation has an orientation) at the step ends where the camera saw the tool marker, with
  the counts of steps with and without an observation. Without any observation it is *not
  observed* (``None``), never zero.
* the **loop timing** (achieved rate, step duration, phase medians) and the **outcome** of
  every episode (status, steps, success, final FK error), damage named per file.

numpy and pyarrow only (and :mod:`policies.kinematics`); the figures
(:func:`write_figures`) import matplotlib when they are drawn.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa

from policies.episodes import (
    PHASES,
    STATUS_COMPLETE,
    STATUS_INTERRUPTED,
    STATUS_STOPPED,
    STATUS_UNKNOWN,
    EpisodeRecord,
    Recording,
    RecordingError,
    load_run,
)
from policies.kinematics import matrix_from_euler, rotation_angle_between

FloatArray = npt.NDArray[np.float64]

DEFAULT_MOTION_FLOOR = 1.0e-3
"""Motion floor (rad) when the encoder resolution is unknown (a recording without ``ticks``,
such as one from a simulator): a measured change at or below it is not counted as motion.
Two thirds of a 12-bit encoder's tick, so any encoder of 12 bits or more shows it."""
MOTION_FLOOR_TICKS = 1.5
"""Motion floor in encoder ticks: a settled magnetic encoder flickers by one tick."""
PLOT_EXTRA = "plot"
"""The extra of fkdrl-hil that installs matplotlib, which the figures need."""

_NEEDED = ("step", "step_end", "q", "command", "t")


class DiagnosisError(Exception):
    """Recordings that cannot be diagnosed together, or figures that cannot be drawn (the
    message names the directory or what to install)."""


# -- results ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointDiagnosis:
    """One joint: steady-state error, deadband and backlash seen (rad; ``None`` where no step
    shows it). ``ticks_per_rev``: the encoder's resolution, ``None`` when unknown."""

    name: str
    steps: int
    error_median: float | None
    error_p95: float | None
    error_mean: float | None
    ticks_per_rev: int | None
    motion_floor: float
    deadband_held_max: float | None
    deadband_moved_min: float | None
    deadband_held_steps: int
    deadband_moved_steps: int
    error_from_below: float | None
    error_from_above: float | None
    steps_from_below: int
    steps_from_above: int

    @property
    def backlash(self) -> float | None:
        if self.error_from_below is None or self.error_from_above is None:
            return None
        return self.error_from_above - self.error_from_below

    def ticks(self, rad: float | None) -> float | None:
        """``rad`` in encoder ticks (``None`` when the resolution or the value is unknown)."""
        if rad is None or self.ticks_per_rev is None:
            return None
        return rad * self.ticks_per_rev / (2.0 * math.pi)


@dataclass(frozen=True)
class ToolDiagnosis:
    """Camera-observed versus FK tool pose at step ends (m, rad); every figure ``None`` when
    no step end has an observation (``observed == 0``)."""

    observed: int
    unobserved: int
    pos_median: float | None
    pos_p95: float | None
    pos_mean_offset: tuple[float, float, float] | None
    """Mean of ``p_obs - p_e`` (x, y, z) in the base frame: a systematic offset."""
    rot_observed: int
    rot_median: float | None
    rot_p95: float | None


@dataclass(frozen=True)
class TimingDiagnosis:
    """Loop timing: rates (Hz), durations (s); ``None`` where nothing was recorded."""

    ticks: int
    requested_hz: float | None
    achieved_hz: float | None
    step_median_s: float | None
    phase_median_s: dict[str, float]


@dataclass(frozen=True)
class EpisodeDiagnosis:
    """One episode's outcome. ``final_*``: at its last step end (m, rad; ``None`` when no step
    ended with a reading). ``final_obs_fk``: ``|p_obs - p_e|`` there, ``None`` when the camera
    did not see the tool. ``damage``: what is wrong with its files."""

    source: str
    index: int
    status: str
    partial: bool
    rows: int
    steps: int
    success: bool | None
    target: tuple[float, ...] | None
    final_fk_pos: float | None
    final_fk_rot: float | None
    final_obs_fk: float | None
    final_obs_target: float | None
    cause: str | None
    damage: tuple[str, ...]


@dataclass(frozen=True)
class EpisodeSeries:
    """What the figures draw of one readable episode: ``t`` (rows,) s since its first tick,
    ``q``/``command`` (rows, n) rad (``q`` NaN where the read failed), ``ends`` the row
    indices of the step ends; ``error`` (steps, n) ``q - command`` there and ``side``
    (steps, n) the approach side (+1 from below, -1 from above, 0 unknown); ``p_e``,
    ``p_g``, ``p_obs`` (steps, 6) at the step ends (``p_obs`` NaN where unobserved)."""

    source: str
    index: int
    t: FloatArray
    q: FloatArray
    command: FloatArray
    ends: npt.NDArray[np.int64]
    error: FloatArray
    side: npt.NDArray[np.int64]
    p_e: FloatArray
    p_g: FloatArray
    p_obs: FloatArray


@dataclass(frozen=True)
class Diagnosis:
    """The diagnosis of one or more recordings of the same robot (see the module docstring)."""

    sources: tuple[str, ...]
    robot: str | None
    joint_names: tuple[str, ...]
    ticks_source: str | None
    joints: tuple[JointDiagnosis, ...]
    tool: ToolDiagnosis
    timing: TimingDiagnosis
    episodes: tuple[EpisodeDiagnosis, ...]
    damage: tuple[str, ...]
    """Damage of the run files (``run.json``); each episode names its own."""
    series: tuple[EpisodeSeries, ...] = field(default=(), repr=False, compare=False)

    @property
    def steps(self) -> int:
        return sum(e.steps for e in self.episodes)

    def outcome_counts(self) -> dict[str, int]:
        counts = {s: 0 for s in (STATUS_COMPLETE, STATUS_STOPPED, STATUS_INTERRUPTED,
                                 STATUS_UNKNOWN)}
        for e in self.episodes:
            counts[e.status] = counts.get(e.status, 0) + 1
        counts["succeeded"] = sum(1 for e in self.episodes if e.success)
        counts["damaged"] = sum(1 for e in self.episodes if e.damage)
        return counts

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: angles in rad and deg, lengths in m and mm, ticks where known; a figure
        that was not measured is ``None``."""
        joints = []
        for j in self.joints:
            def both(rad: float | None, j: JointDiagnosis = j) -> dict[str, float | None]:
                return {"rad": rad, "deg": _deg(rad), "ticks": j.ticks(rad)}
            joints.append({
                "name": j.name, "steps": j.steps, "ticks_per_rev": j.ticks_per_rev,
                "steady_state_error": {"median_abs": both(j.error_median),
                                       "p95_abs": both(j.error_p95),
                                       "mean_signed": both(j.error_mean)},
                "deadband": {"largest_held": both(j.deadband_held_max),
                             "smallest_moved": both(j.deadband_moved_min),
                             "held_steps": j.deadband_held_steps,
                             "moved_steps": j.deadband_moved_steps,
                             "motion_floor": both(j.motion_floor)},
                "backlash": {"backlash": both(j.backlash),
                             "error_from_below": both(j.error_from_below),
                             "error_from_above": both(j.error_from_above),
                             "steps_from_below": j.steps_from_below,
                             "steps_from_above": j.steps_from_above},
            })
        t = self.tool
        tool = {"observed_steps": t.observed, "unobserved_steps": t.unobserved,
                "observed": t.observed > 0,
                "position_m": {"median": t.pos_median, "p95": t.pos_p95,
                               "mean_offset": None if t.pos_mean_offset is None
                               else list(t.pos_mean_offset)},
                "rotation_rad": {"observed_steps": t.rot_observed, "median": t.rot_median,
                                 "p95": t.rot_p95}}
        tm = self.timing
        timing = {"ticks": tm.ticks, "requested_hz": tm.requested_hz,
                  "achieved_hz": tm.achieved_hz, "step_median_s": tm.step_median_s,
                  "phase_median_s": dict(tm.phase_median_s)}
        episodes = [{"source": e.source, "index": e.index, "status": e.status,
                     "partial": e.partial, "rows": e.rows, "steps": e.steps,
                     "success": e.success, "target": None if e.target is None
                     else list(e.target), "final_fk_pos_m": e.final_fk_pos,
                     "final_fk_rot_rad": e.final_fk_rot, "final_obs_fk_m": e.final_obs_fk,
                     "final_obs_target_m": e.final_obs_target, "cause": e.cause,
                     "damage": list(e.damage)} for e in self.episodes]
        return _finite({"sources": list(self.sources), "robot": self.robot,
                        "joint_names": list(self.joint_names),
                        "ticks_source": self.ticks_source, "steps": self.steps,
                        "outcomes": self.outcome_counts(), "joints": joints, "tool": tool,
                        "timing": timing, "episodes": episodes, "damage": list(self.damage)})


def _deg(rad: float | None) -> float | None:
    return None if rad is None else math.degrees(rad)


def _finite(obj: Any) -> Any:
    """``obj`` with NaN and infinities as ``None`` (strict JSON has neither)."""
    if isinstance(obj, Mapping):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


# -- reading ----------------------------------------------------------------------------------


def _matrix(values: list[Any], width: int) -> FloatArray:
    """A list column (rows of ``width`` numbers or ``None``) as ``(rows, width)``, NaN for
    ``None``."""
    out = np.full((len(values), width), np.nan)
    for i, v in enumerate(values):
        if v is not None:
            out[i] = [np.nan if x is None else x for x in v]
    return out


def _floats(values: list[Any]) -> FloatArray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


@dataclass
class _Episode:
    """The columns of one episode that the diagnosis reads, as arrays."""

    step: npt.NDArray[np.int64]
    step_end: npt.NDArray[np.bool_]
    success: npt.NDArray[np.bool_]
    t: FloatArray
    q: FloatArray
    command: FloatArray
    ticks: FloatArray
    p_e: FloatArray
    p_g: FloatArray
    p_obs: FloatArray
    phases: dict[str, FloatArray]


def _columns(table: pa.Table, n: int) -> _Episode:
    names = set(table.column_names)
    rows = table.num_rows

    def col(name: str) -> list[Any]:
        return table.column(name).to_pylist() if name in names else [None] * rows

    return _Episode(
        step=np.array([-1 if v is None else v for v in col("step")], dtype=np.int64),
        step_end=np.array([bool(v) for v in col("step_end")], dtype=bool),
        success=np.array([bool(v) for v in col("success")], dtype=bool),
        t=_floats(col("t")), q=_matrix(col("q"), n), command=_matrix(col("command"), n),
        ticks=_matrix(col("ticks"), n), p_e=_matrix(col("p_e"), 6), p_g=_matrix(col("p_g"), 6),
        p_obs=_matrix(col("p_obs"), 6),
        phases={p: _floats(col(f"t_{p}")) for p in PHASES})


def _joints_of(table: pa.Table) -> int:
    t = table.schema.field("q").type
    if not isinstance(t, pa.FixedSizeListType):
        raise RecordingError(f"column 'q' is {t}, expected a fixed-size list")
    return int(t.list_size)


def _not_diagnosed(damage: list[str], path: Path) -> list[str]:
    named = f"{str(path)!r}: "
    return [f"{x}; not diagnosed" if x.startswith(named) else x for x in damage]


def _read(rec: EpisodeRecord) -> tuple[pa.Table | None, list[str]]:
    """An episode's table (``None`` when no rows can be read, or its rows are wrong: a
    non-finite reading, other rows than ``run.json`` lists) and what is wrong with it."""
    damage = [str(d) for d in rec.damage]
    if not rec.readable:
        return None, damage
    if not rec.sound:
        return None, _not_diagnosed(damage, rec.path)
    try:
        table = rec.table(check=True)
    except RecordingError as err:
        return None, [*damage, f"{err}; not diagnosed"]
    missing = [c for c in _NEEDED if c not in table.column_names]
    if missing:
        named = f"{str(rec.path)!r}: "
        if any(x.startswith(named) for x in damage):  # load_run named the columns
            return None, _not_diagnosed(damage, rec.path)
        return None, [*damage, f"{named}columns {missing} missing; not diagnosed"]
    return table, damage


# -- the measures -----------------------------------------------------------------------------


def _ticks_per_rev(eps: Sequence[_Episode], n: int) -> list[int | None]:
    """Per joint, the encoder resolution from the recorded ``ticks`` beside ``q``:
    ``round(2 pi / median |dq / dticks|)`` over consecutive readings whose ticks differ,
    ``None`` when fewer than 3 such pairs exist or they disagree by more than 1 % (a servo map
    that is not linear in ticks)."""
    out: list[int | None] = []
    for j in range(n):
        ratios = []
        for e in eps:
            dt = np.diff(e.ticks[:, j])
            dq = np.diff(e.q[:, j])
            ok = np.isfinite(dt) & np.isfinite(dq) & (dt != 0)
            ratios.append(np.abs(dq[ok] / dt[ok]))
        r = np.concatenate(ratios) if ratios else np.zeros(0)
        if len(r) < 3:
            out.append(None)
            continue
        med = float(np.median(r))
        # Wrap-arounds (4095 -> 0) give outliers; the median ignores a few.
        if med <= 0 or np.mean(np.abs(r - med) <= 0.01 * med) < 0.9:
            out.append(None)
            continue
        out.append(round(2.0 * math.pi / med))
    return out


@dataclass
class _Steps:
    """Per step end of one episode: the row, its error, commanded change, motion and side."""

    rows: list[int] = field(default_factory=list)
    error: list[FloatArray] = field(default_factory=list)
    dc: list[FloatArray] = field(default_factory=list)
    dq: list[FloatArray] = field(default_factory=list)
    side: list[npt.NDArray[np.int64]] = field(default_factory=list)
    reversal: list[npt.NDArray[np.bool_]] = field(default_factory=list)


def _steps(e: _Episode, floor: FloatArray) -> _Steps:
    """The step ends of ``e`` that have a reading, with (per joint) the commanded change and
    the measured motion since the tick before the step began (NaN when there is none), the
    approach side and whether the step reverses it (``floor``: (n,) motion floor, rad)."""
    n = e.q.shape[1]
    out = _Steps()
    side = np.zeros(n, dtype=np.int64)
    valid = np.all(np.isfinite(e.q), axis=1)
    for i in np.flatnonzero(e.step_end):
        first = i
        while first > 0 and e.step[first - 1] == e.step[i]:
            first -= 1
        before = first - 1
        while before >= 0 and not valid[before]:
            before -= 1
        if before >= 0:
            dc = e.command[i] - e.command[first - 1]
            dq = e.q[i] - e.q[before]
        else:
            dc = dq = np.full(n, np.nan)
        moving = np.isfinite(dc) & (np.abs(dc) > 1e-12)
        reversal = moving & (side != 0) & (np.sign(dc) != side)
        big = np.isfinite(dc) & (np.abs(dc) > floor)
        side = np.where(big, np.sign(dc).astype(np.int64), side)
        if not valid[i]:
            continue
        out.rows.append(int(i))
        out.error.append(e.q[i] - e.command[i])
        out.dc.append(dc)
        out.dq.append(dq)
        out.side.append(side.copy())
        out.reversal.append(reversal)
    return out


def _stack(parts: list[FloatArray], n: int) -> FloatArray:
    return np.array(parts, dtype=np.float64).reshape(-1, n)


def _opt(x: float | np.floating[Any] | None) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _median(v: FloatArray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.median(v)) if len(v) else None


def _p95(v: FloatArray) -> float | None:
    v = v[np.isfinite(v)]
    return float(np.percentile(v, 95)) if len(v) else None


def _joint(name: str, j: int, steps: Sequence[_Steps], tpr: int | None,
           floor: float, n: int) -> JointDiagnosis:
    err = np.concatenate([_stack(s.error, n)[:, j] for s in steps]) if steps else np.zeros(0)
    dc = np.concatenate([_stack(s.dc, n)[:, j] for s in steps]) if steps else np.zeros(0)
    dq = np.concatenate([_stack(s.dq, n)[:, j] for s in steps]) if steps else np.zeros(0)
    side = np.concatenate([np.array(s.side, dtype=np.int64).reshape(-1, n)[:, j]
                           for s in steps]) if steps else np.zeros(0, np.int64)
    rev = np.concatenate([np.array(s.reversal, dtype=bool).reshape(-1, n)[:, j]
                          for s in steps]) if steps else np.zeros(0, bool)
    # Deadband: same-direction commanded changes only (a reversal first crosses the play).
    # A change counts as moving the joint when the joint moved beyond the floor in its
    # direction, and the change itself was one the encoder could see followed: a joint that
    # drifts by itself (settling, a load shifted by another joint) is not moved by a change
    # smaller than the floor.
    cand = np.isfinite(dc) & np.isfinite(dq) & (np.abs(dc) > 1e-12) & ~rev
    held = cand & (np.abs(dq) <= floor)
    moved = cand & (np.abs(dq) > floor) & (np.sign(dq) == np.sign(dc)) & (np.abs(dc) >= floor)
    below, above = err[side > 0], err[side < 0]
    return JointDiagnosis(
        name=name, steps=len(err),
        error_median=_median(np.abs(err)), error_p95=_p95(np.abs(err)),
        error_mean=_opt(np.mean(err)) if len(err) else None,
        ticks_per_rev=tpr, motion_floor=floor,
        deadband_held_max=_opt(np.max(np.abs(dc[held]))) if held.any() else None,
        deadband_moved_min=_opt(np.min(np.abs(dc[moved]))) if moved.any() else None,
        deadband_held_steps=int(held.sum()), deadband_moved_steps=int(moved.sum()),
        error_from_below=_median(below), error_from_above=_median(above),
        steps_from_below=len(below), steps_from_above=len(above))


def _rot_errors(a: FloatArray, b: FloatArray) -> FloatArray:
    """Geodesic angle (rad) between the orientations of pose rows ``a`` and ``b`` (m, rad)."""
    if not len(a):
        return np.zeros(0)
    return rotation_angle_between(matrix_from_euler(a[:, 3:6]), matrix_from_euler(b[:, 3:6]))


def _tool(eps: Sequence[_Episode], steps: Sequence[_Steps]) -> ToolDiagnosis:
    p_e = np.concatenate([e.p_e[s.rows] for e, s in zip(eps, steps, strict=True)]) \
        if eps else np.zeros((0, 6))
    p_obs = np.concatenate([e.p_obs[s.rows] for e, s in zip(eps, steps, strict=True)]) \
        if eps else np.zeros((0, 6))
    fk_ok = np.all(np.isfinite(p_e[:, :3]), axis=1)
    seen = fk_ok & np.all(np.isfinite(p_obs[:, :3]), axis=1)
    d = p_obs[seen, :3] - p_e[seen, :3]
    pos = np.linalg.norm(d, axis=1)
    rot_ok = seen & np.all(np.isfinite(p_obs[:, 3:6]), axis=1) & \
        np.all(np.isfinite(p_e[:, 3:6]), axis=1)
    rot = _rot_errors(p_obs[rot_ok], p_e[rot_ok])
    mean = d.mean(axis=0) if len(d) else None
    offset = None if mean is None else (float(mean[0]), float(mean[1]), float(mean[2]))
    return ToolDiagnosis(
        observed=int(seen.sum()), unobserved=int((fk_ok & ~seen).sum()),
        pos_median=_median(pos), pos_p95=_p95(pos),
        pos_mean_offset=offset,
        rot_observed=int(rot_ok.sum()), rot_median=_median(rot), rot_p95=_p95(rot))


def _timing(eps: Sequence[_Episode], requested: float | None) -> TimingDiagnosis:
    ticks = sum(len(e.t) for e in eps)
    intervals = 0
    span = 0.0
    step_durations = []
    for e in eps:
        t = e.t[np.isfinite(e.t)]
        if len(t) >= 2:
            intervals += len(t) - 1
            span += float(t[-1] - t[0])
        ends = e.t[np.flatnonzero(e.step_end)]
        step_durations.append(np.diff(ends))
    phases = {}
    for p in PHASES:
        v = np.concatenate([e.phases[p] for e in eps]) if eps else np.zeros(0)
        m = _median(v)
        if m is not None:
            phases[p] = m
    dur = np.concatenate(step_durations) if step_durations else np.zeros(0)
    return TimingDiagnosis(ticks=ticks, requested_hz=requested,
                           achieved_hz=intervals / span if span > 0 else None,
                           step_median_s=_median(dur), phase_median_s=phases)


def _final(e: _Episode, s: _Steps) -> tuple[float | None, float | None, float | None,
                                             float | None]:
    """FK position and rotation error to the target, ``|p_obs - p_e|`` and ``|p_obs - p_g|``
    at the last step end with a reading."""
    if not s.rows:
        return None, None, None, None
    i = s.rows[-1]
    p_e, p_g, p_obs = e.p_e[i], e.p_g[i], e.p_obs[i]
    fk_pos = _opt(np.linalg.norm(p_e[:3] - p_g[:3]))
    fk_rot = _opt(_rot_errors(p_e[None], p_g[None])[0])
    if not np.all(np.isfinite(p_obs[:3])):
        return fk_pos, fk_rot, None, None
    return (fk_pos, fk_rot, _opt(np.linalg.norm(p_obs[:3] - p_e[:3])),
            _opt(np.linalg.norm(p_obs[:3] - p_g[:3])))


def _target(rec: EpisodeRecord, e: _Episode | None) -> tuple[float, ...] | None:
    target = rec.meta.get("target") or (rec.meta.get("summary") or {}).get("target")
    if isinstance(target, list) and len(target) == 6 and \
            all(isinstance(x, int | float) for x in target):
        return tuple(float(x) for x in target)
    if e is not None and len(e.p_g) and np.all(np.isfinite(e.p_g[0])):
        return tuple(float(x) for x in e.p_g[0])
    return None


def _robot_joints(rec: Recording) -> list[str] | None:
    joints = (rec.meta.get("robot") or {}).get("joints")
    if isinstance(joints, list) and joints and all(isinstance(j, str) for j in joints):
        return list(joints)
    return None


def _requested_hz(recs: Sequence[Recording]) -> float | None:
    rates = {float(r) for rec in recs
             if isinstance(r := (rec.meta.get("runner") or {}).get("rate_hz"), int | float)}
    return rates.pop() if len(rates) == 1 else None


def _robot_of(recordings: Sequence[Recording]) -> tuple[list[str] | None, str | None]:
    """The joint names and robot name that the recordings' ``run.json`` give (``None`` where
    none does); :class:`DiagnosisError` names two recordings whose joints differ."""
    names: list[str] | None = None
    named_by: Path | None = None
    robot: str | None = None
    for rec in recordings:
        recorded = _robot_joints(rec)
        if recorded is None:
            continue
        if names is None:
            names, named_by = recorded, rec.directory
            r = (rec.meta.get("robot") or {}).get("name")
            robot = r if isinstance(r, str) else None
        elif recorded != names:
            raise DiagnosisError(f"{str(rec.directory)!r} records joints {recorded}, "
                                 f"{str(named_by)!r} records {names}: diagnose recordings "
                                 "of one robot together")
    return names, robot


def _episode(rec: Recording, ep: EpisodeRecord, damage: list[str], c: _Episode | None,
             s: _Steps | None, n: int) -> tuple[EpisodeDiagnosis, EpisodeSeries | None]:
    """One episode's outcome, and what the figures draw of it (``None`` when unreadable)."""
    source = str(rec.directory)
    summary = ep.meta.get("summary") or {}
    fk_pos = fk_rot = obs_fk = obs_target = None
    n_steps = 0
    # An episode not diagnosed (its rows unreadable, missing or wrong) has no outcome: what
    # run.json says of it is not taken for one (a damaged episode is never a success).
    success = summary.get("success") if isinstance(summary.get("success"), bool) and \
        not damage else None
    series = None
    if c is not None and s is not None:
        fk_pos, fk_rot, obs_fk, obs_target = _final(c, s)
        n_steps = int(c.step_end.sum())
        if n_steps:
            success = bool(np.any(c.success & c.step_end))
        t0 = c.t[np.isfinite(c.t)][0] if np.isfinite(c.t).any() else 0.0
        series = EpisodeSeries(
            source=source, index=ep.index, t=c.t - t0, q=c.q, command=c.command,
            ends=np.array(s.rows, dtype=np.int64), error=_stack(s.error, n),
            side=np.array(s.side, dtype=np.int64).reshape(-1, n),
            p_e=c.p_e[s.rows], p_g=c.p_g[s.rows], p_obs=c.p_obs[s.rows])
    cause = ep.meta.get("cause")
    return EpisodeDiagnosis(
        source=source, index=ep.index, status=ep.status, partial=ep.partial, rows=ep.rows,
        steps=n_steps, success=success, target=_target(ep, c), final_fk_pos=fk_pos,
        final_fk_rot=fk_rot, final_obs_fk=obs_fk, final_obs_target=obs_target,
        cause=cause if isinstance(cause, str) else None,
        damage=tuple(dict.fromkeys(damage))), series


def diagnose_recordings(recordings: Sequence[Recording],
                        motion_floor: float | None = None) -> Diagnosis:
    """The diagnosis of ``recordings`` together (one robot; :class:`DiagnosisError` names the
    directory of one whose joints differ). ``motion_floor`` (rad): the measured change below
    which a joint counts as still (default :data:`MOTION_FLOOR_TICKS` encoder ticks, or
    :data:`DEFAULT_MOTION_FLOOR` when the resolution is unknown)."""
    if not recordings:
        raise DiagnosisError("no recording to diagnose")
    if motion_floor is not None and not (math.isfinite(motion_floor) and motion_floor >= 0):
        raise DiagnosisError(f"motion_floor must be a finite angle >= 0 (rad), got "
                             f"{motion_floor!r}")
    names, robot = _robot_of(recordings)
    tables: list[tuple[Recording, EpisodeRecord, pa.Table | None, list[str]]] = []
    n: int | None = None if names is None else len(names)
    for rec in recordings:
        for ep in rec.episodes:
            table, damage = _read(ep)
            if table is not None:
                width = _joints_of(table)
                if n is None:
                    n = width
                elif width != n:
                    damage.append(f"{str(ep.path)!r}: {width} joints, the recordings have "
                                  f"{n}: not diagnosed")
                    table = None
            tables.append((rec, ep, table, damage))
    if n is None:
        where = ", ".join(repr(str(r.directory)) for r in recordings)
        raise DiagnosisError(f"no readable episode in {where} and no joint names in its "
                             "run.json: nothing to diagnose")
    if tables and all(tb is None for _, _, tb, _ in tables):
        where = ", ".join(repr(str(r.directory)) for r in recordings)
        first = next((x for _, _, _, dmg in tables for x in dmg), "no rows")
        more = len(tables) - 1
        raise DiagnosisError(f"nothing to diagnose in {where}: no episode can be diagnosed "
                             f"({first}{f'; and {more} more episodes' if more else ''})")
    if names is None:
        names = [f"joint{j}" for j in range(n)]
    columns = [None if tb is None else _columns(tb, n) for _, _, tb, _ in tables]
    readable = [c for c in columns if c is not None]
    tprs = _ticks_per_rev(readable, n)
    if motion_floor is not None:
        floors = np.full(n, float(motion_floor))
    else:
        floors = np.array([DEFAULT_MOTION_FLOOR if t is None else
                           MOTION_FLOOR_TICKS * 2.0 * math.pi / t for t in tprs])
    steps = [None if c is None else _steps(c, floors) for c in columns]
    ok = [(c, s) for c, s in zip(columns, steps, strict=True) if c is not None and s is not None]
    ok_cols = [c for c, _ in ok]
    ok_steps = [s for _, s in ok]
    joints = tuple(_joint(names[j], j, ok_steps, tprs[j], float(floors[j]), n)
                   for j in range(n))
    episodes = []
    series = []
    for (rec, ep, _, damage), c, s in zip(tables, columns, steps, strict=True):
        episode, one = _episode(rec, ep, damage, c, s, n)
        episodes.append(episode)
        if one is not None:
            series.append(one)
    return Diagnosis(
        sources=tuple(str(r.directory) for r in recordings), robot=robot,
        joint_names=tuple(names),
        ticks_source="the recorded encoder ticks" if any(t is not None for t in tprs) else None,
        joints=joints, tool=_tool(ok_cols, ok_steps),
        timing=_timing(readable, _requested_hz(recordings)), episodes=tuple(episodes),
        damage=tuple(str(d) for r in recordings for d in r.damage), series=tuple(series))


def diagnose(directories: Iterable[str | Path], motion_floor: float | None = None) -> Diagnosis:
    """Load the run directories (:func:`policies.episodes.load_run`: damaged ones as far as
    they go; :class:`RecordingError` names one that is not a recording) and diagnose them
    together (:func:`diagnose_recordings`)."""
    return diagnose_recordings([load_run(d) for d in directories], motion_floor)


# -- the text report --------------------------------------------------------------------------


def _a(rad: float | None, j: JointDiagnosis, signed: bool = False, width: int = 20) -> str:
    """An angle as ``deg (ticks)``, ``-`` when unknown, right-aligned in ``width``."""
    if rad is None:
        return f"{'-':>{width}s}"
    sign = "+" if signed else ""
    text = f"{math.degrees(rad):{sign}.3f} deg"
    ticks = j.ticks(rad)
    if ticks is not None:
        text += f" ({ticks:{sign}.1f})"
    return f"{text:>{width}s}"


def _mm(m: float | None, digits: int = 1) -> str:
    return "-" if m is None else f"{m * 1e3:.{digits}f}"


def format_diagnosis(d: Diagnosis) -> str:
    """The diagnosis as a readable report (the figures of :meth:`Diagnosis.to_dict`)."""
    out: list[str] = []
    w = out.append
    if len(d.sources) == 1:
        w(f"diagnosis of {d.sources[0]}")
    else:
        w(f"diagnosis of {len(d.sources)} recordings together:")
        out.extend(f"  {s}" for s in d.sources)
    tprs = sorted({j.ticks_per_rev for j in d.joints if j.ticks_per_rev is not None})
    enc = (f"encoder {', '.join(map(str, tprs))} ticks/rev (from {d.ticks_source}); "
           "angles in deg (encoder ticks)") if tprs else \
        "encoder resolution unknown: angles in deg"
    w(f"  robot {d.robot or '-'} ({', '.join(d.joint_names)})")
    w(f"  {enc}")
    c = d.outcome_counts()
    w(f"  episodes {len(d.episodes)}: {c['complete']} complete, {c['stopped']} stopped, "
      f"{c['interrupted']} interrupted, {c['unknown']} unknown; {c['succeeded']} succeeded; "
      f"{d.steps} steps; {c['damaged']} damaged")
    w("")
    w("steady-state joint error at step ends, e = measured - commanded")
    w(f"  {'joint':12s} {'steps':>5s} {'median |e|':>20s} {'p95 |e|':>20s} {'mean e':>20s}")
    for j in d.joints:
        w(f"  {j.name:12s} {j.steps:5d} {_a(j.error_median, j)} {_a(j.error_p95, j)} "
          f"{_a(j.error_mean, j, signed=True)}")
    w("")
    floor = d.joints[0] if d.joints else None
    fl = "" if floor is None else f"; motion floor {_a(floor.motion_floor, floor, width=0)}"
    w(f"deadband seen: commanded change between step ends, same direction{fl}")
    w(f"  {'joint':12s} {'largest held':>20s} {'smallest moved':>20s} {'held':>6s} "
      f"{'moved':>6s}")
    for j in d.joints:
        w(f"  {j.name:12s} {_a(j.deadband_held_max, j)} {_a(j.deadband_moved_min, j)} "
          f"{j.deadband_held_steps:6d} {j.deadband_moved_steps:6d}")
    w("")
    w("backlash seen: median e approaching from above minus from below")
    w(f"  {'joint':12s} {'from below':>20s} {'from above':>20s} {'backlash':>20s} "
      f"{'steps below/above':>18s}")
    for j in d.joints:
        counts = f"{j.steps_from_below}/{j.steps_from_above}"
        w(f"  {j.name:12s} {_a(j.error_from_below, j, signed=True)} "
          f"{_a(j.error_from_above, j, signed=True)} {_a(j.backlash, j, signed=True)} "
          f"{counts:>18s}")
    w("")
    t = d.tool
    total = t.observed + t.unobserved
    if t.observed == 0:
        w(f"camera vs FK tool pose: not observed (no camera pose of the tool at any of "
          f"{total} step ends)")
    else:
        off = t.pos_mean_offset or (math.nan,) * 3
        w(f"camera vs FK tool pose at step ends: {t.observed} of {total} steps observed, "
          f"{t.unobserved} not")
        w(f"  position |p_obs - p_e|  median {_mm(t.pos_median)} mm, p95 {_mm(t.pos_p95)} mm; "
          f"mean p_obs - p_e ({', '.join(f'{x * 1e3:+.1f}' for x in off)}) mm")
        if t.rot_observed and t.rot_median is not None and t.rot_p95 is not None:
            w(f"  rotation               median {math.degrees(t.rot_median):.2f} deg, "
              f"p95 {math.degrees(t.rot_p95):.2f} deg over {t.rot_observed} steps")
        else:
            w("  rotation               not observed (the observations give position only)")
    w("")
    tm = d.timing
    req = "-" if tm.requested_hz is None else f"{tm.requested_hz:g} Hz"
    ach = "-" if tm.achieved_hz is None else f"{tm.achieved_hz:.1f} Hz"
    step = "-" if tm.step_median_s is None else f"{tm.step_median_s * 1e3:.0f} ms"
    w(f"loop: requested {req}, achieved {ach} over {tm.ticks} ticks; step duration median "
      f"{step}")
    if tm.phase_median_s:
        w("  phase medians (ms) " + ", ".join(f"{k} {v * 1e3:.2f}"
                                             for k, v in tm.phase_median_s.items()))
    w("")
    w("episodes (errors at the last step end, mm)")
    several = len(d.sources) > 1
    run_head = f"{'run':24s} " if several else ""
    w(f"  {run_head}{'ep':>4s} {'status':12s} {'steps':>5s} {'success':>7s} "
      f"{'FK-target':>9s} {'camera-FK':>9s} {'cam-target':>10s}  cause")
    for e in d.episodes:
        succ = "-" if e.success is None else ("yes" if e.success else "no")
        run = f"{Path(e.source).name[:24]:24s} " if several else ""
        w(f"  {run}{e.index:4d} {e.status:12s} {e.steps:5d} {succ:>7s} "
          f"{_mm(e.final_fk_pos):>9s} {_mm(e.final_obs_fk):>9s} {_mm(e.final_obs_target):>10s}"
          f"  {e.cause or ''}".rstrip())
    damage = [*d.damage, *(x for e in d.episodes for x in e.damage)]
    if damage:
        w("")
        w("damage (diagnosed as far as the files go)")
        out.extend(f"  {x}" for x in damage)
    return "\n".join(out)


# -- figures ----------------------------------------------------------------------------------


def require_matplotlib() -> None:
    """:class:`DiagnosisError` saying what to install when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError as err:
        raise DiagnosisError(
            f"the figures need matplotlib, which is not installed: pip install "
            f"'fkdrl-hil[{PLOT_EXTRA}]' (or 'matplotlib>=3.8')") from err


def write_figures(d: Diagnosis, folder: str | Path, max_episodes: int = 8) -> list[Path]:
    """Write ``joints.png`` and ``tool_errors.png`` into ``folder`` (created); returns their
    paths. ``max_episodes``: how many episodes ``joints.png`` overlays (the first ones).
    Drawn with matplotlib's Agg canvas (no display, no pyplot state)."""
    require_matplotlib()
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    return [_joints_figure(d, out / "joints.png", max_episodes),
            _tool_figure(d, out / "tool_errors.png")]


def _canvas(fig: Any, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=110)
    return path


def _label(s: EpisodeSeries, several: bool) -> str:
    return f"{Path(s.source).name} ep {s.index}" if several else f"ep {s.index}"


def _joints_figure(d: Diagnosis, path: Path, max_episodes: int) -> Path:
    from matplotlib.figure import Figure

    n = len(d.joint_names)
    shown = d.series[:max_episodes]
    several = len(d.sources) > 1
    fig = Figure(figsize=(12, 2.4 * n + 1.0), layout="constrained")
    axes = fig.subplots(n, 2, squeeze=False, sharex="col")
    colours = [f"C{i % 10}" for i in range(len(shown))]
    for j, name in enumerate(d.joint_names):
        ax, ex = axes[j]
        for s, col in zip(shown, colours, strict=False):
            ax.plot(s.t, np.degrees(s.command[:, j]), "--", color=col, lw=1.0)
            ax.plot(s.t, np.degrees(s.q[:, j]), "-", color=col, lw=1.2,
                    label=_label(s, several) if j == 0 else None)
            te = s.t[s.ends]
            err = np.degrees(s.error[:, j])
            for side, marker in ((1, "^"), (-1, "v"), (0, "o")):
                m = s.side[:, j] == side
                if m.any():
                    ex.scatter(te[m], err[m], marker=marker, color=col, s=18)
        jd = d.joints[j]
        for value, style in ((jd.error_from_below, ":"), (jd.error_from_above, "-.")):
            if value is not None:
                ex.axhline(math.degrees(value), color="0.4", ls=style, lw=0.8)
        ex.axhline(0.0, color="0.7", lw=0.6)
        ax.set_ylabel(f"{name} (deg)")
        ex.set_ylabel("measured - commanded (deg)")
        ax.grid(alpha=0.3)
        ex.grid(alpha=0.3)
    axes[0, 0].set_title("joint angle: measured (solid), commanded (dashed)")
    axes[0, 1].set_title("error at step ends: ^ approached from below, v from above")
    axes[-1, 0].set_xlabel("time in episode (s)")
    axes[-1, 1].set_xlabel("time in episode (s)")
    if shown:
        axes[0, 0].legend(fontsize=7, loc="best")
    more = f" (first {len(shown)} of {len(d.series)} episodes)" if len(d.series) > len(shown) \
        else ""
    fig.suptitle(f"{d.robot or 'robot'}: commanded vs measured joints{more}")
    return _canvas(fig, path)


def _tool_figure(d: Diagnosis, path: Path) -> Path:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12, 5), layout="constrained")
    ax, bx = fig.subplots(1, 2)
    targets = [(e.target, e.final_fk_pos) for e in d.episodes
               if e.target is not None and e.final_fk_pos is not None]
    if targets:
        xy = np.array([t[:2] for t, _ in targets])
        err = np.array([v for _, v in targets]) * 1e3
        sc = ax.scatter(xy[:, 0], xy[:, 1], c=err, cmap="viridis", s=60, edgecolors="k")
        fig.colorbar(sc, ax=ax, label="final FK error to target (mm)")
    else:
        ax.text(0.5, 0.5, "no episode ended a step", ha="center", transform=ax.transAxes)
    ax.set_title("targets, coloured by the final FK tool error")
    pts = []
    unseen = []
    for s in d.series:
        ok = np.all(np.isfinite(s.p_e[:, :2]), axis=1)
        seen = ok & np.all(np.isfinite(s.p_obs[:, :3]), axis=1)
        for i in np.flatnonzero(seen):
            pts.append((*s.p_e[i, :2], np.linalg.norm(s.p_obs[i, :3] - s.p_e[i, :3])))
        unseen.extend(s.p_e[ok & ~seen, :2].tolist())
    if unseen:
        u = np.array(unseen)
        bx.scatter(u[:, 0], u[:, 1], facecolors="none", edgecolors="0.6", s=20,
                   label="not observed")
    if pts:
        p = np.array(pts)
        mm = p[:, 2] * 1e3
        # Scaled to the 95th percentile, so one bad view does not wash out the rest.
        top = float(np.percentile(mm, 95))
        sc = bx.scatter(p[:, 0], p[:, 1], c=mm, cmap="magma_r", s=30, vmin=0.0,
                        vmax=max(top, 1e-3), edgecolors="0.3", linewidths=0.4)
        fig.colorbar(sc, ax=bx, label="|p_obs - p_e| (mm)",
                     extend="max" if mm.max() > top else "neither")
        bx.set_title("tool at step ends (FK), coloured by the camera-vs-FK error")
    else:
        bx.set_title("camera vs FK: not observed")
        bx.text(0.5, 0.5, "no camera observation of the tool\nin these recordings",
                ha="center", va="center", transform=bx.transAxes)
    if unseen:
        bx.legend(fontsize=8, loc="best")
    for a in (ax, bx):
        a.set_xlabel("x (m, base frame)")
        a.set_ylabel("y (m)")
        a.set_aspect("equal", adjustable="datalim")
        a.grid(alpha=0.3)
    fig.suptitle(f"{d.robot or 'robot'}: tool errors over the workspace")
    return _canvas(fig, path)
