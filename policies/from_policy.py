"""A training run started from an exported policy, for fine-tuning a policy whose run is not
at hand (the shipped ones, or a file someone was given).

Fine-tuning continues a run: its actor, its critics and their optimisers. An ONNX policy holds
only the actor's deterministic part, so :func:`run_from_policy` rebuilds the rest:

* the **actor** from the graph's initializers (``actor.*``, the names the export gives them),
  its sizes read from their shapes and its head-selection weight chosen among the ones the
  algorithms use; the rebuilt actor must reproduce the file's actions on
  :data:`CHECK_SAMPLES` observations to the export's parity tolerance, or nothing is written.
  A SAC policy's log-standard-deviation head is not in the file: it starts afresh.
* the **critics**, new, warmed up in the planning model (the FK environment of the robot
  file): ``warmup_updates`` updates with the actor's learning rate at zero, so the critics
  learn the value of this actor's own behaviour while the actor stays exactly the file's.
  Then the actor's learning rate is set back and the run is saved like any other.

The new run's ``lineage.json`` names the policy file (its path, sha256 and run id) as its
parent; a fine-tuned child's lineage names this run, so the chain reaches the file.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from policies.robot import RobotModel

if TYPE_CHECKING:
    from policies.algos.trainer import Progress

CHECK_SAMPLES = 2_000
"""Observations on which the rebuilt actor must act as the file does."""
WARMUP_UPDATES = 2_000
"""Critic updates in the planning model before a run from a policy is fine-tuned (about a
minute of one core for arm4)."""
LINEAGE_FILE = "lineage.json"


class FromPolicyError(ValueError):
    """The policy cannot be turned into a run (the message says why)."""


def _initializers(path: Path) -> dict[str, np.ndarray]:
    import onnx
    from onnx import numpy_helper

    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as err:  # onnx raises several kinds for a damaged file
        raise FromPolicyError(f"{path}: not a readable ONNX file ({type(err).__name__})") from err
    return {i.name: numpy_helper.to_array(i) for i in proto.graph.initializer}


def actor_from_policy(path: str | Path, model: RobotModel) -> tuple[Any, dict[str, Any]]:
    """The torch actor of the exported policy ``path`` and the settings it implies
    (``{"algorithm", "hidden", "heads", "table_reg", "task", "step", "run_id",
    "parity_max_abs_diff"}``); raises :class:`FromPolicyError`."""
    import torch

    from policies.algos.config import ALGOS, fkg_defaults
    from policies.algos.networks import Actor, GaussianActor, PolicyGraph
    from policies.export import PARITY_TOL, ExportError, parity, parity_observations
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError
    from policies.task import ReachTask

    path = Path(path)
    try:
        policy = OnnxPolicy.load(path, model)
    except PolicyLoadError as err:
        raise FromPolicyError(str(err)) from err
    meta = policy.metadata
    if meta.algorithm not in ALGOS:
        raise FromPolicyError(f"{path}: fkdrl.algorithm {meta.algorithm!r} is none of "
                              f"{list(ALGOS)}")
    weights = {k.removeprefix("actor."): v for k, v in _initializers(path).items()
               if k.startswith("actor.")}
    sac = meta.algorithm.endswith("sac")
    task = ReachTask(model, meta.task)
    if sac:
        layers = sorted(k for k in weights if k.startswith("trunk.0.") and k.endswith(".weight"))
        heads = 1
    else:
        multi = any(k.startswith("nets.") for k in weights)
        heads = len({k.split(".")[1] for k in weights if k.startswith("nets.")}) if multi else 1
        prefix = "nets.0." if multi else "net."
        layers = sorted((k for k in weights if k.startswith(prefix) and k.endswith(".weight")),
                        key=lambda k: int(k.split(".")[-2]))[:-1]
    if not layers:
        raise FromPolicyError(f"{path}: the graph holds no actor weights fkdrl can read "
                              "(exported by another version?)")
    hidden = tuple(int(weights[k].shape[0]) for k in layers)
    obs = parity_observations(task, CHECK_SAMPLES, seed=1)
    got = policy.act_batch(obs)
    weight_choices = [0.0] if sac or heads == 1 else sorted(
        {fkg_defaults(meta.algorithm)["table_reg"], 0.0, 1.0})
    last: Exception | None = None
    for table_reg in weight_choices:
        actor = (GaussianActor(task, hidden) if sac
                 else Actor(task, hidden, heads, table_reg))
        state = actor.state_dict()
        missing = [k for k in state if k not in weights and "log_std" not in k
                   and not k.startswith(("features.", "score.", "q_", "tie_break"))]
        if missing:
            raise FromPolicyError(f"{path}: the graph lacks actor weights {missing[:3]}")
        with torch.no_grad():
            for k, v in state.items():
                if k in weights and "log_std" not in k:
                    if tuple(v.shape) != tuple(weights[k].shape):
                        raise FromPolicyError(f"{path}: actor weight {k} has shape "
                                              f"{tuple(weights[k].shape)}, expected "
                                              f"{tuple(v.shape)}")
                    v.copy_(torch.from_numpy(np.array(weights[k])))
        actor.eval()
        graph = PolicyGraph(actor, task).eval()
        with torch.no_grad():
            ref = graph(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
        try:
            diff, _ = parity(graph, obs, ref, got)
        except ExportError as err:
            last = err
            continue
        return actor, {"algorithm": meta.algorithm, "hidden": hidden, "heads": heads,
                       "table_reg": table_reg, "task": meta.task, "step": meta.step,
                       "run_id": meta.run_id, "parity_max_abs_diff": diff}
    raise FromPolicyError(f"{path}: the actor rebuilt from its weights does not act as the "
                          f"file does ({last}; tolerance {PARITY_TOL:g} rad)")


def run_from_policy(path: str | Path, model: RobotModel, out: str | Path, *,
                    warmup_updates: int = WARMUP_UPDATES, seed: int = 0,
                    progress: bool | Progress = False) -> dict[str, Any]:
    """Write a run directory ``out`` whose actor is the policy ``path``'s and whose critics
    are warmed up in the planning model (module docstring); returns its summary. ``out``
    must not hold a run; it is written whole or not at all (written into ``OUT.partial``,
    :func:`policies.finetune.writing_run`)."""
    from policies.finetune import FinetuneError, writing_run

    path, out = Path(path), Path(out)
    if not 1 <= warmup_updates <= 10**6:
        raise FromPolicyError(f"warm-up updates must be 1 to 1,000,000, got {warmup_updates}")
    actor, found = actor_from_policy(path, model)
    try:
        with writing_run(out, "a run made from a policy") as work:
            return _write_run(path, model, out, work, actor, found, warmup_updates, seed,
                              progress)
    except FinetuneError as err:
        raise FromPolicyError(str(err)) from err


def _write_run(path: Path, model: RobotModel, out: Path, work: Path, actor: Any,
               found: dict[str, Any], warmup_updates: int, seed: int,
               progress: bool | Progress) -> dict[str, Any]:
    """:func:`run_from_policy`'s run, written into ``work`` (renamed to ``out`` when done:
    its run id is ``out``'s)."""
    import torch

    from policies.algos.config import build_config
    from policies.algos.trainer import Trainer, versions

    cfg = build_config(robot=model, algo=found["algorithm"], preset="fast", seed=seed)
    cfg = replace(cfg, hidden=found["hidden"], heads=found["heads"],
                  table_reg=found["table_reg"], task=found["task"], step=found["step"],
                  env="fk", eval_every=10**9)
    data = cfg.to_dict()
    data["versions"] = versions()
    data["run_id"] = f"{out.name}-{time.strftime('%Y%m%dT%H%M%S')}"
    (work / "config.json").write_text(json.dumps(data, indent=2, sort_keys=True),
                                      encoding="utf-8")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    lineage = {"parent": {"policy": str(path), "sha256": digest, "run_id": found["run_id"],
                          "algorithm": found["algorithm"]},
               "from_policy": {"warmup_updates": warmup_updates,
                               "table_reg": found["table_reg"],
                               "parity_max_abs_diff": found["parity_max_abs_diff"]},
               "algorithm": cfg.algo}
    (work / LINEAGE_FILE).write_text(json.dumps(lineage, indent=2), encoding="utf-8")
    trainer = Trainer(cfg, work, model)
    try:
        rule = trainer.rule
        strict = not found["algorithm"].endswith("sac")  # SAC: the std head starts afresh
        rule.actor.load_state_dict(actor.state_dict(), strict=strict)
        rule.actor_target.load_state_dict(actor.state_dict(), strict=strict)
        lr = [g["lr"] for g in rule.actor_opt.param_groups]
        for g in rule.actor_opt.param_groups:
            g["lr"] = 0.0
        # Warm-up: the planning model's transitions, the actor's own behaviour explored.
        trainer.cfg = replace(cfg, learning_starts=min(cfg.learning_starts, 1_024))
        summary = trainer.run(None, None, None, progress, checkpoint=False,
                              updates=warmup_updates)
        for g, v in zip(rule.actor_opt.param_groups, lr, strict=True):
            g["lr"] = v
        trainer.cfg = cfg
        with torch.no_grad():
            moved = max(float((a - b).abs().max()) for a, b in
                        zip(rule.actor.parameters(), actor.parameters(), strict=True))
        if moved != 0.0:
            raise FromPolicyError(f"the actor moved by {moved:g} during the critics' warm-up")
        torch.save(rule.actor.state_dict(), work / "actor.pt")
        trainer._save()
    finally:
        trainer.env.close()
    summary["run"] = str(out)
    summary["lineage"] = lineage
    (work / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary
