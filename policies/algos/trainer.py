"""The shared off-policy trainer: rollout, replay, updates, FK planning, logging, checkpoints.

One training round is ``T1`` batched environment steps (one episode per environment when no
episode ends early; with ``episode_rounds``, the one environment's episode, however short),
each followed by ``updates_per_step`` updates, then (FK-DRL) the planning episodes of
:class:`policies.algos.planning.FKPlanner`. Deterministic evaluation on a fixed seeded target
set runs every ``eval_every`` environment steps; the best actor is kept.

Budget to convergence: with ``until_success`` a run stops at the first evaluation whose success
rate reaches it (or at its budget, the cap, whichever comes first) and records where it got
there (:meth:`Trainer.reached_at`): ``summary.json`` says ``reached`` (``None`` when the
criterion was never met) and ``stopped`` (``"criterion"`` or ``"budget"``).

Run directory::

    config.json     the full TrainConfig, plus versions
    metrics.csv     one row per evaluation (and tb/, TensorBoard scalars, if installed)
    checkpoint.pt   networks, optimisers, counters, torch RNG (loads with weights_only=True)
    buffer.npz      the replay buffer (numpy, no pickle)
    state.json      numpy RNG states and counters for resuming
    actor.pt        the best actor's state dict (what fkdrl eval/export use)
    arrival.json    (``arrival`` runs) where the real arm's joints settle: the FK model,
                    the planner, the FK-gradient loss and the evaluation step through it
    summary.json    the last run's summary
"""

from __future__ import annotations

import csv
import json
import math
import platform
import sys
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.algos.buffer import ReplayBuffer
from policies.algos.config import TrainConfig, dumps
from policies.algos.planning import FKPlanner
from policies.algos.rules import SACRule
from policies.algos.run_dir import (
    actor_policy,
    load_rule_state,
    load_run_arrival,
    load_run_robot,
    load_weights,
    make_rule,
    read_config,
)
from policies.arrival import ArrivalModel
from policies.task import ReachTask

METRICS = ("time_s", "env_steps", "episodes", "updates", "model_steps", "train_success",
           "train_reward", "eval_success", "eval_reward", "eval_pos_p50_mm", "eval_rot_p50_deg",
           "critic_loss", "actor_loss", "fk_loss")


Progress = Callable[[dict[str, Any]], None]
"""What :meth:`Trainer.run` reports its progress to, instead of printing a line."""


class TrainError(RuntimeError):
    """Training cannot start or resume (bad run directory, mismatching configuration)."""


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    import gymnasium

    try:
        own = version("fkdrl-hil")
    except PackageNotFoundError:
        own = "unknown"
    return {"python": platform.python_version(), "torch": torch.__version__,
            "numpy": np.__version__, "gymnasium": gymnasium.__version__, "fkdrl-hil": own}


class _SingleAsBatch:
    """A single Gymnasium env seen as a batch of one with same-step autoreset."""

    def __init__(self, env: Any) -> None:
        self.env = env
        self.num_envs = 1

    def reset(self, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed)
        return obs[None, :], info

    def step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, r, term, trunc, info = self.env.step(actions[0])
        out = {k: np.array([v]) for k, v in info.items() if np.isscalar(v)}
        if term or trunc:
            out["final_obs"] = obs[None, :]
            out["_final_obs"] = np.array([True])
            obs, _ = self.env.reset()
        return (obs[None, :], np.array([r], dtype=np.float32), np.array([term]),
                np.array([trunc]), out)

    def close(self) -> None:
        self.env.close()


def make_env(cfg: TrainConfig, task: ReachTask, arrival: ArrivalModel | None = None) -> Any:
    if cfg.env == "fk":
        from policies.envs.fk_env import FKReachVecEnv

        return FKReachVecEnv(task.model, cfg.num_envs, task.config, seed=cfg.seed,
                             arrival=arrival, arrival_noise=cfg.arrival_noise)
    from policies.envs.pybullet_env import PyBulletReachEnv

    return _SingleAsBatch(PyBulletReachEnv(task.model, task.config, step=cfg.step))


class Trainer:
    """Holds one run's objects; :meth:`run` trains within a budget."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, model: Any) -> None:
        self.cfg = cfg
        self.dir = run_dir
        torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.task = ReachTask(model, cfg.task)
        self.arrival = load_run_arrival(run_dir, cfg, model)
        if self.arrival is not None and cfg.env != "fk":
            raise TrainError(f"{run_dir}: an arrival model is for the FK environment, not "
                             f"{cfg.env!r}")
        self.env = make_env(cfg, self.task, self.arrival)
        self.rule = make_rule(cfg, self.task)
        if self.arrival is not None and getattr(self.rule, "fk_loss", None) is not None:
            self.rule.fk_loss.arrival = self.arrival.torch_delta(model)
        self.buffer = ReplayBuffer(cfg.buffer_size, self.task.obs_dim, self.task.act_dim)
        self.real_buffer: ReplayBuffer | None = None
        """Fine-tuning: recorded transitions of the real arm, ``real_ratio`` of every batch."""
        self.real_ratio = 0.0
        self.planner = (FKPlanner(self.task, cfg.planner, self.arrival) if cfg.planning
                        else None)
        self.rng = np.random.default_rng(cfg.seed)
        self.env_steps = 0
        self.episodes = 0
        self.updates = 0
        self.elapsed = 0.0  # training seconds over all invocations
        self.best_success = -1.0
        self.best_score = -1.0
        self.last_eval: dict[str, Any] = {}
        self.reached: dict[str, Any] | None = None
        """Where the run first met its ``until_success`` criterion (:meth:`reached_at`)."""
        self._update_credit = 0.0
        self._recent_success: deque[float] = deque(maxlen=100)
        self._recent_reward: deque[float] = deque(maxlen=100)
        self._losses: dict[str, float] = {}
        from policies.evaluate import eval_episodes

        self._eval_set = eval_episodes(self.task, cfg.eval_episodes, seed=cfg.seed + 10_000)
        self._tb: Any = None
        self._tb_opened = False

    # -- pieces ------------------------------------------------------------------------------

    def _update(self) -> None:
        b = self.cfg.batch_size
        if self.real_buffer is None:
            batch = self.buffer.sample(b, self.rng)
        else:
            k = round(b * self.real_ratio) if self.buffer.size else b
            parts = [p.sample(m, self.rng) for p, m in ((self.real_buffer, k),
                                                        (self.buffer, b - k)) if m]
            batch = {key: torch.cat([p[key] for p in parts]) for key in parts[0]}
        losses = self.rule.update(batch)
        bad = sorted(k for k, v in losses.items() if not math.isfinite(v))
        if bad:
            # The step that made the loss NaN has already been taken: the networks are
            # spoilt, so nothing more is saved and the last checkpoint and actor.pt stay.
            raise TrainError(f"{self.dir}: {', '.join(bad)} not finite at update "
                             f"{self.updates + 1:,}; training stopped, the last checkpoint "
                             "and actor.pt (the best actor so far) kept; lower actor_lr or "
                             "critic_lr")
        self._losses.update(losses)
        self.updates += 1

    def evaluate(self) -> dict[str, Any]:
        from policies.evaluate import rollout_fk, summarize

        starts, _, goals = self._eval_set
        self.rule.actor.eval()
        rep = summarize(rollout_fk(self.task, actor_policy(self.rule.actor, self.task),
                                   starts, goals, self.arrival))
        self.rule.actor.train()
        return rep

    def _save(self) -> None:
        state: dict[str, Any] = {k: m.state_dict() for k, m in self.rule.modules().items()}
        if isinstance(self.rule, SACRule):
            state["extra"] = self.rule.extra_state()
        state["torch_rng"] = torch.get_rng_state()
        tmp = self.dir / "checkpoint.pt.tmp"
        torch.save(state, tmp)
        tmp.replace(self.dir / "checkpoint.pt")
        self.buffer.save(self.dir / "buffer.npz")
        meta = {"env_steps": self.env_steps, "episodes": self.episodes, "updates": self.updates,
                "elapsed": self.elapsed, "best_success": self.best_success,
                "best_score": self.best_score,
                "rule_updates": self.rule.updates, "rng": self.rng.bit_generator.state,
                "model_steps": self.planner.model_steps if self.planner else 0,
                "update_credit": self._update_credit, "reached": self.reached}
        (self.dir / "state.json").write_text(json.dumps(meta), encoding="utf-8")

    def _load(self) -> None:
        path = self.dir / "checkpoint.pt"
        state = load_weights(path)
        load_rule_state(self.rule, state, path)
        torch.set_rng_state(state["torch_rng"])
        self.buffer.load(self.dir / "buffer.npz")
        meta = json.loads((self.dir / "state.json").read_text(encoding="utf-8"))
        self.env_steps, self.episodes = meta["env_steps"], meta["episodes"]
        self.updates, self.elapsed = meta["updates"], meta["elapsed"]
        self.best_success = meta["best_success"]
        self.best_score = meta["best_score"]
        self.rule.updates = meta["rule_updates"]
        self.rng.bit_generator.state = meta["rng"]
        self._update_credit = meta["update_credit"]
        self.reached = meta.get("reached")  # absent in checkpoints of before the criterion
        if self.planner:
            self.planner.model_steps = meta["model_steps"]

    def _log_eval(self, rep: dict[str, Any]) -> None:
        row = {
            "time_s": round(self.elapsed, 2), "env_steps": self.env_steps,
            "episodes": self.episodes, "updates": self.updates,
            "model_steps": self.planner.model_steps if self.planner else 0,
            "train_success": np.mean(self._recent_success) if self._recent_success else "",
            "train_reward": np.mean(self._recent_reward) if self._recent_reward else "",
            "eval_success": rep["success_rate"], "eval_reward": rep["average_reward"],
            "eval_pos_p50_mm": rep["pos_error_mm"]["p50"],
            "eval_rot_p50_deg": rep["rot_error_deg"]["p50"],
            "critic_loss": self._losses.get("critic_loss", ""),
            "actor_loss": self._losses.get("actor_loss", ""),
            "fk_loss": self._losses.get("fk_loss", ""),
        }
        path = self.dir / "metrics.csv"
        new = not path.exists()
        with path.open("a", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=METRICS)
            if new:
                w.writeheader()
            w.writerow(row)
        if not self._tb_opened:
            # Opened at the first evaluation, not before: a run refused while loading (a bad
            # checkpoint) leaves no file behind. TensorBoard is optional (the train extra).
            self._tb_opened = True
            try:
                from torch.utils.tensorboard import SummaryWriter

                self._tb = SummaryWriter(str(self.dir / "tb"))
            except ImportError:
                pass
        if self._tb is not None:
            for k, v in row.items():
                if k != "env_steps" and isinstance(v, int | float | np.floating):
                    self._tb.add_scalar(k, float(v), self.env_steps)
            self._tb.flush()

    def reached_at(self, criterion: float) -> dict[str, Any]:
        """Where the run stands, as recorded when an evaluation first meets ``criterion``: the
        episodes, environment steps, gradient updates and model steps done, and the training
        seconds (all invocations; the ``time_s`` of that evaluation's metrics row)."""
        return {"criterion": criterion, "episodes": self.episodes,
                "env_steps": self.env_steps, "updates": self.updates,
                "model_steps": self.planner.model_steps if self.planner else 0,
                "time_s": round(self.elapsed, 2)}

    # -- the loop ----------------------------------------------------------------------------

    def run(self, steps: int | None, episodes: int | None, minutes: float | None,
            progress: bool | Progress = True, checkpoint: bool = True,
            updates: int | None = None, until_success: float | None = None) -> dict[str, Any]:
        """Train until the first budget runs out (``None``: no limit of that kind; ``updates``:
        gradient updates) or, with ``until_success`` (a fraction in (0, 1]), until an
        evaluation's success rate reaches it; evaluate at the end and (``checkpoint``) save a
        resumable checkpoint.

        ``progress``: ``True`` prints a progress line (with the time left) every
        ``log_seconds``; a callable is given ``{"fraction", "seconds_left", "text", "env_steps",
        "episode_reward", "train_success", "eval_success", "best_eval_success"}`` instead
        (``fraction`` of the budget done, ``None`` without one; successes in [0, 1])."""
        cfg = self.cfg
        if until_success is not None and not 0.0 < until_success <= 1.0:
            raise TrainError(f"until_success must be a fraction in (0, 1], got "
                             f"{until_success!r:.40}")
        if self.reached is not None and self.reached["criterion"] != until_success:
            # Resumed with another criterion (or none): where the old one was met says
            # nothing of the new one, which counts from the evaluations still to come.
            self.reached = None
        start = time.monotonic()
        t_last = start
        last_ckpt = start
        last_log = start
        start_steps, start_episodes, start_updates = self.env_steps, self.episodes, self.updates
        next_eval = (self.env_steps // cfg.eval_every + 1) * cfg.eval_every
        obs, _ = self.env.reset(seed=int(self.rng.integers(2**31)))
        N = cfg.num_envs
        ep_ret = np.zeros(N)
        per_step = cfg.env_updates_per_step()
        tty = progress is True and sys.stdout.isatty()

        def budget_spent() -> float | None:
            """The fraction of the first budget to run out that is spent."""
            parts = []
            if steps is not None:
                parts.append((self.env_steps - start_steps) / steps)
            if episodes is not None:
                parts.append((self.episodes - start_episodes) / episodes)
            if updates is not None:
                parts.append((self.updates - start_updates) / updates)
            if minutes is not None:
                parts.append((time.monotonic() - start) / (minutes * 60))
            return min(1.0, max(parts)) if parts else None

        def converged() -> bool:
            return until_success is not None and self.reached is not None

        def out_of_budget() -> bool:
            if converged():
                return True
            if steps is not None and self.env_steps - start_steps >= steps:
                return True
            if episodes is not None and self.episodes - start_episodes >= episodes:
                return True
            if updates is not None and self.updates - start_updates >= updates:
                return True
            return minutes is not None and time.monotonic() - start >= minutes * 60

        while not out_of_budget():
            for _ in range(cfg.task.max_steps):
                if self.env_steps < cfg.learning_starts:
                    action = self.rng.uniform(-1, 1, size=(N, self.task.act_dim))
                else:
                    action = self.rule.act(obs, explore=True, rng=self.rng)
                next_obs, r, term, trunc, info = self.env.step(action)
                real_next = np.array(next_obs, copy=True)
                done = np.asarray(term) | np.asarray(trunc)
                if done.any():
                    real_next[done] = info["final_obs"][done]
                self.buffer.add(obs, action, r, real_next, term, info.get("offset"))
                ep_ret += r
                for i in np.flatnonzero(done):
                    self._recent_reward.append(float(ep_ret[i]))
                    self._recent_success.append(float(term[i]))
                    ep_ret[i] = 0.0
                    self.episodes += 1
                obs = next_obs
                self.env_steps += N
                if self.buffer.size >= max(cfg.learning_starts, cfg.batch_size):
                    self._update_credit += per_step
                    while self._update_credit >= 1.0:
                        self._update()
                        self._update_credit -= 1.0
                if cfg.episode_rounds and done.any():
                    break  # Algorithm 1: the planning episodes follow every episode
            if self.planner is not None and self.buffer.size >= max(cfg.learning_starts,
                                                                     cfg.batch_size):
                self.planner.plan(self.buffer, lambda o: self.rule.act(o, False, self.rng),
                                  self._update, self.rng)

            now = time.monotonic()
            self.elapsed += now - t_last
            t_last = now
            if self.env_steps >= next_eval or out_of_budget():
                next_eval = (self.env_steps // cfg.eval_every + 1) * cfg.eval_every
                rep = self.evaluate()
                self.last_eval = rep
                self._log_eval(rep)
                if until_success is not None and self.reached is None and \
                        rep["success_rate"] >= until_success - 1e-12:
                    self.reached = self.reached_at(until_success)
                # Ties on success go to the more precise actor.
                score = rep["success_rate"] - 1e-4 * min(rep["pos_error_mm"]["p90"], 100.0)
                if score >= self.best_score:
                    self.best_score = score
                    self.best_success = rep["success_rate"]
                    torch.save(self.rule.actor.state_dict(), self.dir / "actor.pt")
            if progress and (now - last_log >= cfg.log_seconds or out_of_budget()):
                last_log = now
                tr = np.mean(self._recent_success) * 100 if self._recent_success else 0.0
                rw = np.mean(self._recent_reward) if self._recent_reward else 0.0
                ev = (f"eval {self.last_eval['success_rate'] * 100:5.1f}% (best "
                      f"{self.best_success * 100:5.1f}%)" if self.last_eval else "eval  pending")
                line = (f"[{self.elapsed / 60:6.1f} min] steps {self.env_steps:>9,} "
                        f"episodes {self.episodes:>7,} updates {self.updates:>8,} | "
                        f"explore: reward {rw:7.2f} success {tr:5.1f}% | {ev}")
                frac = budget_spent()
                left = ((now - start) * (1 - frac) / frac) if frac else None
                if callable(progress):
                    progress({"fraction": frac, "seconds_left": left, "text": line,
                              "env_steps": self.env_steps, "episode_reward": float(rw),
                              "train_success": float(tr) / 100,
                              "eval_success": (self.last_eval["success_rate"]
                                               if self.last_eval else None),
                              "best_eval_success": self.best_success})
                else:
                    if left is not None:
                        line += f" | {left / 60:5.1f} min left"
                    print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            if checkpoint and now - last_ckpt >= cfg.checkpoint_minutes * 60:
                self._save()
                last_ckpt = now
        if tty:
            print()
        if checkpoint:
            self._save()
        summary = {"run": str(self.dir), "algo": cfg.algo, "env_steps": self.env_steps,
                   "episodes": self.episodes, "updates": self.updates,
                   "model_steps": self.planner.model_steps if self.planner else 0,
                   "minutes": round(self.elapsed / 60, 2),
                   "best_eval_success": self.best_success, "last_eval": self.last_eval,
                   "until_success": until_success,
                   "reached": self.reached if until_success is not None else None,
                   "stopped": "criterion" if converged() else "budget"}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
        return summary


def train(cfg: TrainConfig, run_dir: Path, *, steps: int | None = None,
          episodes: int | None = None, minutes: float | None = None, resume: bool = False,
          progress: bool | Progress = True, until_success: float | None = None
          ) -> dict[str, Any]:
    """Train (or resume) the run in ``run_dir`` within the given budget, or (``until_success``)
    until an evaluation reaches that success rate; returns a summary."""
    run_dir = Path(run_dir)
    if resume:
        saved = read_config(run_dir)
        if saved.to_dict() != cfg.to_dict():
            changed = sorted(k for k, v in cfg.to_dict().items() if saved.to_dict().get(k) != v)
            raise TrainError(f"--resume: configuration differs from {run_dir}/config.json in "
                             f"{changed}; resume with the original arguments")
        if not (run_dir / "checkpoint.pt").is_file():
            raise TrainError(f"--resume: {run_dir} has no checkpoint.pt")
    run_dir.mkdir(parents=True, exist_ok=True)
    model = load_run_robot(run_dir, cfg)
    if not resume:
        data = cfg.to_dict()
        data["versions"] = versions()
        data["run_id"] = f"{run_dir.name}-{time.strftime('%Y%m%dT%H%M%S')}"
        (run_dir / "config.json").write_text(json.dumps(data, indent=2, sort_keys=True),
                                             encoding="utf-8")
    trainer = Trainer(cfg, run_dir, model)
    if resume:
        trainer._load()
    try:
        return trainer.run(steps, episodes, minutes, progress, until_success=until_success)
    finally:
        trainer.env.close()


__all__ = ["TrainError", "Trainer", "dumps", "train"]
