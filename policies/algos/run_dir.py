"""A training run's directory, read back: its configuration and id, the robot it was trained
for, and its networks (the best actor, and the whole update rule from the last checkpoint).

A run directory written by :func:`policies.algos.trainer.train` holds::

    config.json      the TrainConfig, the run id and the package versions
    actor.pt         the best actor so far (state dict), written at each improving evaluation
    checkpoint.pt    every module and optimiser of the update rule, for resuming
    state.json       counters, the numpy RNG state
    buffer.npz       the replay buffer
    metrics.csv      one line per evaluation (and tb/ for TensorBoard, when installed)

Evaluation, export, training and fine-tuning all open runs through this module; every
failure is a :class:`RunDirError` naming the directory and the file. Weights are loaded with
``torch.load(weights_only=True)``: a file that needs arbitrary unpickling is refused.
"""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.algos.config import ConfigError, TrainConfig
from policies.algos.networks import Actor, GaussianActor
from policies.algos.rules import RULES
from policies.arrival import ArrivalModel
from policies.jsonfile import read_json
from policies.kinematics import FloatArray
from policies.robot import RobotModel, RobotModelError, load_robot
from policies.task import ReachTask


class RunDirError(ValueError):
    """A run directory cannot be read: missing or damaged file, changed robot, refused weights."""


def _config_data(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "config.json"
    if not path.is_file():
        raise RunDirError(f"{run_dir} is not a run directory (no config.json)")
    try:
        data = read_json(path)
    except (OSError, ValueError) as err:  # JSONFileError: damaged, nested, too large, ...
        raise RunDirError(f"{path}: not a readable run configuration ({err})") from err
    if not isinstance(data, dict):
        raise RunDirError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def read_config(run_dir: Path) -> TrainConfig:
    """The run's :class:`TrainConfig` (``config.json`` without its versions and run id)."""
    data = _config_data(Path(run_dir))
    data.pop("versions", None)
    data.pop("run_id", None)
    try:
        return TrainConfig.from_dict(data)
    except (ConfigError, TypeError, KeyError) as err:
        raise RunDirError(f"{run_dir}/config.json: {err}") from err


def run_id(run_dir: Path) -> str:
    """The id recorded when the run was created (directory name plus a timestamp)."""
    return str(_config_data(Path(run_dir)).get("run_id", Path(run_dir).name))


def load_run_robot(run_dir: Path, cfg: TrainConfig) -> RobotModel:
    """The robot the run was trained for, checked unchanged since (by the file's sha256)."""
    try:
        model = load_robot(cfg.robot)
    except RobotModelError as err:
        raise RunDirError(f"{run_dir}: cannot load robot {cfg.robot!r}: {err}") from err
    if model.sha256 != cfg.robot_sha256:
        raise RunDirError(f"{run_dir}: robot file {cfg.robot!r} changed since training "
                          f"(sha256 {model.sha256[:12]}... != {cfg.robot_sha256[:12]}...)")
    return model


def load_run_arrival(run_dir: Path, cfg: TrainConfig, model: RobotModel
                     ) -> ArrivalModel | None:
    """The run's arrival model (``arrival.json``) when its configuration plans with one."""
    if not cfg.arrival:
        return None
    from policies.arrival import ArrivalError, load_arrival

    path = Path(run_dir) / "arrival.json"
    if not path.is_file():
        raise RunDirError(f"{run_dir}: the run plans with an arrival model, and arrival.json "
                          "is missing")
    try:
        return load_arrival(path, model)
    except ArrivalError as err:
        raise RunDirError(str(err)) from err


def load_weights(path: Path) -> Any:
    """``torch.load(path, weights_only=True)``; a file that is not plain weights is refused."""
    if not path.is_file():
        raise RunDirError(f"{path} is missing")
    try:
        with warnings.catch_warnings():  # torch warns about the pickle protocol of odd files
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path, weights_only=True)
    except pickle.UnpicklingError:
        # Garbage and a pickle that would run code look alike to the weights-only unpickler.
        # Its message carries a hint on turning the protection off: never pass it on.
        raise RunDirError(f"{path}: not a weights-only file, refused") from None
    except Exception as err:
        # Foreign bytes: torch's unpickler raises anything (an IndexError for a text file, a
        # KeyError, a zip error, ...); each is a file that holds no weights.
        raise RunDirError(f"{path}: cannot read weights ({type(err).__name__})") from err


def make_rule(cfg: TrainConfig, task: ReachTask) -> Any:
    """A fresh update rule (actor, critics, targets, optimisers) for ``cfg``."""
    cls = RULES[cfg.rule]
    return cls(task, hidden=cfg.hidden, actor_lr=cfg.actor_lr, critic_lr=cfg.critic_lr,
               gamma=cfg.gamma, tau=cfg.tau, explore_noise=cfg.explore_noise,
               fk_weight=cfg.fk_weight, policy_delay=cfg.policy_delay,
               target_noise=cfg.target_noise, target_noise_clip=cfg.target_noise_clip,
               init_alpha=cfg.init_alpha, joint_reg=cfg.joint_reg, table_reg=cfg.table_reg,
               heads=cfg.heads, arrival_noise=cfg.arrival_noise)


def load_rule_state(rule: Any, state: dict[str, Any], where: Path) -> None:
    """Load a checkpoint's modules (and SAC's temperature) into ``rule``."""
    try:
        for k, m in rule.modules().items():
            m.load_state_dict(state[k])
        if hasattr(rule, "load_extra_state"):
            rule.load_extra_state(state["extra"])
    except (KeyError, RuntimeError, ValueError, TypeError, AttributeError) as err:
        # a state of other keys or shapes, or no dict of tensors at all (a list, a number)
        raise RunDirError(f"{where}: does not fit a {type(rule).__name__} of this run's "
                          f"configuration ({str(err)[:200]})") from err


def load_rule(run_dir: Path, cfg: TrainConfig, task: ReachTask) -> Any:
    """The update rule of the last checkpoint: actor, critics, targets and optimisers."""
    rule = make_rule(cfg, task)
    path = Path(run_dir) / "checkpoint.pt"
    load_rule_state(rule, load_weights(path), path)
    return rule


def load_actor(run_dir: Path, cfg: TrainConfig, task: ReachTask) -> torch.nn.Module:
    """The run's best actor (``actor.pt``), in eval mode."""
    path = Path(run_dir) / "actor.pt"
    if not path.is_file():
        raise RunDirError(f"{run_dir} has no actor.pt (no evaluation finished yet?)")
    actor: torch.nn.Module = (GaussianActor(task, cfg.hidden) if cfg.rule == "sac"
                              else Actor(task, cfg.hidden, cfg.heads, cfg.table_reg))
    try:
        actor.load_state_dict(load_weights(path))
    except (RuntimeError, KeyError, TypeError, AttributeError, ValueError) as err:
        raise RunDirError(f"{path}: does not fit this run's actor ({str(err)[:200]})") from err
    actor.eval()
    return actor


def actor_policy(actor: torch.nn.Module, task: ReachTask) -> Callable[[FloatArray], FloatArray]:
    """Batched ``obs (B, n+12) -> joint targets (B, n) rad`` from a torch actor."""

    def policy(obs: FloatArray) -> FloatArray:
        with torch.no_grad():
            a = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
        return task.joints_from_action(a)

    return policy


def load_policy(run_dir: Path) -> tuple[TrainConfig, ReachTask, Callable[[FloatArray], FloatArray]]:
    """``(config, task, policy_fn)`` of a run's best actor (``actor.pt``)."""
    cfg = read_config(run_dir)
    task = ReachTask(load_run_robot(run_dir, cfg), cfg.task)
    return cfg, task, actor_policy(load_actor(run_dir, cfg, task), task)
