"""The shared off-policy trainer: rollout, replay, updates, FK planning, logging, checkpoints.

One training round is ``T1`` batched environment steps (one episode per environment when no
episode ends early; with ``episode_rounds``, the one environment's episode, however short),
each followed by ``updates_per_step`` updates, then (FK-DRL) the planning episodes of
:class:`policies.algos.planning.FKPlanner`. Deterministic evaluation on a fixed seeded target
set runs every ``eval_every`` environment steps; the best actor is kept.

Budget to convergence: with ``until_success`` a run stops at the first evaluation whose success
rate reaches it (or at its budget, the cap, whichever comes first) and records where it got
there (:meth:`Trainer.reached_at`): ``summary.json`` says ``reached`` (``None`` when the
criterion was never met) and ``stopped`` (``"criterion"``, ``"budget"`` or, asked to stop,
``"interrupted"``).

Resuming. A checkpoint (every ``checkpoint_minutes`` of training, at the end of every
invocation, and when :meth:`Trainer.run` is asked to stop) holds everything the rest of the run
depends on: the networks, target networks and optimisers, the replay buffer, the torch, numpy,
Python and environment generators, the episodes in progress, the counters, the update credits,
the evaluation history (the rows of ``metrics.csv`` so far, the last evaluation, where the
criterion was met), the best actor so far and its score. A run resumed from it
(:func:`train` with ``resume``) is the run that was not interrupted: the same updates, the same
weights and the same evaluation figures (the wall-clock aside). What was written after the
checkpoint is taken back when resuming: ``metrics.csv`` is cut to the checkpoint's rows and
``actor.pt`` put back to the checkpoint's best actor. An evaluation that only the end of a
budget asked for (not due by ``eval_every``) is written to ``metrics.csv`` and may improve
``actor.pt``, but the checkpoint is saved before it, so that it changes nothing a resumed run
does. (The PyBullet environment keeps its simulation to itself: a resumed PyBullet run starts
new episodes, and is not the uninterrupted run.)

A checkpoint is two files that must belong together, ``checkpoint.pt`` and ``buffer.npz``,
each carrying the checkpoint's generation. Both are written in full under ``.tmp`` names
first and then renamed, the buffer before the checkpoint; a process killed between the two
renames leaves ``checkpoint.pt.tmp`` whole, and the next load finishes the rename. A killed
save never leaves half a file under a checkpoint's name.

Run directory::

    config.json     the full TrainConfig, plus versions
    metrics.csv     one row per evaluation (and tb/, TensorBoard scalars, if installed)
    checkpoint.pt   networks, optimisers, torch RNG and the trainer's state (counters, numpy,
                    Python and environment RNG, episodes in progress, evaluation history, the
                    best actor; loads with weights_only=True)
    buffer.npz      the replay buffer, its filled part (numpy, no pickle)
    state.json      the trainer's state as readable JSON (a copy; resuming reads checkpoint.pt)
    actor.pt        the best actor's state dict (what fkdrl eval/export use)
    arrival.json    (``arrival`` runs) where the real arm's joints settle: the FK model,
                    the planner, the FK-gradient loss and the evaluation step through it
    summary.json    the last run's summary
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import platform
import random
import sys
import time
import zipfile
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
    RunDirError,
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


class CheckpointError(TrainError):
    """A run's checkpoint cannot be resumed from (missing, damaged, files that do not belong
    together); the message names the file."""


CHECKPOINT_FORMAT = 2
"""Checkpoints that hold the trainer's whole state (format 1, of earlier fkdrl versions: the
counters and the numpy generator in ``state.json``; it resumes with new episodes)."""


def _write_atomic(path: Path, data: bytes) -> None:
    """``data`` into ``path`` by a synced temporary file and a rename: never half a file."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)


def _generation_of(state: Any) -> int | None:
    """The generation of a loaded checkpoint (``None``: none recorded)."""
    try:
        return int(json.loads(state["trainer"])["generation"])
    except (KeyError, TypeError, ValueError):
        return None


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
        self._obs: np.ndarray | None = None
        """The observations the next round starts from (``None``: reset the environments)."""
        self._ep_ret = np.zeros(cfg.num_envs)
        """The reward so far of each environment's episode in progress."""
        self._metrics_rows = 0
        """Rows of ``metrics.csv`` written by this run (a resumed run cuts the file to them)."""
        self._generation = 0
        """The last checkpoint's generation (``checkpoint.pt`` and ``buffer.npz`` carry it)."""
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

    # -- checkpoints ---------------------------------------------------------------------

    def _trainer_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The trainer's part of a checkpoint: JSON values and numpy arrays."""
        arrays: dict[str, np.ndarray] = {"ep_ret": np.asarray(self._ep_ret, dtype=np.float64)}
        env_state: dict[str, Any] | None = None
        if self._obs is not None:
            arrays["obs"] = np.asarray(self._obs)
            if hasattr(self.env, "state_dict"):
                env_state = {}
                for k, v in self.env.state_dict().items():
                    if isinstance(v, np.ndarray):
                        arrays[f"env.{k}"] = v
                    else:
                        env_state[k] = v
        py_version, py_state, py_gauss = random.getstate()
        meta = {"format": CHECKPOINT_FORMAT, "generation": self._generation,
                "env_steps": self.env_steps, "episodes": self.episodes, "updates": self.updates,
                "elapsed": self.elapsed, "best_success": self.best_success,
                "best_score": self.best_score,
                "rule_updates": self.rule.updates, "rng": self.rng.bit_generator.state,
                "python_rng": [py_version, list(py_state), py_gauss],
                "model_steps": self.planner.model_steps if self.planner else 0,
                "planner_update_credit": self.planner._update_credit if self.planner else 0.0,
                "update_credit": self._update_credit, "reached": self.reached,
                "last_eval": self.last_eval, "metrics_rows": self._metrics_rows,
                "recent_success": list(self._recent_success),
                "recent_reward": list(self._recent_reward), "losses": self._losses,
                "env": env_state}
        return meta, arrays

    def _save(self) -> None:
        """Write a checkpoint (module docstring, "Resuming"): ``buffer.npz`` and
        ``checkpoint.pt`` in full under ``.tmp`` names, synced, then renamed, the buffer
        first; ``state.json`` last, a readable copy."""
        self._generation += 1
        meta, arrays = self._trainer_state()
        state: dict[str, Any] = {k: m.state_dict() for k, m in self.rule.modules().items()}
        if isinstance(self.rule, SACRule):
            state["extra"] = self.rule.extra_state()
        state["torch_rng"] = torch.get_rng_state()
        state["trainer"] = json.dumps(meta)
        state["arrays"] = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}
        best = self.dir / "actor.pt"
        # The best actor as the file holds it (whoever wrote it), put back when resuming.
        state["best_actor"] = (torch.frombuffer(bytearray(best.read_bytes()), dtype=torch.uint8)
                               if best.is_file() else None)
        buf_tmp, ckpt_tmp = self.dir / "buffer.npz.tmp", self.dir / "checkpoint.pt.tmp"
        with buf_tmp.open("wb") as fh:
            self.buffer.save(fh, generation=self._generation)
            fh.flush()
            os.fsync(fh.fileno())
        with ckpt_tmp.open("wb") as fh:
            torch.save(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        buf_tmp.replace(self.dir / "buffer.npz")
        ckpt_tmp.replace(self.dir / "checkpoint.pt")
        _write_atomic(self.dir / "state.json", json.dumps(meta, indent=1).encode())

    def _recover_checkpoint(self) -> None:
        """Make ``checkpoint.pt`` and ``buffer.npz`` one checkpoint again after a save that
        was killed: between its two renames (the checkpoint's rename is finished) or before
        them (the stray ``.tmp`` files are dropped). A pair of generations no save could
        leave is refused."""
        ckpt, buf = self.dir / "checkpoint.pt", self.dir / "buffer.npz"
        ckpt_tmp, buf_tmp = self.dir / "checkpoint.pt.tmp", self.dir / "buffer.npz.tmp"
        if buf.is_file() and ckpt_tmp.is_file():
            try:
                have = _generation_of(load_weights(ckpt))
            except RunDirError:
                have = None  # missing or damaged: the pending one replaces it if it fits
            try:
                buf_gen = ReplayBuffer.generation(buf)
            except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
                raise CheckpointError(f"{buf}: not a readable replay buffer ({type(err).__name__})"
                                 ) from err
            if buf_gen is not None and buf_gen != have:
                try:
                    pending = _generation_of(load_weights(ckpt_tmp))
                except RunDirError:
                    pending = None  # half written: it is not the one the buffer belongs to
                if pending == buf_gen:
                    ckpt_tmp.replace(ckpt)  # the save's last rename
        for tmp in (ckpt_tmp, buf_tmp):
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()

    def _load(self) -> None:
        """Resume from the last checkpoint (module docstring, "Resuming");
        :class:`CheckpointError` naming the file when it cannot be."""
        try:
            self._load_checkpoint()
        except CheckpointError:
            raise
        except (RunDirError, TrainError, KeyError, TypeError, ValueError, OSError) as err:
            raise CheckpointError(f"{self.dir}: cannot resume from its checkpoint ("
                                  f"{type(err).__name__}: {str(err)[:200]})") from err

    def _load_checkpoint(self) -> None:
        self._recover_checkpoint()
        path = self.dir / "checkpoint.pt"
        state = load_weights(path)
        load_rule_state(self.rule, state, path)
        torch.set_rng_state(state["torch_rng"])
        if "trainer" not in state:  # a checkpoint of an earlier fkdrl: counters in state.json
            self._load_counters(json.loads((self.dir / "state.json").read_text(
                encoding="utf-8")))
            self.buffer.load(self.dir / "buffer.npz")
            return
        try:
            meta = json.loads(state["trainer"])
            arrays = {k: v.numpy() for k, v in state["arrays"].items()}
        except (TypeError, ValueError, AttributeError) as err:
            raise CheckpointError(f"{path}: the trainer's state cannot be read ({err})") from err
        buf = self.dir / "buffer.npz"
        try:
            buf_gen = ReplayBuffer.generation(buf)
            if buf_gen == meta["generation"]:
                self.buffer.load(buf)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
            raise CheckpointError(f"{buf}: not a readable replay buffer ({type(err).__name__}: "
                             f"{str(err)[:120]})") from err
        if buf_gen != meta["generation"]:
            raise CheckpointError(f"{buf} is of checkpoint {buf_gen}, {path} of checkpoint "
                             f"{meta['generation']}: they do not belong together")
        self._load_counters(meta)
        self._generation = meta["generation"]
        version, py_state, gauss = meta["python_rng"]
        random.setstate((version, tuple(py_state), gauss))
        if self.planner is not None:
            self.planner._update_credit = meta["planner_update_credit"]
        self.last_eval = meta["last_eval"]
        self._recent_success.extend(meta["recent_success"])
        self._recent_reward.extend(meta["recent_reward"])
        self._losses = dict(meta["losses"])
        self._ep_ret = arrays["ep_ret"].copy()
        self._obs = None
        if "obs" in arrays and meta["env"] is not None and hasattr(self.env, "load_state_dict"):
            env_state = dict(meta["env"])
            env_state.update({k.removeprefix("env."): v for k, v in arrays.items()
                              if k.startswith("env.")})
            try:
                self.env.load_state_dict(env_state)
            except (KeyError, ValueError) as err:
                raise CheckpointError(f"{path}: the environments' state does not fit ({err})"
                                 ) from err
            self._obs = arrays["obs"].copy()
        else:  # PyBullet: the simulation is not saved; new episodes start
            self._ep_ret[:] = 0.0
        self._metrics_rows = meta["metrics_rows"]
        self._cut_metrics(self._metrics_rows)
        self._put_back_best_actor(state.get("best_actor"))

    def _load_counters(self, meta: dict[str, Any]) -> None:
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

    def _cut_metrics(self, rows: int) -> None:
        """``metrics.csv`` back to its first ``rows`` rows (those written before the
        checkpoint); fewer than that is a damaged run."""
        path = self.dir / "metrics.csv"
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True) \
            if path.is_file() else []
        have = max(len(lines) - 1, 0)
        if have < rows:
            raise CheckpointError(f"{path}: {have} rows, the checkpoint was saved after {rows}")
        if have > rows and rows == 0:
            path.unlink()
        elif have > rows:
            _write_atomic(path, "".join(lines[:rows + 1]).encode())

    def _put_back_best_actor(self, saved: torch.Tensor | None) -> None:
        path = self.dir / "actor.pt"
        if saved is None:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # an actor of an evaluation after the checkpoint
            return
        data = saved.numpy().tobytes()
        if not path.is_file() or path.read_bytes() != data:
            _write_atomic(path, data)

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
        self._metrics_rows += 1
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
            updates: int | None = None, until_success: float | None = None,
            whole_run: bool = False, stop: Callable[[], bool] | None = None) -> dict[str, Any]:
        """Train until the first budget runs out (``None``: no limit of that kind; ``updates``:
        gradient updates) or, with ``until_success`` (a fraction in (0, 1]), until an
        evaluation's success rate reaches it; evaluate at the end and (``checkpoint``) save a
        resumable checkpoint.

        The budgets count this call, or with ``whole_run`` the whole run (steps, episodes and
        updates from its start, minutes of training over all invocations), so that a resumed
        run stops where the uninterrupted one would. ``stop``, asked after every round: when
        it says so, the run saves a checkpoint and returns (``stopped: "interrupted"``, no
        evaluation added), as if the process had been killed after that round.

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
        start_steps, start_episodes, start_updates = ((0, 0, 0) if whole_run else
                                                      (self.env_steps, self.episodes,
                                                       self.updates))
        start_elapsed = 0.0 if whole_run else self.elapsed
        next_eval = (self.env_steps // cfg.eval_every + 1) * cfg.eval_every
        N = cfg.num_envs
        if self._obs is None:  # a new run (or one whose environments were not saved)
            obs, _ = self.env.reset(seed=int(self.rng.integers(2**31)))
            self._ep_ret = np.zeros(N)
        else:  # the episodes in progress go on
            obs = self._obs
        ep_ret = self._ep_ret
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
                parts.append(trained_s() / (minutes * 60))
            return min(1.0, max(parts)) if parts else None

        def trained_s() -> float:
            return (self.elapsed - start_elapsed + time.monotonic() - t_last
                    if whole_run else time.monotonic() - start)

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
            return minutes is not None and trained_s() >= minutes * 60

        dirty = True  # trained since the last checkpoint
        interrupted = False
        while not out_of_budget() and not interrupted:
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

            self._obs, self._ep_ret = obs, ep_ret
            dirty = True
            now = time.monotonic()
            self.elapsed += now - t_last
            t_last = now
            interrupted = stop is not None and stop()
            scheduled = self.env_steps >= next_eval
            last = not interrupted and out_of_budget()
            if checkpoint and last and not scheduled:
                # The state as the evaluation schedule has it: the evaluation only the end of
                # the budget asks for is one an uninterrupted run would not make.
                self._save()
                dirty = False
                last_ckpt = now
            if scheduled or last:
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
                    data = io.BytesIO()
                    torch.save(self.rule.actor.state_dict(), data)
                    _write_atomic(self.dir / "actor.pt", data.getvalue())
            if progress and (now - last_log >= cfg.log_seconds or out_of_budget()
                             or interrupted):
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
            if checkpoint and dirty and now - last_ckpt >= cfg.checkpoint_minutes * 60:
                self._save()
                dirty = False
                last_ckpt = now
        if tty:
            print()
        if checkpoint and dirty:
            self._save()
        stopped = ("criterion" if converged() else "interrupted" if interrupted else "budget")
        summary = {"run": str(self.dir), "algo": cfg.algo, "env_steps": self.env_steps,
                   "episodes": self.episodes, "updates": self.updates,
                   "model_steps": self.planner.model_steps if self.planner else 0,
                   "minutes": round(self.elapsed / 60, 2),
                   "best_eval_success": self.best_success, "last_eval": self.last_eval,
                   "until_success": until_success,
                   "reached": self.reached if until_success is not None else None,
                   "stopped": stopped}
        (self.dir / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
        return summary


def train(cfg: TrainConfig, run_dir: Path, *, steps: int | None = None,
          episodes: int | None = None, minutes: float | None = None, resume: bool = False,
          progress: bool | Progress = True, until_success: float | None = None,
          whole_run: bool = False, stop: Callable[[], bool] | None = None) -> dict[str, Any]:
    """Train (or resume from its last checkpoint) the run in ``run_dir`` within the given
    budget, or (``until_success``) until an evaluation reaches that success rate; returns a
    summary. ``whole_run``: the budget is the whole run's, not this call's; ``stop``: asked
    after every round, a checkpoint and an early return when it says so
    (:meth:`Trainer.run`)."""
    run_dir = Path(run_dir)
    if resume:
        saved = read_config(run_dir)
        if saved.to_dict() != cfg.to_dict():
            changed = sorted(k for k, v in cfg.to_dict().items() if saved.to_dict().get(k) != v)
            raise TrainError(f"--resume: configuration differs from {run_dir}/config.json in "
                             f"{changed}; resume with the original arguments")
        if not any((run_dir / n).is_file() for n in ("checkpoint.pt", "checkpoint.pt.tmp")):
            # (.tmp: the first save, killed between its renames; the load finishes it)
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
        return trainer.run(steps, episodes, minutes, progress, until_success=until_success,
                           whole_run=whole_run, stop=stop)
    finally:
        trainer.env.close()


__all__ = ["CheckpointError", "TrainError", "Trainer", "dumps", "train"]
