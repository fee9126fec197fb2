"""The safety filter against pybullet's contact check: random commands, judged on the meshes.

For each robot, ``--commands`` random commands go through :class:`hil.safety.SafetyFilter`
the way the runner sends them: a random goal within the joint limits (one whose own pose is
clear of the table and the arm, so the walk does not sit at the table refusing most goals) is
chased one filtered tick at a time (step-limited), a new goal drawn when it is reached, when
the filter refuses a tick, or after ``--chase`` ticks. Every path the filter lets through (from the previous
command to the new one, at ``--substeps`` points) is set in a PyBullet DIRECT world holding the
robot's URDF and the table plane, and judged by pybullet's own contact check: any point where
two links that are not joined by a joint (nor in contact in every pose: the printed parts that
share a servo horn) come closer than ``-TOLERANCE``, or where a link other than the base goes
into the table plane, is a collision the filter let through.

The URDF is the robot's own: for the SO-101 the published one with its STL meshes
(TheRobotStudio/SO-ARM100 ``Simulation/SO101``, see ``bench/so101_geometry.py`` for how to get
it), which pybullet collides as the meshes' convex hulls; for the D-H arms (arm4, arm7) the URDF
this project writes for them (:func:`policies.urdf.urdf_from_model`), whose collision shapes
are the same capsules the filter checks, so there the check confirms the path proof.

Run from the repository root::

    python bench/bench_collision.py [--robots arm4 arm7 so101] [--commands 100000]
                                    [--so101-urdf /tmp/so101/so101_new_calib.urdf]

``--policies`` instead sends each shipped policy's commands on its own 100 test episodes
through the filter tick by tick (in the FK model) and counts the refusals.

Prints, per robot, the commands accepted and refused (by reason), the collisions found, the
worst penetration and the closest approach the filter allowed; ``--json`` writes them too.
Nothing is asserted; ``tests/policies/test_collision.py`` holds the fast checks.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pybullet as pb

from hil.safety import Flag, SafetyFilter
from policies.robot import RobotModel, load_robot
from policies.urdf import urdf_from_model

TOLERANCE = 1e-4
"""Penetration (m) below which two convex hulls count as touching, not colliding."""
REACH = 0.02
"""How far (m) apart contacts are still reported, for the closest approach."""
STRUCTURAL_SAMPLES = 300
"""Random poses over which a pair of links that always touches is found (and let be)."""


class Judge:
    """A URDF and the table plane in a PyBullet DIRECT client; :meth:`worst` of a pose."""

    def __init__(self, model: RobotModel, urdf: Path, rng: np.random.Generator) -> None:
        self.c = pb.connect(pb.DIRECT)
        self.body = pb.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.c)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=self.c)
        self.table = pb.createMultiBody(0, plane, basePosition=[0, 0, model.table_height],
                                        physicsClientId=self.c)
        names = {}
        parent = {}
        for j in range(pb.getNumJoints(self.body, physicsClientId=self.c)):
            info = pb.getJointInfo(self.body, j, physicsClientId=self.c)
            names[info[1].decode()] = j
            parent[j] = info[16]
        self.joints = [names[n] for n in model.joint_names]
        self.held = [(names[h.name], h.angle) for h in model.held if h.name in names]
        links = [-1, *range(pb.getNumJoints(self.body, physicsClientId=self.c))]
        self.label = {-1: pb.getBodyInfo(self.body, physicsClientId=self.c)[0].decode()}
        for j in links[1:]:
            self.label[j] = pb.getJointInfo(self.body, j, physicsClientId=self.c)[12].decode()
        self.shaped = [k for k in links
                       if pb.getCollisionShapeData(self.body, k, physicsClientId=self.c)]
        candidates = [(a, b) for i, a in enumerate(self.shaped) for b in self.shaped[i + 1:]
                      if parent.get(b) != a and parent.get(a) != b]
        always = set(candidates)
        for q in rng.uniform(model.lower, model.upper, size=(STRUCTURAL_SAMPLES, model.n_joints)):
            self.set(q)
            always = {p for p in always if self._gap(*p) < -TOLERANCE}
        self.pairs = [p for p in candidates if p not in always]
        self.let_be = sorted(always)
        self.moving = [k for k in self.shaped if k != -1]

    def set(self, q: np.ndarray) -> None:
        for j, v in zip(self.joints, q, strict=True):
            pb.resetJointState(self.body, j, float(v), physicsClientId=self.c)
        for j, v in self.held:
            pb.resetJointState(self.body, j, v, physicsClientId=self.c)

    def _gap(self, a: int, b: int, reach: float = 0.0) -> float:
        pts = pb.getClosestPoints(self.body, self.body, reach, a, b, physicsClientId=self.c)
        return min((p[8] for p in pts), default=np.inf)

    def worst(self, q: np.ndarray) -> tuple[float, str]:
        """The deepest contact (m, negative: penetration) at ``q`` and what it is between."""
        self.set(q)
        best, what = np.inf, ""
        for a, b in self.pairs:
            g = self._gap(a, b, REACH)
            if g < best:
                best, what = g, f"{self.label[a]} / {self.label[b]}"
        for k in self.moving:
            pts = pb.getClosestPoints(self.body, self.table, REACH, k, -1, physicsClientId=self.c)
            g = min((p[8] for p in pts), default=np.inf)
            if g < best:
                best, what = g, f"{self.label[k]} / table"
        return best, what

    def close(self) -> None:
        pb.disconnect(physicsClientId=self.c)


def clear_goal(safety: SafetyFilter, rng: np.random.Generator, tries: int = 200) -> np.ndarray:
    """A random joint vector within the limits whose pose is itself clear (where an arm may
    be sent): the way there is what the filter has to judge."""
    model = safety.model
    for _ in range(tries):
        goal = rng.uniform(model.lower, model.upper)
        if not safety.collisions(goal)[0]:
            return goal
    return goal


def run_robot(name: str, commands: int, substeps: int, chase: int, urdf: Path | None,
              seed: int) -> dict[str, Any]:
    model = load_robot(name)
    rng = np.random.default_rng(seed)
    tmp = None
    if urdf is None:
        tmp = tempfile.TemporaryDirectory()
        urdf = Path(tmp.name) / f"{name}.urdf"
        urdf.write_text(urdf_from_model(model))
    judge = Judge(model, urdf, rng)
    safety = SafetyFilter(model)
    q = model.home_q.copy()
    goal = q
    left = 0
    refused: Counter[str] = Counter()
    accepted = collisions = 0
    deepest, deepest_what, deepest_q = np.inf, "", None
    t0 = time.perf_counter()
    for k in range(commands):
        if left == 0 or np.allclose(q, goal):
            goal = clear_goal(safety, rng)
            left = chase
        out = safety.filter(goal, q)
        left -= 1
        if out.flags.rejected:
            refused[" + ".join(f.name or "" for f in Flag if f in out.flags and f.rejected)] += 1
            left = 0
            continue
        accepted += 1
        hit = False
        for s in range(1, substeps + 1):
            g, what = judge.worst(q + (out.q - q) * (s / substeps))
            if g < deepest:
                deepest, deepest_what, deepest_q = g, what, q + (out.q - q) * (s / substeps)
            hit |= g < -TOLERANCE
        collisions += hit
        q = out.q
        if (k + 1) % 10000 == 0:
            print(f"  {name}: {k + 1}/{commands} commands, {collisions} collisions, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    judge.close()
    if tmp is not None:
        tmp.cleanup()
    return {"robot": name, "urdf": str(urdf) if tmp is None else "generated", "commands": commands,
            "accepted": accepted, "refused": dict(refused), "collisions": collisions,
            "closest_m": float(deepest), "closest_between": deepest_what,
            "closest_q": None if deepest_q is None else [float(v) for v in deepest_q],
            "judged_pairs": len(judge.pairs),
            "let_be": [f"{judge.label[a]} / {judge.label[b]}" for a, b in judge.let_be],
            "seconds": time.perf_counter() - t0}


def run_policy(name: str, episodes: int, seed: int = 12345) -> dict[str, Any]:
    """The shipped policy on its own evaluation set (``fkdrl eval``'s episodes), in the FK
    model, each step's command sent through the filter one tick at a time from the joints it
    starts at until it arrives: the refusals it meets."""
    from policies.evaluate import eval_episodes
    from policies.onnx_policy import OnnxPolicy
    from policies.task import ReachTask

    model = load_robot(name)
    pol = OnnxPolicy.load(Path(__file__).resolve().parents[1] / "policies" / "shipped"
                          / f"{name}.onnx", model)
    task = ReachTask(model, pol.task_config)
    starts, _, goals = eval_episodes(task, episodes, seed)
    safety = SafetyFilter(model)
    refused: Counter[str] = Counter()
    ticks = 0
    for q0, goal in zip(starts, goals, strict=True):
        q = q0.copy()
        for _ in range(task.config.max_steps):
            obs = task.observation(q, goal)
            target = pol.act(obs)
            for _ in range(10_000):
                out = safety.filter(target, q)
                ticks += 1
                if out.flags.rejected:
                    refused[out.describe()] += 1
                    break
                q = out.q
                if np.allclose(q, np.clip(target, safety.lower, safety.upper)):
                    break
            if task.success(task.distance(task.observation(q, goal)[task.n:task.n + 6], goal)):
                break
    return {"robot": name, "episodes": episodes, "ticks": ticks, "refused": dict(refused)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", nargs="+", default=["arm4", "arm7", "so101"])
    ap.add_argument("--commands", type=int, default=100_000)
    ap.add_argument("--substeps", type=int, default=4, help="points judged on each step's path")
    ap.add_argument("--chase", type=int, default=200, help="most ticks spent on one goal")
    ap.add_argument("--so101-urdf", type=Path, default=Path("/tmp/so101/so101_new_calib.urdf"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--policies", action="store_true",
                    help="instead: the shipped policies on their own test sets (100 episodes)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    results = []
    if args.policies:
        for name in args.robots:
            r = run_policy(name, 100)
            results.append(r)
            print(f"{name} policy: {r['episodes']} test episodes, {r['ticks']} filtered ticks, "
                  f"refused {r['refused'] or 'none'}", flush=True)
        if args.json:
            args.json.write_text(json.dumps(results, indent=1))
        return 0
    for name in args.robots:
        urdf = None
        if name == "so101":
            if not args.so101_urdf.is_file():
                print(f"so101: no URDF at {args.so101_urdf} (see bench/so101_geometry.py)")
                return 2
            urdf = args.so101_urdf
        r = run_robot(name, args.commands, args.substeps, args.chase, urdf, args.seed)
        results.append(r)
        print(f"{name}: {r['commands']} commands, {r['accepted']} accepted, refused {r['refused']}; "
              f"collisions {r['collisions']}; closest {r['closest_m'] * 1e3:.1f} mm "
              f"({r['closest_between']}); {r['judged_pairs']} link pairs judged, let be "
              f"{r['let_be']}; {r['seconds']:.0f} s", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
