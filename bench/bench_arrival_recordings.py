"""The arrival model on an ``fkdrl improve`` folder's recordings: fitted to round 0, tested on
the later rounds' reach steps.

Run from the repository root::

    python bench/bench_arrival_recordings.py runs/proof/arm7-probe-worn0 [...]

Per folder, the arrival model (``policies.arrival.fit_arrival``) is fitted, in round 0's
planning robot (the identified ``robot.yaml`` where there is one), to round 0's reach session
and its probe session (``--probe-episodes``), and tested on the settled steps of every later
round's session: printed, the median per joint of |predicted - settled reading| (deg) and the
median and mean distance between the tool positions of the predicted and of the read joints
(mm), for the fit as ``fkdrl improve`` makes it, with every step weighed alike
(``robust=False``), with the loaded model only (``free_play=False``), and from the probe
session alone. Nothing is asserted.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from policies.algos.run_dir import read_config
from policies.arrival import ArrivalError, fit_arrival
from policies.finetune import real_transitions
from policies.kinematics import frame_positions
from policies.robot import load_robot
from policies.task import ReachTask


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("improve", type=Path, nargs="+", help="fkdrl improve folders")
    args = ap.parse_args()
    for d in args.improve:
        r0 = d / "round-0"
        robot = load_robot(str(r0 / "robot.yaml") if (r0 / "robot.yaml").is_file() else "arm7")
        task = ReachTask(robot, read_config(r0 / "run").task)
        n = task.n
        reach = real_transitions(task, [r0 / "session" / "recording"], "fk")
        probe = (real_transitions(task, [r0 / "probe" / "recording"], "fk", probes=True)
                 if (r0 / "probe" / "recording").is_dir() else None)
        later = sorted(p / "session" / "recording" for p in d.glob("round-*")
                       if p.name != "round-0" and (p / "session" / "recording").is_dir())
        test = real_transitions(task, later, "fk")
        parts = [reach] if probe is None else [reach, probe]

        def data(ps: list[Any], n: int = n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            return (np.concatenate([p.command for p in ps]),
                    np.concatenate([p.next_obs[:, :n] for p in ps]),
                    np.concatenate([p.obs[:, :n] for p in ps]))

        print(f"{d}: fitted to {sum(len(p) for p in parts)} steps of round 0, tested on "
              f"{len(test)} steps of {len(later)} later sessions")
        fits: list[tuple[str, list[Any], dict[str, bool]]] = [
            ("as improve fits it", parts, {}), ("every step alike", parts, {"robust": False}),
            ("loaded model only", parts, {"free_play": False})]
        if probe is not None:
            fits.append(("probe steps only", [probe], {}))
        qt = test.next_obs[:, :n]
        tool_read = frame_positions(robot, qt)[..., -1, :]
        for label, ps, kw in fits:
            try:
                m = fit_arrival(robot, *data(ps), **kw)
            except ArrivalError as err:
                print(f"  {label:<20} not fitted: {err}")
                continue
            pred = m.arrive(robot, test.command, test.obs[:, :n])
            deg = np.round(np.degrees(np.median(np.abs(pred - qt), axis=0)), 2).tolist()
            mm = np.linalg.norm(frame_positions(robot, pred)[..., -1, :] - tool_read, axis=-1) * 1e3
            print(f"  {label:<20} joints deg {deg}; tool mm median {np.median(mm):.2f} "
                  f"mean {mm.mean():.2f}")


if __name__ == "__main__":
    main()
