"""Run configuration of ``fkdrl train`` and its two presets.

``paper``: Table 3 of the paper and the schedule of its Algorithm 1 (section 2.3). One
environment, actor lr 1e-4, critic lr 5e-4, gamma 0.9, buffer 10,000, tau 0.005, batch 32,
``T1 = 16``, ``T2 = 16``, ``P = 5``; one update per environment step from the first batch on
(``learning_starts = 32``: "begins to update ... after each interaction"), and one per planned
transition; a training round is one episode (``episode_rounds``), so the ``P`` planning
episodes follow every episode, also one that succeeds before ``T1`` steps, and they run one
after another (``planner.sequential``), each from its own unfinished transition.
What the paper leaves open, and the value chosen, is listed in docs/results.md ("The paper's
protocol").

``fast``: designed for a small CPU. 32 FK environments stepped as one numpy batch, batch 256,
learning rates 1e-3, a 200,000-transition buffer, one update per batched environment step
(so 32 environment samples per update: environment steps are cheap, updates are not), and the
``P = 32`` planning episodes stepped together with one update per batched model step. One torch
thread: at these network sizes a second thread buys little and the machine is shared.

The ``fkg-*`` algorithms add the FK-gradient actor term with ``fk_weight`` (default 1) and
the table clearance term ``table_reg`` (default 1), and plan only when ``--planning`` is
given; ``fk-*`` plan; the plain ones do neither. ``heads`` (fkg-ddpg and fkg-td3: default 3)
trains that many actors in one, and acts with the one whose joints reach the goal best in the
forward kinematics (:class:`~policies.algos.networks.Actor`). ``arrival_noise`` (rad) randomises
the FK environment's arm: each episode's joints settle short of every command by an offset
drawn per joint, so the policy learns to correct from what it measures
(:class:`~policies.envs.fk_env.FKReachVecEnv`).

Every field is checked when a configuration is built (:data:`TRAIN_BOUNDS`,
:data:`PLANNER_BOUNDS`, and the checks between fields in :meth:`TrainConfig.__post_init__`), so a
preset, a ``--set`` or a ``config.json`` read back cannot start a run that numpy or torch would
stop half-way (``eval_episodes=0``, ``actor_lr=nan``) or that trains something else than it
says (``gamma=5``, ``num_envs=1000000``). :func:`check_budget` holds the batch of environments
to the run's budget.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any

from policies.algos.names import ALGOS
from policies.algos.planning import PlanningConfig
from policies.envs.fk_env import MAX_ARRIVAL_NOISE
from policies.robot import RobotModel
from policies.task import StepSemantics, TaskConfig, TaskConfigError


class ConfigError(ValueError):
    """A run configuration is invalid; the message names the field."""


def _shown(value: Any) -> str:
    """``repr(value)``, at most 40 characters (a refused value from ``--set`` may be a
    5,000-digit number, whose repr Python may even refuse to make)."""
    try:
        text = repr(value)
    except ValueError:
        return f"<an {type(value).__name__} too long to show>"
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class Range:
    """The accepted values of one numeric field: ``lo`` (exclusive when ``lo_open``) to ``hi``
    (inclusive), ``integer`` for counts; ``why`` says what the field is, for the message."""

    lo: float
    hi: float
    why: str = ""
    lo_open: bool = False
    integer: bool = False

    def text(self) -> str:
        def num(v: float) -> str:
            return f"{int(v):,}" if self.integer else f"{v:g}"

        return f"{'(' if self.lo_open else '['}{num(self.lo)}, {num(self.hi)}]"

    def check(self, name: str, v: Any) -> None:
        """Raise :class:`ConfigError` naming ``name`` unless ``v`` is a finite number in range."""
        what = f" ({self.why})" if self.why else ""
        kind = "an integer" if self.integer else "a number"
        if isinstance(v, bool) or not isinstance(v, int | float) or (
                self.integer and not isinstance(v, int)):
            raise ConfigError(f"{name} must be {kind} in {self.text()}{what}, got {v!r:.40}")
        ok = (self.lo < v if self.lo_open else self.lo <= v) and v <= self.hi
        if not (math.isfinite(v) and ok):
            raise ConfigError(f"{name} must be in {self.text()}{what}, got {_shown(v)}")


MAX_NUM_ENVS = 4_096
"""Environments stepped as one batch: the fast preset uses 32; every one of them takes
``task.max_steps`` steps a round, so a million would turn any budget into millions of steps
and gigabytes of observations."""
MAX_BUFFER = 5_000_000
"""Replay capacity: about 1 GB of float32 transitions for the 7-DOF arm (allocated at start)."""
MAX_HIDDEN = 4_096
"""Units of one hidden layer (the presets use 256)."""

TRAIN_BOUNDS: Mapping[str, Range] = {
    "seed": Range(0, 2**32 - 1, "what numpy's and torch's generators take", integer=True),
    "actor_lr": Range(0.0, 1.0, "Adam's learning rate", lo_open=True),
    "critic_lr": Range(0.0, 1.0, "Adam's learning rate", lo_open=True),
    "gamma": Range(0.0, 1.0, "the discount per step", lo_open=True),
    "tau": Range(0.0, 1.0, "the target networks' step toward the networks", lo_open=True),
    "buffer_size": Range(1, MAX_BUFFER, "replay transitions", integer=True),
    "batch_size": Range(1, 65_536, "transitions per update", integer=True),
    "num_envs": Range(1, MAX_NUM_ENVS, "environments stepped as one batch", integer=True),
    "updates_per_step": Range(0.0, 1_000.0, "updates per batched environment step"),
    "learning_starts": Range(0, MAX_BUFFER, "transitions before the first update",
                             integer=True),
    "explore_noise": Range(0.0, 1.0, "std of the action noise on actions in [-1, 1]"),
    "policy_delay": Range(1, 1_000, "critic updates per actor update", integer=True),
    "target_noise": Range(0.0, 1.0, "std of the target smoothing noise"),
    "target_noise_clip": Range(0.0, 1.0, "bound of the target smoothing noise"),
    "init_alpha": Range(0.0, 100.0, "SAC's initial temperature", lo_open=True),
    "fk_weight": Range(0.0, 1e6, "weight of the FK-gradient actor term"),
    "joint_reg": Range(0.0, 1e6, "weight of the joint-range term"),
    "table_reg": Range(0.0, 1e6, "weight of the table clearance term"),
    "threads": Range(1, 1_024, "torch threads", integer=True),
    "eval_every": Range(1, 10**12, "environment steps between evaluations", integer=True),
    "eval_episodes": Range(1, 100_000, "episodes of each evaluation", integer=True),
    "checkpoint_minutes": Range(0.0, 7 * 24 * 60.0, "minutes between checkpoints",
                                lo_open=True),
    "log_seconds": Range(0.0, 86_400.0, "seconds between progress lines"),
}
"""The range of every numeric field of :class:`TrainConfig` but ``heads`` and
``arrival_noise`` (checked with their own messages)."""

PLANNER_BOUNDS: Mapping[str, Range] = {
    "episodes": Range(1, MAX_NUM_ENVS, "P, planning episodes per round", integer=True),
    "horizon": Range(1, 1_000, "T2, model steps per planning episode", integer=True),
    "ou_theta": Range(0.0, 1.0, "the OU noise's pull toward 0 per step"),
    "ou_sigma": Range(0.0, 1.0, "the OU noise's std per step"),
    "updates_per_transition": Range(0.0, 1_000.0, "updates per planned transition"),
}
MAX_HEADS = 16


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (written to ``config.json``)."""

    robot: str
    robot_sha256: str
    algo: str
    env: str = "fk"
    preset: str = "paper"
    seed: int = 0
    task: TaskConfig = field(default_factory=TaskConfig)
    step: StepSemantics = field(default_factory=StepSemantics)
    planner: PlanningConfig = field(default_factory=PlanningConfig)
    planning: bool = False
    update_matched: bool = False
    episode_rounds: bool = False
    """A training round (``T1`` steps, then the planning episodes) ends with the episode, as
    in Algorithm 1; otherwise a round is always ``T1`` batched steps (one environment)."""
    hidden: tuple[int, ...] = (256, 256)
    actor_lr: float = 1e-4
    critic_lr: float = 5e-4
    gamma: float = 0.9
    tau: float = 0.005
    buffer_size: int = 10_000
    batch_size: int = 32
    num_envs: int = 1
    updates_per_step: float = 1.0
    learning_starts: int = 256
    explore_noise: float = 0.1
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    init_alpha: float = 0.1
    fk_weight: float = 0.0
    arrival: bool = False
    joint_reg: float = 0.0
    table_reg: float = 0.0
    heads: int = 1
    arrival_noise: float = 0.0
    threads: int = 1
    eval_every: int = 2_000
    eval_episodes: int = 200
    checkpoint_minutes: float = 2.0
    log_seconds: float = 10.0

    def __post_init__(self) -> None:
        for name, bound in TRAIN_BOUNDS.items():
            bound.check(name, getattr(self, name))
        for name, bound in PLANNER_BOUNDS.items():
            bound.check(f"planner.{name}", getattr(self.planner, name))
        hidden = self.hidden
        if not (isinstance(hidden, tuple) and 1 <= len(hidden) <= 8 and all(
                isinstance(h, int) and not isinstance(h, bool) and 1 <= h <= MAX_HIDDEN
                for h in hidden)):
            raise ConfigError(f"hidden must be 1 to 8 layer widths in [1, {MAX_HIDDEN:,}], "
                              f"got {hidden!r:.60}")
        if isinstance(self.heads, bool) or not isinstance(self.heads, int) or \
                not 1 <= self.heads <= MAX_HEADS:
            raise ConfigError(f"heads={self.heads!r}: expected at least 1 and at most "
                              f"{MAX_HEADS} actor heads")
        if not (isinstance(self.arrival_noise, int | float)
                and 0.0 <= self.arrival_noise <= MAX_ARRIVAL_NOISE):
            raise ConfigError(f"arrival_noise={self.arrival_noise!r}: expected 0 to "
                              f"{MAX_ARRIVAL_NOISE} rad (the standard deviation of a joint's "
                              "offset per episode)")
        if self.batch_size > self.buffer_size:
            raise ConfigError(f"batch_size must be <= buffer_size ({self.buffer_size:,}), got "
                              f"{self.batch_size:,}")
        if self.learning_starts > self.buffer_size:
            # Updates start once the buffer holds learning_starts transitions: a buffer
            # smaller than that never would.
            raise ConfigError(f"learning_starts must be <= buffer_size ({self.buffer_size:,}), "
                              f"got {self.learning_starts:,}")
        for name, flag in (("episode_rounds", self.episode_rounds),
                           ("planner.sequential", self.planner.sequential)):
            if not isinstance(flag, bool):
                raise ConfigError(f"{name} must be true or false, got {flag!r:.40}")
        if self.env == "pybullet" and self.num_envs != 1:
            raise ConfigError(f"num_envs must be 1 in the pybullet env (one simulated robot), "
                              f"got {self.num_envs:,}")
        if self.episode_rounds and self.num_envs != 1:
            # With a batch of environments the episodes end at different steps: a round
            # cannot end with "the" episode.
            raise ConfigError(f"episode_rounds needs num_envs = 1, got {self.num_envs:,}")

    @property
    def rule(self) -> str:
        """The update rule: ``ddpg``, ``td3`` or ``sac``."""
        return self.algo.split("-")[-1]

    def env_updates_per_step(self) -> float:
        """Updates per batched environment step, including the update-matched extra."""
        if not self.update_matched:
            return self.updates_per_step
        planned = self.planner.episodes * self.planner.horizon * self.planner.updates_per_transition
        return self.updates_per_step + planned / self.task.max_steps

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        d = dict(data)
        try:
            d["task"] = TaskConfig.from_dict(d.get("task", {}))
            d["step"] = StepSemantics.from_dict(d.get("step", {}))
            d["planner"] = PlanningConfig(**d.get("planner", {}))
            d["hidden"] = tuple(d.get("hidden", (256, 256)))
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(d) - known)
            if unknown:
                raise ConfigError(f"config: unknown field(s) {unknown}")
            return cls(**d)
        except (TaskConfigError, TypeError) as err:
            raise ConfigError(f"config: {err}") from err


PAPER_EVAL_EVERY = 8_000
"""Environment steps between the paper preset's evaluations: 500 full-length episodes (0.4 % of
the paper's 120,000), so the episode at which a run first meets its criterion is known to that
much, and a run to the cap evaluates 240 times. An evaluation (200 episodes of the FK model in
one batch) took 0.02-0.04 s on arm4 beside about 50 s for the 8,000 updates before it, and the
metrics of a whole run stay a few tens of kB (docs/results.md, "The paper's protocol")."""

PRESETS: dict[str, dict[str, Any]] = {
    # Table 3 and Algorithm 1; docs/results.md, "The paper's protocol", gives each value's
    # source (the paper, or why it was chosen where the paper says nothing).
    "paper": {
        "actor_lr": 1e-4, "critic_lr": 5e-4, "gamma": 0.9, "buffer_size": 10_000, "tau": 0.005,
        "batch_size": 32, "num_envs": 1, "updates_per_step": 1.0, "learning_starts": 32,
        "episode_rounds": True, "eval_every": PAPER_EVAL_EVERY,
        "planner": PlanningConfig(episodes=5, horizon=16, updates_per_transition=1.0,
                                  sequential=True),
    },
    "fast": {
        "actor_lr": 1e-3, "critic_lr": 1e-3, "gamma": 0.9, "buffer_size": 200_000, "tau": 0.005,
        "batch_size": 256, "num_envs": 32, "updates_per_step": 1.0, "learning_starts": 4_096,
        "eval_every": 20_000,
        "planner": PlanningConfig(episodes=32, horizon=16, updates_per_transition=1.0 / 32),
    },
}


def _convert(value: str, current: Any, key: str) -> Any:
    try:
        if isinstance(current, bool):
            if value.lower() in ("1", "true", "yes", "on"):
                return True
            if value.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(value)
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple):
            return tuple(int(v) for v in value.split(","))
        return value
    except ValueError as err:
        raise ConfigError(f"--set {key}={value}: expected {type(current).__name__}") from err


def apply_overrides(cfg: TrainConfig, overrides: list[str]) -> TrainConfig:
    """Apply ``KEY=VALUE`` strings; nested keys as ``task.eps``, ``planner.episodes``.

    The values are set together and then checked (:meth:`TrainConfig.__post_init__`), so
    ``--set buffer_size=100 --set batch_size=50`` is judged as a whole, not through a
    configuration that holds only the first."""
    top: dict[str, Any] = {}
    groups: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {_shown(item)}")
        key, value = item.split("=", 1)
        key = key.strip()
        if "." in key:
            group, sub = key.split(".", 1)
            if group not in ("task", "step", "planner"):
                raise ConfigError(f"--set {key}: unknown group {group!r} (task, step, planner)")
            obj = groups.get(group, getattr(cfg, group))
            if sub not in {f.name for f in fields(obj)}:
                raise ConfigError(f"--set {key}: unknown field; {group} has "
                                  f"{sorted(f.name for f in fields(obj))}")
            try:
                groups[group] = replace(obj, **{sub: _convert(value, getattr(obj, sub), key)})
            except TaskConfigError as err:
                raise ConfigError(f"--set {key}: {err}") from err
        else:
            if key not in {f.name for f in fields(cfg)} or key in ("task", "step", "planner"):
                raise ConfigError(f"--set {key}: unknown field; see config.json of a run")
            top[key] = _convert(value, getattr(cfg, key), key)
    if not top and not groups:
        return cfg
    try:
        return replace(cfg, **top, **groups)
    except ConfigError as err:
        raise ConfigError(f"--set {err}") from err


def check_budget(cfg: TrainConfig, *, steps: int | None = None, episodes: int | None = None
                 ) -> str | None:
    """Refuse (:class:`ConfigError`) a batch of environments the budget cannot hold: every
    batched step advances all ``num_envs`` environments, and the first round of
    ``task.max_steps`` steps ends at least ``num_envs`` episodes. Returns a note when one round
    (``num_envs`` x ``task.max_steps`` steps, the unit the trainer stops at) is more than the
    step budget, which the run then overshoots to a whole round; ``None`` otherwise."""
    if steps is not None and cfg.num_envs > steps:
        raise ConfigError(f"num_envs ({cfg.num_envs:,}) must be <= the step budget "
                          f"({steps:,}): every batched step advances every environment")
    if episodes is not None and cfg.num_envs > episodes:
        raise ConfigError(f"num_envs ({cfg.num_envs:,}) must be <= the episode budget "
                          f"({episodes:,}): the first round ends an episode in every "
                          "environment")
    one_round = cfg.num_envs * cfg.task.max_steps
    if steps is not None and one_round > steps:
        return (f"a run trains whole rounds of num_envs x task.max_steps = {cfg.num_envs:,} x "
                f"{cfg.task.max_steps} = {one_round:,} environment steps, more than the "
                f"budget of {steps:,}")
    return None


def fkg_defaults(algo: str) -> dict[str, Any]:
    """What an ``fkg-*`` algorithm sets beyond its preset: the FK-gradient term, the table
    clearance term, and, for the deterministic actors, three heads. With one head and no
    table term, arm7's FK-gradient TD3 reached 95 % test success on 2 of 5 seeds at 81,920
    environment steps; with these, on 5 of 5 (docs/results.md, "Robustness over seeds")."""
    return {"fk_weight": 1.0, "table_reg": 1.0, "heads": 1 if algo.endswith("sac") else 3}


def build_config(*, robot: RobotModel, algo: str, env: str = "fk", preset: str = "paper",
                 seed: int = 0, overrides: list[str] | None = None, planning: bool | None = None,
                 update_matched: bool = False) -> TrainConfig:
    """The configuration of a new run: preset, algorithm defaults, then ``overrides``."""
    if algo not in ALGOS:
        raise ConfigError(f"unknown algorithm {algo!r}; choose one of {list(ALGOS)}")
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    if env not in ("fk", "pybullet"):
        raise ConfigError(f"unknown env {env!r}; choose 'fk' or 'pybullet'")
    family = algo.split("-")[0] if "-" in algo else "plain"
    if planning is None:
        planning = family == "fk"
    if update_matched and (family != "plain" or planning):
        raise ConfigError("--update-matched is the baseline for a plain algorithm without planning")
    source = robot.source.removeprefix("builtin:")
    settings = {**PRESETS[preset], **(fkg_defaults(algo) if family == "fkg" else {})}
    if env == "pybullet":
        # One simulated robot; the environment is the slow part, so each step gets one update.
        settings["num_envs"] = 1
    cfg = TrainConfig(robot=source, robot_sha256=robot.sha256, algo=algo, env=env,
                      preset=preset, seed=seed, planning=planning, update_matched=update_matched,
                      **settings)
    cfg = apply_overrides(cfg, overrides or [])
    if cfg.fk_weight > 0 and family != "fkg":
        raise ConfigError(f"fk_weight > 0 needs an fkg-* algorithm, not {algo!r}")
    if cfg.arrival_noise > 0 and cfg.env != "fk":
        raise ConfigError("--set arrival_noise randomises the FK environment's arm; the "
                          "pybullet environment has its own (--env fk)")
    if cfg.heads > 1 and (family != "fkg" or cfg.rule == "sac"):
        raise ConfigError(f"--set heads={cfg.heads}: several actor heads, chosen by the forward "
                          f"kinematics, need fkg-ddpg or fkg-td3, not {algo!r}")
    return cfg


def dumps(cfg: TrainConfig) -> str:
    return json.dumps(cfg.to_dict(), indent=2, sort_keys=True)
