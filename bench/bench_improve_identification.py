"""How close the robot files that ``fkdrl improve`` identified are to the worn mock arm.

Run from the repository root after ``fkdrl improve --mock --realism worn`` runs::

    python bench/bench_improve_identification.py runs/proof/arm4-worn0 runs/proof/arm4-worn1

Each round's ``robot.yaml`` was fitted (``--strategy identify`` or ``both``) to the joints
recorded through the servo bus and the tool poses the virtual camera observed through the
tool marker. Against the mock's hidden truth (the drawn ``worn`` arm: its link geometry and
its encoders' zero offsets), over the joint readings of the *next* round's recorded steps
(every tick, other targets), printed: the distance between the FK tool position of a reading and the true
tool position, with the robot file and with the identified file (median, p95, mm).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from policies.episodes import load_run
from policies.kinematics import fk
from policies.realism import Realism
from policies.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("improve", nargs="+", type=Path)
    args = ap.parse_args()
    print("improve folder        round  samples  robot file p50/p95 mm   identified p50/p95 mm")
    for d in args.improve:
        state = json.loads((d / "improve.json").read_text())
        st = state["settings"]
        nominal = load_robot(st["robot"].removeprefix("builtin:"))
        real = Realism.draw(nominal, st["realism"], st["realism_seed"])
        truth = real.true_model(nominal)
        offset = np.asarray(real.servos.zero_offset)
        rounds = state["rounds"]
        for r in range(len(rounds) - 1):
            robot_file = d / f"round-{r}" / "robot.yaml"
            nxt = rounds[r + 1].get("session")
            if not robot_file.is_file() or not nxt:
                continue
            corrected = load_robot(robot_file)
            rec = load_run(d / nxt["recording"])
            q = np.concatenate([np.array([v for v in e.table().column("q").to_pylist()
                                          if v is not None]) for e in rec.episodes if e.readable])
            true_p = fk(truth, q - offset)[:, :3, 3]
            e0 = np.linalg.norm(fk(nominal, q)[:, :3, 3] - true_p, axis=1) * 1e3
            e1 = np.linalg.norm(fk(corrected, q)[:, :3, 3] - true_p, axis=1) * 1e3
            print(f"{d.name:<20}  {r:5d}  {len(q):7d}  {np.median(e0):7.2f} / "
                  f"{np.percentile(e0, 95):6.2f}        {np.median(e1):7.2f} / "
                  f"{np.percentile(e1, 95):6.2f}")


if __name__ == "__main__":
    main()
