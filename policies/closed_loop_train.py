"""A learnt closed-loop correction, trained by the FK gradient on randomised worn arms
(:mod:`policies.envs.closed_loop_env`), and the rollouts that compare it with the classical
one (:mod:`policies.closed_loop`).

Every episode starts from the reach policy's one-shot command (the FK-gradient actor, an
ONNX file). From the second step on, a correction moves the command from what the arm did.
The observation of step ``k`` is what the runner has: the measured joints ``q``, the last
command ``c``, the forward kinematics of ``q`` (robot file), the camera's tool pose where it
saw the tool (within the gate of :func:`policies.closed_loop.measured_poses`), and the goal.
The corrections compared (``MODES``):

``none``
    the actor's command for ``[q, FK(q), goal]`` every step (what the runner does without a
    correction);
``dls``
    ``c + s``, with ``s`` the damped-least-squares step on the measured tool error
    (:func:`policies.closed_loop.dls_steps`, the runner's ``--correction dls``);
``learnt``
    ``c + s + r``: a network ``r`` of the whole observation (``s`` among its inputs) on top of
    the same integrator, its last layer zero at the start, so it starts as ``dls``;
``actor-residual``
    ``actor([q, FK(q), goal]) + r``: a residual head on the FK-gradient actor, the same
    network and inputs, without the integrator.

Training unrolls ``steps`` steps of a batch of fresh arms and targets and descends the mean
true pose distance (the task's, position plus ``rot_weight`` times the angle) of the built
arm's tool after steps 1..``steps`` through the arrival model and the forward kinematics, as
FK-gradient training does through the FK model; the observations enter as data (the
gradient does not follow them). Training needs torch; a trained head is saved as a torch
file (not exported to ONNX: the runner does not load it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from policies.closed_loop import Correction, dls_steps, measured_poses
from policies.envs.closed_loop_env import FACTORS, Arms, ArmWorld, draw_arms
from policies.ik import pose_residual
from policies.kinematics import FloatArray
from policies.kinematics_torch import pose_distance_to_transform, pose_from_transform
from policies.onnx_policy import OnnxPolicy
from policies.robot import RobotModel
from policies.task import ReachTask

MODES = ("none", "dls", "learnt", "actor-residual")

Actor = Callable[[FloatArray], FloatArray]
"""Observations ``(B, n+12)`` -> joint commands ``(B, n)`` rad (``OnnxPolicy.act_batch``)."""


@dataclass(frozen=True)
class TrainConfig:
    """``iterations`` batches of ``batch`` episodes unrolled ``steps`` steps; the head's
    corrections bounded by ``max_residual`` rad per joint; Adam at ``lr``."""

    iterations: int = 300
    batch: int = 256
    steps: int = 6
    hidden: int = 128
    lr: float = 1e-3
    max_residual: float = 0.05
    factor: tuple[float, float] = FACTORS
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("iterations", "batch", "steps", "hidden"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not 0.0 < self.max_residual <= 0.5:
            raise ValueError(f"TrainConfig.max_residual must be in (0, 0.5] rad, got "
                             f"{self.max_residual!r}")


def feature_dim(n: int) -> int:
    return 3 * n + 6 + 6 + 1 + 6


def features(model: RobotModel, q: FloatArray, c: FloatArray, goal: FloatArray,
             pose: FloatArray, seen: npt.NDArray[np.bool_], step: FloatArray,
             rot_weight: float) -> FloatArray:
    """``(B, feature_dim(n))``: the observation as the head reads it, scaled to about one:
    the measured joints, the last command less them, the residuals from the forward
    kinematics of the readings and from the measured tool to the goal (x100, 1 = 1 cm),
    whether the camera's pose was followed, the DLS step (x30) and the goal."""
    from policies.kinematics import fk
    from policies.kinematics import pose_from_transform as pose_np

    p_fk = pose_np(fk(model, q))
    r_fk = np.clip(100.0 * pose_residual(goal, p_fk, rot_weight), -5.0, 5.0)
    r_m = np.clip(100.0 * pose_residual(goal, pose, rot_weight), -5.0, 5.0)
    return np.concatenate([q, 30.0 * (c - q), r_fk, r_m, seen[:, None].astype(np.float64),
                           30.0 * step, 5.0 * goal[:, :3], goal[:, 3:]], -1)


class ResidualHead(torch.nn.Module):
    """``features -> (B, n)`` rad, bounded by ``max_residual``; zero at initialisation."""

    def __init__(self, n: int, hidden: int, max_residual: float) -> None:
        super().__init__()
        self.max_residual = float(max_residual)
        self.net = torch.nn.Sequential(
            torch.nn.Linear(feature_dim(n), hidden), torch.nn.Tanh(),
            torch.nn.Linear(hidden, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, n))
        last = self.net[-1]
        assert isinstance(last, torch.nn.Linear)
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.max_residual * torch.tanh(self.net(x))
        return out


@dataclass
class Rollout:
    """Per episode ``(B,)``: true pose distance, position error (m) and success at the end;
    steps taken (an episode ends at the camera's first judged success, as the runner's
    ``--judge camera``); ``distances`` ``(steps, B)`` torch, the true distance after each
    step (for the loss)."""

    true_distance: FloatArray
    true_pos: FloatArray
    true_success: npt.NDArray[np.bool_]
    steps: npt.NDArray[np.int64]
    distances: torch.Tensor


def rollout(model: RobotModel, task: ReachTask, actor: Actor, arms: Arms, goal: FloatArray,
            q0: FloatArray, mode: str, rng: np.random.Generator, steps: int,
            head: ResidualHead | None = None, stop_on_success: bool = True,
            correction: Correction | None = None) -> Rollout:
    """``B`` episodes (one per row of ``arms``, ``goal`` ``(B, 6)``, true start ``q0``
    ``(B, n)``) of at most ``steps`` steps under ``mode`` (``MODES``)."""
    if mode not in MODES:
        raise ValueError(f"closed-loop mode {mode!r}: choose one of {list(MODES)}")
    if mode in ("learnt", "actor-residual") and head is None:
        raise ValueError(f"closed-loop mode {mode!r} needs a trained head")
    corr = correction or Correction()
    rw = task.config.rot_weight
    world = ArmWorld(model, arms)
    B = goal.shape[0]
    goal_t = torch.as_tensor(goal, dtype=torch.float64)
    q_true = torch.as_tensor(q0, dtype=torch.float64)
    T_prev = world.tool(q_true)
    q_meas = world.read(q_true, rng).detach().numpy()
    c = torch.as_tensor(actor(task.observation(q_meas, goal)), dtype=torch.float64)
    done = np.zeros(B, dtype=bool)
    taken = np.zeros(B, dtype=np.int64)
    dists = []
    lower = torch.as_tensor(model.lower, dtype=torch.float64)
    upper = torch.as_tensor(model.upper, dtype=torch.float64)
    for k in range(steps):
        q_new = world.settle(c, q_true)
        keep = torch.as_tensor(done)[:, None]
        q_true = torch.where(keep, q_true, q_new)
        T = world.tool(q_true)
        dists.append(pose_distance_to_transform(T, goal_t, rw))
        taken[~done] += 1
        q_meas = world.read(q_true, rng).detach().numpy()
        observed, seen = world.observe(T, T_prev, rng)
        T_prev = T
        if stop_on_success:
            judged = np.full(B, np.inf)
            judged[seen] = task.distance(observed[seen], goal[seen])
            done = done | task.success(judged)
        if k == steps - 1 or done.all():
            break
        pose, near = measured_poses(model, q_meas, observed, corr.camera_gate)
        if mode == "none":
            nxt = torch.as_tensor(actor(task.observation(q_meas, goal)), dtype=torch.float64)
        else:
            s = dls_steps(model, corr, q_meas, goal, pose, rw)
            if mode == "dls":
                nxt = c + torch.as_tensor(s)
            else:
                assert head is not None
                x = features(model, q_meas, c.detach().numpy(), goal, pose, near, s, rw)
                r = head(torch.as_tensor(x, dtype=torch.float32)).to(torch.float64)
                if mode == "learnt":
                    nxt = c + torch.as_tensor(s) + r
                else:
                    base = actor(task.observation(q_meas, goal))
                    nxt = torch.as_tensor(base, dtype=torch.float64) + r
        nxt = torch.minimum(torch.maximum(nxt, lower), upper)
        c = torch.where(torch.as_tensor(done)[:, None], c, nxt)
    T_end = world.tool(q_true).detach()
    pose_end = pose_from_transform(T_end).numpy()
    d_end = pose_distance_to_transform(T_end, goal_t, rw).numpy()
    pos = np.linalg.norm(pose_end[:, :3] - goal[:, :3], axis=-1)
    return Rollout(d_end, pos, task.success(d_end), taken, torch.stack(dists))


def shipped_actor(model: RobotModel, path: str | Path | None = None) -> Actor:
    """The FK-gradient actor of ``path`` (default: the shipped policy of ``model``)."""
    from policies.onnx_policy import shipped_policy_path

    pol = OnnxPolicy.load(path or shipped_policy_path(model.name), model)
    return pol.act_batch


def train_head(model: RobotModel, actor: Actor, mode: str, config: TrainConfig,
               log: Callable[[str], None] = print) -> tuple[ResidualHead, list[float]]:
    """A head for ``mode`` (``learnt`` or ``actor-residual``) trained as the module docstring
    says; and the loss per iteration (mean true distance, m-equivalent)."""
    if mode not in ("learnt", "actor-residual"):
        raise ValueError(f"only the learnt modes are trained, got {mode!r}")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng([config.seed, 23])
    task = ReachTask(model)
    head = ResidualHead(model.n_joints, config.hidden, config.max_residual)
    opt = torch.optim.Adam(head.parameters(), lr=config.lr)
    losses = []
    t0 = time.monotonic()
    for it in range(config.iterations):
        arms = draw_arms(model, rng, config.batch, config.factor)
        goal = task.sample_targets(rng, config.batch)
        q0 = task.sample_start(rng, config.batch)
        out = rollout(model, task, actor, arms, goal, q0, mode, rng, config.steps, head,
                      stop_on_success=False)
        loss = out.distances[1:].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if it % 25 == 0 or it == config.iterations - 1:
            log(f"{mode} iteration {it + 1}/{config.iterations}: true distance after steps "
                f"2-{config.steps} {1e3 * losses[-1]:.2f} mm-eq, after the last "
                f"{1e3 * float(out.distances[-1].detach().mean()):.2f} "
                f"({time.monotonic() - t0:.0f} s)")
    return head, losses


def save_head(path: str | Path, head: ResidualHead, model: RobotModel, mode: str,
              config: TrainConfig) -> None:
    p = Path(path)
    tmp = p.with_name(p.name + ".tmp")
    torch.save({"robot": model.name, "mode": mode, "config": asdict(config),
                "state": head.state_dict()}, tmp)
    tmp.replace(p)


def load_head(path: str | Path, model: RobotModel) -> tuple[ResidualHead, str]:
    data: dict[str, Any] = torch.load(path, weights_only=False)
    if data["robot"] != model.name:
        raise ValueError(f"{path}: head trained for robot {data['robot']!r}, not {model.name!r}")
    cfg = TrainConfig(**{**data["config"], "factor": tuple(data["config"]["factor"])})
    head = ResidualHead(model.n_joints, cfg.hidden, cfg.max_residual)
    head.load_state_dict(data["state"])
    return head, str(data["mode"])
