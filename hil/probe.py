"""Probing the arm: random safe poses around a policy's reach, recorded for identification.

Where a worn arm's joints settle when commanded (:mod:`policies.arrival`) is fitted to the
settled steps of recordings. Reach episodes are poor data for it: a policy repeats its
command, so ten episodes hold a few tens of distinct poses, all approached the same way. A
*probe* session records steps that spread: :class:`ProbePolicy` stands in for the policy in
the runner and commands, at the first step of an episode and then at every other step on
average, a pose drawn within ``spread`` (rad, per joint, uniform) of the policy's own command
for a random block placement, so the poses cover the region the policy works in, with
motions from every side; the steps between are small moves within ``fine`` of the last pose,
the size of a policy's corrections, so that what the gears' play does on a small reversal
(the link stays on the flank the last large motion left it) is in the data too. Everything else is the runner's:
the safety filter, the tracking monitor, the settle criterion of the policy, the recorder.

A drawn pose is used only if the safety filter would let the arm reach it: every tick of the
filter's ramp from the present command passes its checks and keeps every link ``margin``
further above the table than the filter demands (so the ramp the runner actually takes, from
a command a little off the one assumed, passes too). A pose that fails is drawn again; after ``MAX_DRAWS`` failures the policy's own
command is used, and failing that the present pose is held.

The recorded steps are for identification (the arrival model, the kinematics where the camera
saw the tool), not MDP transitions of the policy: ``fkdrl finetune --probes`` and ``fkdrl
improve --probe-episodes`` read them so.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt

from hil.safety import SafetyFilter
from policies.targets import sample_blocks, target_pose_for_block
from policies.task import ReachTask, StepSemantics, TaskConfig

FloatArray = npt.NDArray[np.float64]

DEFAULT_SPREAD = math.radians(10.0)
"""rad: how far from the policy's command a probe pose may lie, per joint."""
MAX_SPREAD = math.radians(45.0)
DEFAULT_FINE = math.radians(2.0)
"""rad: how far a small move may go from the last pose, per joint."""
FINE_SHARE = 0.5
"""The share of an episode's later steps that are small moves."""
DEFAULT_MARGIN = 0.01
"""m: extra table clearance of a probe pose beyond the safety filter's."""
MAX_DRAWS = 200
FOLLOW_TOLERANCE = math.radians(5.0)
"""rad: joints read within this of the last probe pose are taken to be at it (sag, play)."""


class ProbePolicy:
    """The runner's :class:`hil.runner.Policy` for a probe session around ``policy``
    (module docstring). ``safety``: the runner's filter (same config and tick);
    ``seed``: of the poses drawn."""

    correctable = False
    """The runner's closed-loop correction leaves its commands alone: each is a pose chosen
    to be measured, not an attempt at the goal."""

    def __init__(self, policy: Any, safety: SafetyFilter, *, spread: float = DEFAULT_SPREAD,
                 fine: float = DEFAULT_FINE, margin: float = DEFAULT_MARGIN,
                 seed: int = 0) -> None:
        if not (0.0 < spread <= MAX_SPREAD):
            raise ValueError(f"probe spread must be within (0, {math.degrees(MAX_SPREAD):.0f}] "
                             f"deg, got {math.degrees(spread):.3g} deg")
        if not (0.0 < fine <= spread):
            raise ValueError(f"probe fine moves must be within (0, spread], got "
                             f"{math.degrees(fine):.3g} deg")
        if not (0.0 <= margin <= 0.1):
            raise ValueError(f"probe margin must be within [0, 0.1] m, got {margin!r}")
        self.policy = policy
        self.safety = safety
        self.model = safety.model
        self.spread = float(spread)
        self.fine = float(fine)
        self.margin = float(margin)
        self.seed = int(seed)
        self.task = ReachTask(self.model, policy.task_config)
        self._rng = np.random.default_rng(seed)
        #: How the last pose was chosen: ``"drawn"``, ``"policy"`` or ``"held"``.
        self.last_choice = ""
        self._last: FloatArray | None = None
        self.counts = {"drawn": 0, "fine": 0, "policy": 0, "held": 0}

    # The runner's Policy protocol, and what the CLI records of a policy.
    @property
    def step(self) -> StepSemantics:
        return self.policy.step

    @property
    def task_config(self) -> TaskConfig:
        return self.policy.task_config

    @property
    def path(self) -> Any:
        return self.policy.path

    @property
    def metadata(self) -> Any:
        return self.policy.metadata

    def describe(self) -> dict[str, Any]:
        """What a recording notes of the probe."""
        return {"spread_deg": math.degrees(self.spread), "fine_deg": math.degrees(self.fine),
                "margin_m": self.margin, "seed": self.seed}

    def reachable(self, q_from: npt.ArrayLike, q_to: npt.ArrayLike) -> bool:
        """Whether the safety filter takes the arm from command ``q_from`` to ``q_to`` (rad)
        without refusing a tick, every tick of the way keeping the probe's extra table
        margin."""
        goal = np.asarray(q_to, dtype=np.float64)
        if not self.safety.is_safe(goal):
            return False
        floor = self.safety.config.table_clearance + self.margin
        prev = np.asarray(q_from, dtype=np.float64)
        ticks = int(np.ceil(np.max(np.abs(goal - prev) / self.safety.step_limit)))
        for _ in range(ticks + 1):
            out = self.safety.filter(goal, prev)
            if out.flags.rejected or np.min(self.safety.collision.table_clearances(out.q)) < floor:
                return False
            prev = out.q
        return bool(np.allclose(prev, goal, rtol=0.0, atol=1e-9))

    def act(self, obs: npt.ArrayLike) -> FloatArray:
        """The next probe pose ``(n,)`` rad, from the observation's joints."""
        q, _, _ = self.task.split_observation(np.asarray(obs, dtype=np.float64))
        q = np.clip(q, self.safety.lower, self.safety.upper)
        # The runner ramps from its last command: this probe's last pose, unless the arm has
        # been elsewhere since (a new episode starts from home).
        last = self._last
        if last is not None and np.max(np.abs(last - q)) <= FOLLOW_TOLERANCE:
            q = last
            if self._rng.random() < FINE_SHARE:
                for _ in range(MAX_DRAWS):
                    c = np.clip(q + self._rng.uniform(-self.fine, self.fine, self.model.n_joints),
                                self.safety.lower, self.safety.upper)
                    if self.reachable(q, c):
                        return self._chose("fine", c)
        xy, yaw = sample_blocks(self.model, self._rng)
        target = target_pose_for_block(self.model, xy, yaw)
        base = np.clip(np.asarray(self.policy.act(self.task.observation(q, target)),
                                  dtype=np.float64), self.safety.lower, self.safety.upper)
        for _ in range(MAX_DRAWS):
            c = np.clip(base + self._rng.uniform(-self.spread, self.spread, self.model.n_joints),
                        self.safety.lower, self.safety.upper)
            if self.reachable(q, c):
                return self._chose("drawn", c)
        if self.reachable(q, base):
            return self._chose("policy", base)
        return self._chose("held", q)

    def _chose(self, how: str, c: FloatArray) -> FloatArray:
        self._last = c.copy()
        self.last_choice = how
        self.counts[how] += 1
        return c
