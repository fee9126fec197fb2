"""On-robot loader for exported reach policies: onnxruntime and numpy only (no torch).

An exported policy is one ONNX graph, input ``obs`` of shape ``(batch, n + 12)`` float32 (the raw
paper observation ``[q, p_e, p_g]`` of :mod:`policies.task`, radians and metres), output
``q_target`` of shape ``(batch, n)`` float32: absolute joint targets in radians, already scaled
to and clipped within the joint limits. Observation normalisation, the deterministic actor and
the action scaling are all inside the graph.

Metadata (ONNX ``metadata_props``; every value is a string, structured values are JSON)
----------------------------------------------------------------------------------------
``fkdrl.format``
    ``"fkdrl-policy/1"``; a loader refuses any other value.
``fkdrl.robot`` / ``fkdrl.robot_sha256``
    Robot name and the sha256 of its robot YAML text (``RobotModel.sha256``) at training time.
``fkdrl.joint_names``
    JSON list, the joint order of ``q`` in the observation and of the output.
``fkdrl.obs_layout``
    JSON list of the ``n + 12`` observation entry names: ``q.<joint>``..., then
    ``p_e.x, p_e.y, p_e.z, p_e.heading, p_e.pitch, p_e.roll``, then the same for ``p_g``.
    Pose angles are ``R = Rz(heading) Ry(pitch) Rx(roll)``, base frame, table at ``z = 0``
    plus ``table_height``.
``fkdrl.obs_dim`` / ``fkdrl.act_dim``
    Integers ``n + 12`` and ``n``.
``fkdrl.action_lower`` / ``fkdrl.action_upper``
    JSON lists (rad): the joint limits the output was scaled to (must equal the robot's).
``fkdrl.task``
    JSON object, :class:`policies.task.TaskConfig`: ``eps`` (success when pose distance
    ``< eps``), ``eta`` (success bonus), ``rot_weight`` (m/rad), ``distance``
    (``"geodesic"`` or ``"raw_euler"``), ``max_steps`` (``T1``: steps per episode),
    ``targets``, ``start_noise``. Rebuild the task with :attr:`OnnxPolicy.task_config`.
``fkdrl.env``
    Environment the policy was trained in: ``"fk"`` (the FK model: joints arrive exactly) or
    ``"pybullet"`` (position-controlled joints, gravity, measured next state).
``fkdrl.step``
    JSON object, :class:`policies.task.StepSemantics`: after commanding the joint targets of one
    step, wait until every joint speed is below ``settle_velocity`` (rad/s) for
    ``settle_time`` s, no sooner than ``min_time`` s and no later than ``max_time`` s, then
    read the joints and build the next observation. The FK-env policies were validated in the
    PyBullet environment with exactly this criterion.
``fkdrl.algorithm`` / ``fkdrl.run_id``
    Training algorithm (e.g. ``"fkg-td3"``) and the training run's id (its directory name plus
    a timestamp).
``fkdrl.versions``
    JSON object: torch, onnx, numpy and fkdrl-hil versions used for export (informative).
``fkdrl.tool_point`` (policies exported since the tool point became part of the robot file)
    JSON object: ``name`` (what on the arm the task places at the target, the robot file's
    ``tool_point``), ``offset_m`` (its offset in the frame the ``tool`` origins end at),
    ``table_height_m`` and ``tip_height_m`` (the tool point's height above the table at a
    target). Informative: the robot hash already pins them.
``fkdrl.lineage`` (fine-tuned policies only)
    JSON object, the run's ``lineage.json`` (:mod:`policies.finetune`): the parent run's id,
    the recordings and the sha256 of every episode file it learnt from, the judge, the
    planning robot and the arrival model.

The loader refuses a model whose format, robot name, robot hash, joint order, limits,
dimensions or graph signature do not match, with a :class:`PolicyLoadError` naming the field.
It also refuses metadata no trained policy has: limits that are not finite or not ordered, and
task or step values outside :data:`TASK_BOUNDS` / :data:`STEP_BOUNDS` (``eps`` above 5 cm, a
NaN, a settle criterion that never ends), which would fake successes or stall the runner.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from policies.kinematics import FloatArray
from policies.robot import RobotModel
from policies.task import StepSemantics, TaskConfig, TaskConfigError

POLICY_FORMAT = "fkdrl-policy/1"
INPUT_NAME = "obs"
OUTPUT_NAME = "q_target"
_LIMIT_TOL = 1e-6

REQUIRED_KEYS = (
    "fkdrl.format", "fkdrl.robot", "fkdrl.robot_sha256", "fkdrl.joint_names", "fkdrl.obs_layout",
    "fkdrl.obs_dim", "fkdrl.act_dim", "fkdrl.action_lower", "fkdrl.action_upper", "fkdrl.task",
    "fkdrl.env", "fkdrl.step", "fkdrl.algorithm", "fkdrl.run_id",
)


class PolicyLoadError(ValueError):
    """An ONNX policy is malformed or does not match the robot; the message says why."""


@dataclass(frozen=True)
class Bound:
    """The accepted range of one numeric metadata field: ``lo`` (exclusive when
    ``lo_open``) to ``hi`` (inclusive), in ``unit``; ``integer`` for counts."""

    lo: float
    hi: float
    unit: str = ""
    lo_open: bool = False
    integer: bool = False

    def text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}]{unit}"

    def holds(self, v: float) -> bool:
        return (self.lo < v if self.lo_open else self.lo <= v) and v <= self.hi


TASK_BOUNDS: Mapping[str, Bound] = {
    # A success further than 5 cm (pose distance) from the target is no reach: a policy file
    # claiming eps = 1e9 would report every episode a success. The training presets use
    # 0.01; quick tests train with 0.05.
    "eps": Bound(0.0, 0.05, "m", lo_open=True),
    "eta": Bound(0.0, 1000.0),
    "rot_weight": Bound(0.0, 1.0, "m/rad"),
    "max_steps": Bound(1, 1000, "steps", integer=True),
    "start_noise": Bound(0.0, math.pi, "rad"),
}
"""What a reach task may hold in a policy file (and what ``fkdrl train`` accepts)."""

STEP_BOUNDS: Mapping[str, Bound] = {
    "settle_velocity": Bound(0.0, 10.0, "rad/s", lo_open=True),
    "settle_time": Bound(0.0, 10.0, "s"),
    "min_time": Bound(0.0, 60.0, "s"),
    "max_time": Bound(0.0, 60.0, "s", lo_open=True),
    "physics_dt": Bound(0.0, 0.1, "s", lo_open=True),
}
"""What the step semantics (how long one MDP step lasts on the robot) may hold."""


def check_trainable(task: TaskConfig, step: StepSemantics, where: str = "") -> None:
    """Refuse (``PolicyLoadError``) a task or step semantics that a policy file may not hold
    (:data:`TASK_BOUNDS`, :data:`STEP_BOUNDS`, ``max_time`` below ``min_time``): what ``fkdrl
    train`` and ``fkdrl study`` check before a run trains, so that no run trains a policy
    that the loader would refuse. ``where`` prefixes the field names (``--set ``)."""
    check_fields(task.to_dict(), TASK_BOUNDS, f"{where}task")
    check_fields(step.to_dict(), STEP_BOUNDS, f"{where}step")
    if step.max_time < step.min_time:
        raise PolicyLoadError(f"{where}step.max_time ({step.max_time:g} s) is below min_time "
                              f"({step.min_time:g} s)")


def check_fields(values: Mapping[str, Any], bounds: Mapping[str, Bound], where: str) -> None:
    """Refuse (``PolicyLoadError``, naming ``where.field``) a value of ``values`` that is not a
    finite number within its :class:`Bound` (fields without a bound are not checked here)."""
    for key, bound in bounds.items():
        if key not in values:
            continue
        v = values[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise PolicyLoadError(f"{where}.{key} must be a number, got {v!r:.40}")
        if bound.integer and not (isinstance(v, int) or float(v).is_integer()):
            raise PolicyLoadError(f"{where}.{key} must be an integer in {bound.text()}, got {v!r}")
        if not math.isfinite(v) or not bound.holds(v):
            raise PolicyLoadError(f"{where}.{key} must be in {bound.text()}, got {v!r}")


@dataclass(frozen=True)
class PolicyMetadata:
    """Decoded ``fkdrl.*`` metadata of an exported policy (see the module docstring)."""

    robot: str
    robot_sha256: str
    joint_names: tuple[str, ...]
    obs_layout: tuple[str, ...]
    obs_dim: int
    act_dim: int
    action_lower: tuple[float, ...]
    action_upper: tuple[float, ...]
    task: TaskConfig
    env: str
    step: StepSemantics
    algorithm: str
    run_id: str
    versions: Mapping[str, str]
    lineage: Mapping[str, Any] | None = None
    tool_point: Mapping[str, Any] | None = None

    def to_props(self) -> dict[str, str]:
        """The string key/value pairs stored in the ONNX file."""
        return {
            "fkdrl.format": POLICY_FORMAT,
            "fkdrl.robot": self.robot,
            "fkdrl.robot_sha256": self.robot_sha256,
            "fkdrl.joint_names": json.dumps(list(self.joint_names)),
            "fkdrl.obs_layout": json.dumps(list(self.obs_layout)),
            "fkdrl.obs_dim": str(self.obs_dim),
            "fkdrl.act_dim": str(self.act_dim),
            "fkdrl.action_lower": json.dumps(list(self.action_lower)),
            "fkdrl.action_upper": json.dumps(list(self.action_upper)),
            "fkdrl.task": json.dumps(self.task.to_dict(), sort_keys=True),
            "fkdrl.env": self.env,
            "fkdrl.step": json.dumps(self.step.to_dict(), sort_keys=True),
            "fkdrl.algorithm": self.algorithm,
            "fkdrl.run_id": self.run_id,
            "fkdrl.versions": json.dumps(dict(self.versions), sort_keys=True),
            **({"fkdrl.lineage": json.dumps(dict(self.lineage), sort_keys=True)}
               if self.lineage else {}),
            **({"fkdrl.tool_point": json.dumps(dict(self.tool_point), sort_keys=True)}
               if self.tool_point else {}),
        }

    @classmethod
    def from_props(cls, props: Mapping[str, str], where: str = "policy") -> PolicyMetadata:
        """Decode and check the metadata map; raises :class:`PolicyLoadError` naming the key."""
        fmt = props.get("fkdrl.format")
        if fmt != POLICY_FORMAT:
            raise PolicyLoadError(f"{where}: metadata 'fkdrl.format' is {fmt!r}; this loader "
                                  f"reads {POLICY_FORMAT!r} (is this an fkdrl export?)")
        missing = [k for k in REQUIRED_KEYS if k not in props]
        if missing:
            raise PolicyLoadError(f"{where}: metadata lacks key(s) {missing}")

        def js(key: str) -> Any:
            try:
                return json.loads(props[key])
            except json.JSONDecodeError as err:
                raise PolicyLoadError(f"{where}: metadata {key!r} is not valid JSON") from err

        def integer(key: str) -> int:
            try:
                return int(props[key])
            except ValueError as err:
                raise PolicyLoadError(f"{where}: metadata {key!r} is not an integer: "
                                      f"{props[key]!r}") from err

        def floats(key: str) -> tuple[float, ...]:
            v = js(key)
            if not isinstance(v, list) or not all(isinstance(x, int | float)
                                                  and not isinstance(x, bool)
                                                  and math.isfinite(x) for x in v):
                raise PolicyLoadError(f"{where}: metadata {key!r} must be a list of finite "
                                      f"numbers, got {props[key]!r:.120}")
            return tuple(float(x) for x in v)

        def strings(key: str) -> tuple[str, ...]:
            v = js(key)
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise PolicyLoadError(f"{where}: metadata {key!r} must be a list of strings")
            return tuple(v)

        task_raw, step_raw = js("fkdrl.task"), js("fkdrl.step")
        if not isinstance(task_raw, dict) or not isinstance(step_raw, dict):
            raise PolicyLoadError(f"{where}: 'fkdrl.task' and 'fkdrl.step' must be objects")
        check_fields(task_raw, TASK_BOUNDS, f"{where}: metadata fkdrl.task")
        check_fields(step_raw, STEP_BOUNDS, f"{where}: metadata fkdrl.step")
        try:
            task = TaskConfig.from_dict(task_raw)
            step = StepSemantics.from_dict(step_raw)
        except (TaskConfigError, TypeError, ValueError) as err:
            raise PolicyLoadError(f"{where}: bad task/step metadata: {err}") from err
        if step.max_time < step.min_time:
            raise PolicyLoadError(f"{where}: metadata fkdrl.step.max_time ({step.max_time:g} s) "
                                  f"is below min_time ({step.min_time:g} s)")
        versions = js("fkdrl.versions") if "fkdrl.versions" in props else {}
        lineage = js("fkdrl.lineage") if "fkdrl.lineage" in props else None
        if lineage is not None and not isinstance(lineage, dict):
            raise PolicyLoadError(f"{where}: metadata 'fkdrl.lineage' must be an object")
        tool_point = js("fkdrl.tool_point") if "fkdrl.tool_point" in props else None
        if tool_point is not None and not isinstance(tool_point, dict):
            raise PolicyLoadError(f"{where}: metadata 'fkdrl.tool_point' must be an object")
        meta = cls(
            robot=props["fkdrl.robot"], robot_sha256=props["fkdrl.robot_sha256"],
            joint_names=strings("fkdrl.joint_names"), obs_layout=strings("fkdrl.obs_layout"),
            obs_dim=integer("fkdrl.obs_dim"), act_dim=integer("fkdrl.act_dim"),
            action_lower=floats("fkdrl.action_lower"), action_upper=floats("fkdrl.action_upper"),
            task=task, env=props["fkdrl.env"], step=step, algorithm=props["fkdrl.algorithm"],
            run_id=props["fkdrl.run_id"],
            versions=versions if isinstance(versions, dict) else {}, lineage=lineage,
            tool_point=tool_point,
        )
        n = meta.act_dim
        if n < 1:
            raise PolicyLoadError(f"{where}: fkdrl.act_dim must be a positive integer, got {n}")
        if meta.obs_dim != n + 12:
            raise PolicyLoadError(f"{where}: fkdrl.obs_dim is {meta.obs_dim}, expected act_dim + 12 "
                                  f"= {n + 12}")
        for key, seq in (("joint_names", meta.joint_names), ("action_lower", meta.action_lower),
                         ("action_upper", meta.action_upper)):
            if len(seq) != n:
                raise PolicyLoadError(f"{where}: fkdrl.{key} has {len(seq)} entries, act_dim is {n}")
        for i, (lo, hi) in enumerate(zip(meta.action_lower, meta.action_upper, strict=True)):
            if not lo < hi:
                raise PolicyLoadError(f"{where}: fkdrl.action_lower[{i}] ({lo:g} rad) is not "
                                      f"below fkdrl.action_upper[{i}] ({hi:g} rad)")
        if len(meta.obs_layout) != meta.obs_dim:
            raise PolicyLoadError(f"{where}: fkdrl.obs_layout has {len(meta.obs_layout)} entries, "
                                  f"obs_dim is {meta.obs_dim}")
        if meta.env not in ("fk", "pybullet"):
            raise PolicyLoadError(f"{where}: fkdrl.env is {meta.env!r}; expected 'fk' or 'pybullet'")
        return meta

    def check_robot(self, model: RobotModel, where: str = "policy") -> None:
        """Refuse (``PolicyLoadError``) unless this policy was trained for ``model``."""
        if self.robot != model.name:
            raise PolicyLoadError(f"{where} was trained for robot {self.robot!r}, not {model.name!r}")
        if not model.is_or_corrects(self.robot_sha256):
            raise PolicyLoadError(
                f"{where} was trained for a different {model.name!r} description (robot file "
                f"sha256 {self.robot_sha256[:12]}..., this robot {model.sha256[:12]}...): "
                "retrain or export against this robot file")
        if self.joint_names != model.joint_names:
            raise PolicyLoadError(f"{where}: joint order {list(self.joint_names)} differs from the "
                                  f"robot's {list(model.joint_names)}")
        for key, mine, theirs in (("action_lower", self.action_lower, model.lower),
                                  ("action_upper", self.action_upper, model.upper)):
            if np.max(np.abs(np.array(mine) - theirs)) > _LIMIT_TOL:
                raise PolicyLoadError(f"{where}: fkdrl.{key} {np.round(mine, 6).tolist()} rad does "
                                      f"not match the robot's joint limits "
                                      f"{np.round(theirs, 6).tolist()} rad")


class OnnxPolicy:
    """A validated exported policy: ``act(obs (n + 12,)) -> q_target (n,)`` radians."""

    def __init__(self, session: Any, metadata: PolicyMetadata, model: RobotModel,
                 path: str) -> None:
        self._session = session
        self.metadata = metadata
        self.model = model
        self.path = path
        self._lower = model.lower
        self._upper = model.upper

    @classmethod
    def load(cls, path: str | Path, model: RobotModel) -> OnnxPolicy:
        """Open ``path`` with onnxruntime (CPU) and validate it against ``model``.

        Raises :class:`PolicyLoadError` for a missing, unreadable, malformed or mismatching file.
        """
        import onnxruntime as ort  # the on-robot runtime dependency

        p = Path(path)
        where = f"policy {str(p)!r}"
        if not p.exists():
            raise PolicyLoadError(f"{where} does not exist")
        if not p.is_file():
            raise PolicyLoadError(f"{where} is not a file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(p), sess_options=opts,
                                           providers=["CPUExecutionProvider"])
        except Exception as err:  # onnxruntime raises several private exception types
            raise PolicyLoadError(f"{where} is not a loadable ONNX model: {err}") from err
        props = dict(session.get_modelmeta().custom_metadata_map)
        meta = PolicyMetadata.from_props(props, where)
        meta.check_robot(model, where)
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
            raise PolicyLoadError(f"{where}: expected one input named {INPUT_NAME!r}, got "
                                  f"{[i.name for i in inputs]}")
        if len(outputs) != 1 or outputs[0].name != OUTPUT_NAME:
            raise PolicyLoadError(f"{where}: expected one output named {OUTPUT_NAME!r}, got "
                                  f"{[o.name for o in outputs]}")
        if inputs[0].type != "tensor(float)" or inputs[0].shape[-1] != meta.obs_dim:
            raise PolicyLoadError(f"{where}: input is {inputs[0].type} {inputs[0].shape}, expected "
                                  f"tensor(float) [batch, {meta.obs_dim}]")
        if outputs[0].shape[-1] != meta.act_dim:
            raise PolicyLoadError(f"{where}: output shape {outputs[0].shape}, expected "
                                  f"[batch, {meta.act_dim}]")
        return cls(session, meta, model, str(p))

    @property
    def task_config(self) -> TaskConfig:
        """The task (eps, eta, rot_weight, distance, T1) the policy was trained on."""
        return self.metadata.task

    @property
    def step(self) -> StepSemantics:
        """How long one MDP step lasts on the robot (settle criterion)."""
        return self.metadata.step

    def act_batch(self, obs: npt.ArrayLike) -> FloatArray:
        """Joint targets ``(batch, n)`` rad for observations ``(batch, n + 12)``."""
        o = np.asarray(obs, dtype=np.float64)
        d = self.metadata.obs_dim
        if o.ndim != 2 or o.shape[1] != d:
            raise ValueError(f"observations must have shape (batch, {d}), got {o.shape}")
        if not np.all(np.isfinite(o)):
            raise ValueError("observation contains NaN or inf")
        out = self._session.run([OUTPUT_NAME], {INPUT_NAME: o.astype(np.float32)})[0]
        q: FloatArray = np.clip(np.asarray(out, dtype=np.float64), self._lower, self._upper)
        return q

    def act(self, obs: npt.ArrayLike) -> FloatArray:
        """Joint targets ``(n,)`` rad for one observation ``[q, p_e, p_g]`` ``(n + 12,)``."""
        o = np.asarray(obs, dtype=np.float64)
        if o.shape != (self.metadata.obs_dim,):
            raise ValueError(f"observation must have shape ({self.metadata.obs_dim},) for robot "
                             f"{self.model.name!r}, got {o.shape}")
        return self.act_batch(o[None, :])[0]


def shipped_policy_path(robot_name: str) -> Path:
    """Path of the policy shipped in the package for a built-in robot (``arm4``, ``arm7``)."""
    from importlib import resources

    return Path(str(resources.files("policies") / "shipped" / f"{robot_name}.onnx"))
