"""Run configuration of ``fkdrl train`` and its two presets.

``paper``: Table 3 of the paper. One environment, actor lr 1e-4, critic lr 5e-4, gamma 0.9,
buffer 10,000, tau 0.005, batch 32, ``T1 = 16``, ``T2 = 16``, ``P = 5``, one update per
environment step and one per planned transition.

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
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields, replace
from typing import Any

from policies.algos.names import ALGOS
from policies.algos.planning import PlanningConfig
from policies.envs.fk_env import MAX_ARRIVAL_NOISE
from policies.robot import RobotModel
from policies.task import StepSemantics, TaskConfig, TaskConfigError


class ConfigError(ValueError):
    """A run configuration is invalid; the message names the field."""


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


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "actor_lr": 1e-4, "critic_lr": 5e-4, "gamma": 0.9, "buffer_size": 10_000, "tau": 0.005,
        "batch_size": 32, "num_envs": 1, "updates_per_step": 1.0, "learning_starts": 256,
        "eval_every": 2_000,
        "planner": PlanningConfig(episodes=5, horizon=16, updates_per_transition=1.0),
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
    """Apply ``KEY=VALUE`` strings; nested keys as ``task.eps``, ``planner.episodes``."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if "." in key:
            group, sub = key.split(".", 1)
            if group not in ("task", "step", "planner"):
                raise ConfigError(f"--set {key}: unknown group {group!r} (task, step, planner)")
            obj = getattr(cfg, group)
            if sub not in {f.name for f in fields(obj)}:
                raise ConfigError(f"--set {key}: unknown field; {group} has "
                                  f"{sorted(f.name for f in fields(obj))}")
            try:
                new = replace(obj, **{sub: _convert(value, getattr(obj, sub), key)})
            except TaskConfigError as err:
                raise ConfigError(f"--set {key}: {err}") from err
            cfg = replace(cfg, **{group: new})
        else:
            if key not in {f.name for f in fields(cfg)} or key in ("task", "step", "planner"):
                raise ConfigError(f"--set {key}: unknown field; see config.json of a run")
            cfg = replace(cfg, **{key: _convert(value, getattr(cfg, key), key)})
    return cfg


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
    cfg = TrainConfig(robot=source, robot_sha256=robot.sha256, algo=algo, env=env, preset=preset,
                      seed=seed, planning=planning, update_matched=update_matched,
                      **(fkg_defaults(algo) if family == "fkg" else {}), **PRESETS[preset])
    if env == "pybullet":
        # One simulated robot; the environment is the slow part, so each step gets one update.
        cfg = replace(cfg, num_envs=1)
    cfg = apply_overrides(cfg, overrides or [])
    if cfg.num_envs < 1 or cfg.batch_size < 1 or cfg.buffer_size < cfg.batch_size:
        raise ConfigError("num_envs, batch_size must be >= 1 and buffer_size >= batch_size")
    if cfg.fk_weight > 0 and family != "fkg":
        raise ConfigError(f"fk_weight > 0 needs an fkg-* algorithm, not {algo!r}")
    if not 0.0 <= cfg.arrival_noise <= MAX_ARRIVAL_NOISE:
        raise ConfigError(f"--set arrival_noise={cfg.arrival_noise}: expected 0 to "
                          f"{MAX_ARRIVAL_NOISE} rad (the standard deviation of a joint's offset "
                          "per episode)")
    if cfg.arrival_noise > 0 and cfg.env != "fk":
        raise ConfigError("--set arrival_noise randomises the FK environment's arm; the "
                          "pybullet environment has its own (--env fk)")
    if cfg.heads < 1:
        raise ConfigError(f"--set heads={cfg.heads}: expected at least 1")
    if cfg.heads > 1 and (family != "fkg" or cfg.rule == "sac"):
        raise ConfigError(f"--set heads={cfg.heads}: several actor heads, chosen by the forward "
                          f"kinematics, need fkg-ddpg or fkg-td3, not {algo!r}")
    return cfg


def dumps(cfg: TrainConfig) -> str:
    return json.dumps(cfg.to_dict(), indent=2, sort_keys=True)
