"""Export a run's deterministic policy to one self-describing ONNX file.

The graph is :class:`policies.algos.networks.PolicyGraph`: observation features, the actor's
deterministic action (the SAC mean), clipping and scaling to the joint limits, so that its
input is the raw observation ``[q, p_e, p_g]`` and its output joint targets in radians. The
metadata keys are documented in :mod:`policies.onnx_policy`. A parity check compares
onnxruntime with the torch graph on random observations and refuses to write a file whose
maximum absolute difference exceeds ``PARITY_TOL`` radians.
"""

from __future__ import annotations

import io
import os
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from policies.kinematics import FloatArray
from policies.onnx_policy import INPUT_NAME, OUTPUT_NAME, OnnxPolicy, PolicyMetadata
from policies.residual import RESIDUAL_FILE, Residual, ResidualError
from policies.robot import RobotModel
from policies.task import ReachTask

PARITY_TOL = 1e-5
OPSET = 17


class ExportError(RuntimeError):
    """Export failed (no such run, parity check failed...)."""


def parity_observations(task: ReachTask, count: int, seed: int = 0) -> FloatArray:
    """Random observations covering the policy's input range: joints uniform within their
    limits, their FK pose, and goals half from the target rule, half from random joints."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(task.lower, task.upper, size=(count, task.n))
    half = count // 2
    goals = np.concatenate([
        task.sample_targets(rng, half) if task.config.targets == "blocks" else
        task.tool_pose(rng.uniform(task.lower, task.upper, size=(half, task.n))),
        task.tool_pose(rng.uniform(task.lower, task.upper, size=(count - half, task.n))),
    ])
    return task.observation(q, goals)


def onnx_bytes(graph: torch.nn.Module, obs_dim: int) -> bytes:
    """Serialise ``graph`` with a dynamic batch axis (TorchScript-based exporter)."""
    buf = io.BytesIO()
    dummy = torch.zeros(1, obs_dim, dtype=torch.float32)
    # The dynamo exporter needs onnxscript, which the train extra does not install; the
    # TorchScript exporter warns that it is deprecated but handles these graphs.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        # An actor with several heads carries the forward kinematics, whose loops run over
        # the (fixed) number of links: the tracer's "might not generalize" does not apply.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(graph, (dummy,), buf,  # type: ignore[arg-type]  # BytesIO works
                          input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME],
                          dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
                          opset_version=OPSET, dynamo=False)
    return buf.getvalue()


def tool_point_metadata(model: RobotModel) -> dict[str, Any]:
    """``fkdrl.tool_point``: the robot's tool point and its height at a target."""
    return {"name": model.tool_point.name, "offset_m": list(model.tool_point.offset),
            "table_height_m": model.table_height, "tip_height_m": model.target.tip_height}


MAX_PARITY_SAMPLES = 1_000_000
"""The most observations a parity check may take (a million: about 0.2 GB for arm7)."""


def check_out(out: Path) -> None:
    """Refuse an ``out`` an export must not write: not an ``.onnx`` name, or an existing file
    that is not an fkdrl policy (a run's checkpoint, a recording, anything else): an export
    replaces only an earlier export."""
    out = Path(out)
    if out.suffix != ".onnx":
        raise ExportError(f"--out {out}: an export writes one ONNX graph; name a file ending in "
                          f".onnx (got {out.suffix or 'no suffix'!r})")
    if out.is_dir():
        raise ExportError(f"--out {out} is a folder; name the .onnx file to write")
    if out.exists():
        import onnx

        try:
            props = {p.key: p.value for p in onnx.load(str(out), load_external_data=False)
                     .metadata_props}
        except Exception:  # any unreadable file is "not a policy"
            props = {}
        if "fkdrl.format" not in props:
            raise ExportError(f"--out {out} exists and is not an fkdrl policy: an export "
                              "replaces only an earlier export; move it away or name another "
                              "file")


def export_policy(actor: torch.nn.Module, task: ReachTask, out: Path, *, algorithm: str,
                  run_id: str, env: str, step: Any, versions: dict[str, str],
                  parity_samples: int = 10_000,
                  lineage: dict[str, Any] | None = None,
                  stage: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Write ``out`` (checked by :func:`check_out`; nothing is left behind if it fails or is
    interrupted) and return ``{"bytes", "parity_max_abs_diff", "parity_samples",
    "parity_head_ties"}`` (:func:`parity`);
    ``stage(name)`` is told each step as it starts (``graph``, ``parity``)."""
    import onnx

    from policies.algos.networks import PolicyGraph

    check_out(out)
    if not 1 <= parity_samples <= MAX_PARITY_SAMPLES:
        raise ExportError(f"parity samples must be 1 to {MAX_PARITY_SAMPLES:,}, "
                          f"got {parity_samples:,}")
    if stage is not None:
        stage("graph")
    graph = PolicyGraph(actor, task).eval()
    model_proto = onnx.load_from_string(onnx_bytes(graph, task.obs_dim))
    meta = PolicyMetadata(
        robot=task.model.name, robot_sha256=task.model.sha256, joint_names=task.model.joint_names,
        obs_layout=tuple(task.observation_names()), obs_dim=task.obs_dim, act_dim=task.act_dim,
        action_lower=tuple(float(v) for v in task.lower),
        action_upper=tuple(float(v) for v in task.upper), task=task.config, env=env, step=step,
        algorithm=algorithm, run_id=run_id,
        versions={**versions, "onnx": onnx.__version__}, lineage=lineage,
        tool_point=tool_point_metadata(task.model),
    )
    for k, v in meta.to_props().items():
        entry = model_proto.metadata_props.add()
        entry.key, entry.value = k, v
    model_proto.doc_string = (f"fkdrl reach policy for {task.model.name}: obs [q, p_e, p_g] "
                              f"({task.obs_dim} floats, rad/m) -> joint targets ({task.act_dim}, rad)")
    onnx.checker.check_model(model_proto)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # A name of its own beside OUT (never OUT.tmp, which may be someone's file).
    fd, tmp_name = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    tmp = Path(tmp_name)
    try:  # whatever ends it (an error, Ctrl-C), no half-written file stays behind
        onnx.save(model_proto, str(tmp))
        # Parity: the file as the robot will load it, against the torch graph.
        if stage is not None:
            stage("parity")
        obs = parity_observations(task, parity_samples)
        with torch.no_grad():
            ref = graph(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
        got = OnnxPolicy.load(tmp, task.model).act_batch(obs)
        diff, ties = parity(graph, obs, ref, got)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"bytes": out.stat().st_size, "parity_max_abs_diff": diff,
            "parity_samples": parity_samples, "parity_head_ties": ties}


HEAD_TIE_TOL = 1e-6
"""m: how close two heads of a several-headed actor must score for the exported graph to
choose either (:func:`parity`). Their scores are sums of float32 terms of up to a metre, whose
rounding (a few 1e-8) torch and onnxruntime order differently."""


def parity(graph: torch.nn.Module, obs: FloatArray, ref: FloatArray, got: FloatArray
           ) -> tuple[float, int]:
    """Check the ONNX actions ``got`` against the torch graph's ``ref`` on ``obs``; return
    ``(max |got - ref| over the observations where the two chose the same head, how many
    chose another head equally good)``, or raise :class:`ExportError`.

    An actor with several heads chooses the head whose joints reach the goal best (an
    argmin): where two heads score within :data:`HEAD_TIE_TOL` of each other, onnxruntime may
    choose the other one, and its action is that head's, to the tolerance. Anything else is a
    parity failure."""
    from policies.residual_torch import ResidualActor

    err = np.max(np.abs(got - ref), axis=-1)
    off = np.flatnonzero(~(err < PARITY_TOL))
    ties = 0
    outer = getattr(graph, "actor", None)
    # A residual head adds its correction to the head the actor chose: the heads' actions
    # are compared with the head added.
    actor = outer.actor if isinstance(outer, ResidualActor) else outer
    if off.size and getattr(actor, "heads", 1) > 1:
        from policies.algos.networks import Actor

        assert isinstance(actor, Actor)
        o = torch.as_tensor(obs[off], dtype=torch.float32)
        with torch.no_grad():
            heads = actor.all_heads(actor.features(o))  # (k, heads, n) in [-1, 1]
            costs = actor.head_costs(o, heads).numpy().astype(np.float64)
            if isinstance(outer, ResidualActor):
                heads = (heads + outer.offset(o).unsqueeze(-2)).clamp(-1.0, 1.0)
            q = (actor.q_mid + actor.q_half * heads.clamp(-1.0, 1.0)).numpy()  # (k, heads, n) rad
        match = np.max(np.abs(q - got[off][:, None, :]), axis=-1) < PARITY_TOL  # (k, heads)
        close = costs - costs.min(axis=-1, keepdims=True) < HEAD_TIE_TOL
        tie = (match & close).any(axis=-1)
        ties = int(tie.sum())
        off = off[~tie]
    if off.size:
        i = int(off[np.argmax(err[off])])
        raise ExportError(f"parity check failed: max |onnx - torch| = {err[i]:.3e} rad "
                          f"(tolerance {PARITY_TOL:g}) at {off.size} of {len(obs):,} "
                          f"observations, the worst number {i}")
    same = np.ones(len(obs), dtype=bool)
    if ties:
        same[np.flatnonzero(~(err < PARITY_TOL))] = False
    return float(np.max(err[same])) if same.any() else 0.0, ties


EXPORT_STAGES = ("load", "graph", "parity")
"""The steps of :func:`export_run`, in order, as its ``stage`` callback names them."""


def export_run(run_dir: Path, out: Path, parity_samples: int = 10_000,
               stage: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Export the best actor of ``run_dir`` (``actor.pt``), with its residual head where the
    run has one (``residual.json``, :mod:`policies.residual`), to ``out``; ``stage(name)`` is
    told each of :data:`EXPORT_STAGES` as it starts."""
    check_out(out)  # before anything is loaded: a refused --out costs nothing
    if stage is not None:
        stage("load")
    from policies.algos.run_dir import load_actor, load_run_robot, read_config, run_id
    from policies.algos.trainer import versions
    from policies.finetune import read_lineage

    cfg = read_config(Path(run_dir))
    task = ReachTask(load_run_robot(Path(run_dir), cfg), cfg.task)
    actor = load_actor(Path(run_dir), cfg, task)
    if (Path(run_dir) / RESIDUAL_FILE).is_file():  # a fine-tune's residual head, in the graph
        from policies.residual_torch import ResidualActor

        try:
            head = Residual.load(Path(run_dir) / RESIDUAL_FILE, task.n)
        except ResidualError as err:
            raise ExportError(str(err)) from err
        actor = ResidualActor(actor, head, task).eval()
    return export_policy(actor, task, out, algorithm=cfg.algo, run_id=run_id(Path(run_dir)),
                         env=cfg.env, step=cfg.step, versions=versions(),
                         parity_samples=parity_samples, lineage=read_lineage(run_dir),
                         stage=stage)
