"""The picture of a recorded episode, for any face (``fkdrl episodes plot``, the Recordings
page): commanded against measured joints, the tool's error to the target, the loop period,
the tick phases and, where asked, the camera frame of one tick beside them.

matplotlib comes with the ``plot`` extra (``pip install 'fkdrl-hil[plot]'``) and is imported
inside the functions, never at import time. Figures are built without pyplot (no global state,
no display): :func:`episode_figure` returns a :class:`matplotlib.figure.Figure` whose lines
(and camera image) carry the data drawn, so that what a picture shows can be checked against
its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

FIRST, LAST = "first", "last"
FrameChoice = str | int
"""Which camera frame to draw: :data:`FIRST` or :data:`LAST` (the first or last tick that
noted one), or a tick number (the ``tick`` column's value)."""


class PlotError(ValueError):
    """An episode that cannot be drawn as asked; the message names the episode and the value."""


def frame_choice(text: str) -> FrameChoice:
    """``"first"``, ``"last"`` or a tick number (>= 0) from ``text``; :class:`ValueError`
    naming ``text`` otherwise."""
    word = text.strip().lower()
    if word in (FIRST, LAST):
        return word
    try:
        tick = int(word)
    except ValueError:
        raise ValueError(f"{text!r} is not first, last or a tick number") from None
    if tick < 0:
        raise ValueError(f"{text!r} is not first, last or a tick number (ticks count from 0)")
    return tick


@dataclass(frozen=True)
class CameraFrame:
    """One camera frame of an episode: ``image`` BGR uint8 ``(H, W, 3)``, the ``tick`` that
    noted it, ``t`` (s since the episode's first tick), ``index`` in the episode's video."""

    image: np.ndarray
    tick: int
    t: float
    index: int


def _column(table: Any, name: str) -> list[Any]:
    return table.column(name).to_pylist() if name in table.column_names else \
        [None] * table.num_rows


def episode_camera_frame(ep: Any, choice: FrameChoice, table: Any = None) -> CameraFrame:
    """The camera frame that tick ``choice`` of ``ep`` (:class:`policies.episodes.EpisodeRecord`)
    noted, read from the episode's video beside its rows. :class:`PlotError` naming the value
    when the episode has no video, the tick is not one of the episode's, or it noted no frame."""
    from hil.recorder import VideoError, read_video_frame
    from policies.episodes import RecordingError, video_file_name

    try:
        table = ep.table() if table is None else table
    except RecordingError as err:
        raise PlotError(str(err)) from err
    video = ep.path.parent / video_file_name(ep.index)
    ticks = _column(table, "tick")
    times = _column(table, "t")
    frame_of = _column(table, "video_frame")
    rows = [i for i, f in enumerate(frame_of) if isinstance(f, int) and f >= 0]
    if not rows or not video.is_file():
        raise PlotError(f"episode {ep.index} has no camera frames (recorded without a camera "
                        f"or with --no-video; no {video.name}): frame {choice!r} cannot be "
                        "drawn")
    if choice == FIRST:
        row = rows[0]
    elif choice == LAST:
        row = rows[-1]
    elif isinstance(choice, int) and not isinstance(choice, bool):
        known = [k for k in ticks if isinstance(k, int)]
        at = [i for i, k in enumerate(ticks) if k == choice]
        if not at:
            raise PlotError(f"tick {choice} is out of range: episode {ep.index} has ticks "
                            f"{min(known)} .. {max(known)}" if known else
                            f"tick {choice}: episode {ep.index} has no ticks")
        row = at[0]
        if row not in rows:
            raise PlotError(f"tick {choice} of episode {ep.index} noted no camera frame "
                            f"(ticks with one: {ticks[rows[0]]} .. {ticks[rows[-1]]})")
    else:
        raise PlotError(f"frame {choice!r} is not first, last or a tick number")
    try:
        image = read_video_frame(video, frame_of[row])
    except VideoError as err:
        raise PlotError(f"episode {ep.index}, tick {ticks[row]}: {err}") from err
    t0 = next((v for v in times if isinstance(v, int | float)), 0.0)
    t_row = times[row] if isinstance(times[row], int | float) else t0
    return CameraFrame(image=image, tick=int(ticks[row]), t=float(t_row - t0),
                       index=int(frame_of[row]))


def episode_figure(ep: Any, meta: dict[str, Any], frame: CameraFrame | None = None) -> Any:
    """One recorded episode (:class:`policies.episodes.EpisodeRecord` with a readable table):
    commanded (dashed) against measured joint angles, the tool's position and rotation error
    to the target, the loop period against the requested one, and the time each phase of a
    tick took (stacked). Dotted verticals mark the ticks that end an MDP step; red ones a
    fault. With ``frame`` (:func:`episode_camera_frame`), that camera frame is drawn beside
    the plots (RGB; the image artist's gid ``camera``) and a magenta vertical marks its tick."""
    from matplotlib.figure import Figure

    from policies.episodes import Tick

    table = ep.table()
    t0 = _column(table, "t")
    if not t0:
        raise PlotError(f"episode {ep.index} has no ticks to plot")
    t = np.array(t0, dtype=float) - float(t0[0])
    n = len(t)
    joints = (meta.get("robot") or {}).get("joints") or []

    def matrix(name: str, width: int) -> Any:
        rows = _column(table, name)
        return np.array([r if r is not None else [np.nan] * width for r in rows], dtype=float)

    width = len(next((r for r in _column(table, "command") if r is not None), []))
    q = matrix("q", width)
    cmd = matrix("command", width)
    p_e = matrix("p_e", 6)
    p_g = matrix("p_g", 6)
    pos_mm = np.linalg.norm(p_e[:, :3] - p_g[:, :3], axis=1) * 1e3
    d_rot = np.abs((p_e[:, 3:] - p_g[:, 3:] + np.pi) % (2 * np.pi) - np.pi)
    rot_deg = np.degrees(np.linalg.norm(d_rot, axis=1))

    if frame is None:
        fig = Figure(figsize=(13, 11), layout="constrained")
        ax_q, ax_err, ax_dt, ax_ph = fig.subplots(4, 1, sharex=True)
    else:
        fig = Figure(figsize=(21, 11), layout="constrained")
        grid = fig.add_gridspec(4, 2, width_ratios=(3, 2))
        ax_q = fig.add_subplot(grid[0, 0])
        ax_err, ax_dt, ax_ph = (fig.add_subplot(grid[i, 0], sharex=ax_q) for i in (1, 2, 3))
        ax_cam = fig.add_subplot(grid[0:2, 1])
        ax_cam.imshow(frame.image[..., ::-1], gid="camera")  # BGR -> RGB
        ax_cam.set_axis_off()
        h, w = frame.image.shape[:2]
        ax_cam.set_title(f"camera at tick {frame.tick} (t {frame.t:.2f} s), video frame "
                         f"{frame.index}, {w}x{h}")
    for j in range(width):
        name = joints[j] if j < len(joints) else f"joint {j}"
        ax_q.plot(t, np.degrees(q[:, j]), color=f"C{j}", label=f"{name} measured",
                  gid=f"q:{j}")
        ax_q.plot(t, np.degrees(cmd[:, j]), color=f"C{j}", linestyle="--",
                  label=f"{name} commanded", gid=f"command:{j}")
    ax_q.set_ylabel("joint angle (deg)")
    ax_q.legend(fontsize=8, ncol=max(1, width), loc="best")
    ax_err.plot(t, pos_mm, color="C0", label="position error (mm)", gid="pos_error_mm")
    ax_err.plot(t, rot_deg, color="C1", label="rotation error (deg)", gid="rot_error_deg")
    ax_err.set_ylabel("tool error to target")
    ax_err.set_yscale("symlog", linthresh=1.0)
    ax_err.legend(fontsize=8, loc="best")
    if n > 1:
        period_ms = np.diff(t) * 1e3
        ax_dt.plot(t[1:], period_ms, color="C2", label="tick period", gid="period_ms")
    rate = (meta.get("runner") or {}).get("rate_hz")
    if isinstance(rate, int | float) and rate > 0:
        ax_dt.axhline(1e3 / rate, color="k", linestyle=":", label=f"requested ({rate:g} Hz)")
    ax_dt.set_ylabel("loop period (ms)")
    ax_dt.legend(fontsize=8, loc="best")
    phases = [c for c in Tick.COLUMNS if c.startswith("t_")]
    stack = [np.nan_to_num(np.array(_column(table, c), dtype=float)) * 1e3 for c in phases]
    ax_ph.stackplot(t, *stack, labels=[c[2:] for c in phases], gid="phases")
    ax_ph.set_ylabel("tick phases (ms, stacked)")
    ax_ph.set_xlabel("time in episode (s)")
    ax_ph.legend(fontsize=8, ncol=len(phases), loc="upper right")
    step_end = _column(table, "step_end")
    faults = _column(table, "fault")
    for ax in (ax_q, ax_err, ax_dt, ax_ph):
        for i in range(n):
            if step_end[i]:
                ax.axvline(t[i], color="0.5", linestyle=":", linewidth=0.8)
            if faults[i]:
                ax.axvline(t[i], color="r", linewidth=0.8)
        if frame is not None:
            ax.axvline(frame.t, color="m", linewidth=1.2, gid="frame_tick")
        ax.grid(True, alpha=0.3)
    summary = ep.meta.get("summary") or {}
    verdict = "success" if summary.get("success") else ep.status
    final = summary.get("pos_error")
    fig.suptitle(f"episode {ep.index}: {verdict}, {n} ticks"
                 + (f", final error {final * 1e3:.1f} mm" if isinstance(final, float) else "")
                 + f" ({(meta.get('robot') or {}).get('name', '?')})")
    return fig
