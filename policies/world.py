"""A PyBullet world (DIRECT mode, no GUI): the robot from its generated URDF on a table, and
a target block. The URDF (:func:`policies.urdf.urdf_from_model`) is written from the robot
file's kinematics, a D-H table or a URDF chain alike, with simple shapes (a cylinder per link),
never a vendor's meshes.

The world frame is the robot's base frame; the table top is the plane
``z = model.table_height`` (the robot file's convention, also used by the target rule and
the block localization).

Joints are position-controlled with each joint's torque (``max_effort``) and speed
(``max_speed``) limits from the robot file, under gravity, so a commanded angle takes time to
arrive. Angles are radians in the robot model's convention (the URDF is generated from the
same model, so simulator zero equals model zero).

With a :class:`~policies.realism.Realism` the world is the arm as built, not as designed: the
body comes from :meth:`~policies.realism.Realism.true_model` (perturbed link lengths), and
when the servos' position loops are imperfect (sag, friction, backlash, a lower torque limit)
every physics step turns the commanded goals into the angles the joint motors hold through
:class:`~policies.realism.ServoLoop`, with the static load on each joint from the simulator's
inverse dynamics. Angles stay in the true joint frame here: zero offsets, deadband and encoder
noise belong to whoever reads the joints (the mock's servos, the PyBullet environment).
Without one (or with ``ideal``) nothing changes: same body, same motor commands.

A realism with a ``servo_model`` (``worn``: the STS3215 identified from bench recordings) runs
the position loops in :class:`~policies.servo_model.ServoModel` instead: every physics step
the model takes the joints' angles and speeds, the torque the rest of the arm puts on each
joint (gravity and the speed terms, inverse dynamics) and the link inertia each joint turns
(the mass matrix's diagonal; the servos' reflected inertia dwarfs the coupling), and gives the
speed each joint reaches; the joint torques that produce those speeds (the mass matrix times
the change, plus the bias) go to the simulator as torque control, so contacts still stop the
arm. The P registers are :meth:`SimWorld.set_servo_gains`.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from policies.collision import CollisionModel
from policies.kinematics import FloatArray, euler_from_matrix
from policies.pybullet_import import import_pybullet
from policies.realism import Realism, ServoLoop
from policies.robot import RobotModel
from policies.servo_model import ServoModel, load_servo_params
from policies.urdf import urdf_from_model

pb = import_pybullet()


@dataclass(frozen=True)
class WorldConfig:
    """Physics settings of the simulated world."""

    time_step: float = 1.0 / 240.0
    gravity: float = 9.81
    position_gain: float = 0.3
    velocity_gain: float = 1.0
    block_mass: float = 0.05
    block_contact: bool = True
    """Whether the arm collides with the block (on by default: a real block is solid). The
    target rule puts the tool point just above the block's top face, and the tool link ends
    in a slim finger (:mod:`policies.collision`), so a reach touches nothing; a reach that
    sweeps through the block shoves it. Off, the block only marks the target. The block
    always rests on the table, and the arm always collides with the table and itself."""


class SimWorld:
    """One PyBullet physics client holding the robot, the table and the block.

    ``model`` is the robot file; ``realism`` (default: none) the way this arm departs from it
    (see the module docstring). :attr:`body_model` is the model the body was built from.
    """

    def __init__(self, model: RobotModel, config: WorldConfig | None = None,
                 realism: Realism | None = None) -> None:
        self.model = model
        self.config = config or WorldConfig()
        self.realism = realism
        self.body_model = realism.true_model(model) if realism is not None else model
        self._loop: ServoLoop | None = None
        self._torque_mode = False
        self._joint_damping = np.zeros(model.n_joints)
        self.servo: ServoModel | None = None
        """The servo model running the position loops (a realism with a ``servo_model``)."""
        if realism is not None and realism.servo_model is not None:
            params = load_servo_params(realism.servo_model)
            # The torque limit's share of the robot file's rating is the share of the duty
            # the loop may use (the torque-limit register; 100 % at the factory).
            effort = np.array([j.max_effort for j in model.joints], dtype=np.float64)
            self.servo = ServoModel(params, model.home_q, torque_limit=np.clip(
                realism.servos.array("torque_limit") / effort, 0.0, 1.0))
        elif realism is not None and not realism.servos.loop_is_ideal(model):
            self._loop = ServoLoop(realism.servos, model.home_q)
            self._torque_limit = realism.servos.array("torque_limit")
        self._goal = model.home_q.copy()
        self._speed = model.max_speed.copy()
        self._enabled = np.ones(model.n_joints, dtype=bool)
        self._friction = 0.02
        self.client = pb.connect(pb.DIRECT)
        self._tmp = tempfile.TemporaryDirectory(prefix="fkdrl-urdf-")
        urdf_path = Path(self._tmp.name) / f"{model.name}.urdf"
        urdf_path.write_text(urdf_from_model(self.body_model), encoding="utf-8")
        c = self.client
        pb.setGravity(0, 0, -self.config.gravity, physicsClientId=c)
        pb.setTimeStep(self.config.time_step, physicsClientId=c)
        self.robot = pb.loadURDF(str(urdf_path), basePosition=[0, 0, 0],
                                 useFixedBase=True,
                                 flags=(pb.URDF_USE_INERTIA_FROM_FILE | pb.URDF_USE_SELF_COLLISION
                                        | pb.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT),
                                 physicsClientId=c)
        self._exclude_structural_pairs()
        self.joint_indices = list(range(model.n_joints))
        self.tool_link = model.n_joints  # the fixed tool joint comes after the n revolute ones
        self.table = self._add_table()
        self.block = self._add_block()
        if not self.config.block_contact:
            for link in range(-1, pb.getNumJoints(self.robot, physicsClientId=c)):
                pb.setCollisionFilterPair(self.robot, self.block, link, -1, 0, physicsClientId=c)
        self.sim_time = 0.0
        self.reset_joints(model.home_q)

    # -- scene -------------------------------------------------------------------------------

    def _exclude_structural_pairs(self) -> None:
        """Self-collision as the safety filter sees it: links one joint apart never collide
        (PyBullet's parent exclusion, and here for a link and its grandchild through a
        zero-length link), nor links two of whose capsules touch in every configuration
        (:attr:`policies.collision.CollisionModel.excluded`: PyBullet filters whole links, and
        such a pair would lock the joints between them; the safety filter still checks the
        link's other capsule pairs)."""
        cm = CollisionModel(self.body_model)
        always = {(cm.capsules[i].frame, cm.capsules[j].frame) for i, j in cm.excluded}
        checked = {(cm.capsules[i].frame, cm.capsules[j].frame) for i, j in cm.pairs} - always
        n = self.model.n_joints
        for fa in range(n + 1):
            for fb in range(fa + 1, n + 1):
                if (fa, fb) not in checked:
                    pb.setCollisionFilterPair(self.robot, self.robot, fa - 1, fb - 1, 0,
                                              physicsClientId=self.client)
        # The tool link carries no collision shape (the finger is on link n); keep it out.
        for f in range(n + 1):
            pb.setCollisionFilterPair(self.robot, self.robot, f - 1, n, 0,
                                      physicsClientId=self.client)

    def _add_table(self) -> int:
        c = self.client
        half = [1.0, 1.0, 0.02]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.82, 0.8, 0.76, 1],
                                   physicsClientId=c)
        return int(pb.createMultiBody(0, col, vis,
                                      basePosition=[0, 0, self.model.table_height - half[2]],
                                      physicsClientId=c))

    def _add_block(self) -> int:
        c = self.client
        h = self.model.block_size / 2.0
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[h, h, h], physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, h], rgbaColor=[0.85, 0.1, 0.1, 1],
                                   physicsClientId=c)
        ws = self.model.workspace
        start = [sum(ws.x) / 2, sum(ws.y) / 2, self.model.table_height + h]
        return int(pb.createMultiBody(self.config.block_mass, col, vis, basePosition=start,
                                      physicsClientId=c))

    def place_block(self, x: float, y: float, yaw: float) -> None:
        """Put the block on the table at ``(x, y)`` (m, base frame) turned by ``yaw`` (rad)."""
        z = self.model.table_height + self.model.block_size / 2.0
        quat = pb.getQuaternionFromEuler([0, 0, yaw])
        pb.resetBasePositionAndOrientation(self.block, [x, y, z], quat, physicsClientId=self.client)

    def block_pose(self) -> tuple[FloatArray, float]:
        """True block centre ``(3,)`` (m) and yaw (rad), from the simulator."""
        pos, quat = pb.getBasePositionAndOrientation(self.block, physicsClientId=self.client)
        yaw = pb.getEulerFromQuaternion(quat)[2]
        return np.array(pos), float(yaw)

    # -- robot -------------------------------------------------------------------------------

    def reset_joints(self, q: npt.ArrayLike) -> None:
        """Teleport the joints to ``q`` (rad) at rest and hold them there."""
        qa = np.asarray(q, dtype=np.float64)
        for j, angle in zip(self.joint_indices, qa, strict=True):
            pb.resetJointState(self.robot, j, float(angle), 0.0, physicsClientId=self.client)
        if self._loop is not None:
            self._loop.reset(qa)
        if self.servo is not None:
            self.servo.reset(qa)
        self.set_joint_targets(qa)

    def set_joint_targets(self, q: npt.ArrayLike) -> None:
        """Command position targets ``q`` (rad); the joints move there within their limits."""
        qa = np.asarray(q, dtype=np.float64)
        if self._loop is not None or self.servo is not None:
            self.set_joint_motors(qa, self.model.max_speed, np.ones(len(qa), dtype=bool))
            return
        for j, spec, angle in zip(self.joint_indices, self.model.joints, qa, strict=True):
            pb.setJointMotorControl2(
                self.robot, j, pb.POSITION_CONTROL, targetPosition=float(angle),
                force=spec.max_effort, maxVelocity=spec.max_speed,
                positionGain=self.config.position_gain, velocityGain=self.config.velocity_gain,
                physicsClientId=self.client)

    def set_joint_motors(self, q: npt.ArrayLike, max_speed: npt.ArrayLike,
                         enabled: npt.ArrayLike, friction: float = 0.02) -> None:
        """Per-joint servo command: position targets ``q`` (rad) at up to ``max_speed``
        (rad/s, each capped at the joint's limit) where ``enabled``; elsewhere the joint is
        limp (torque off), held only by ``friction`` (N m). With imperfect servo loops the
        targets are goals that :meth:`step` turns into motor angles every physics step."""
        qa = np.asarray(q, dtype=np.float64)
        sa = np.asarray(max_speed, dtype=np.float64)
        ea = np.asarray(enabled, dtype=bool)
        if self.servo is not None:
            # A speed at the joint's limit is no limit (goal speed 0: the servo's fastest).
            top = self.model.max_speed
            self.servo.speed_limit = np.where(sa < top, np.maximum(sa, 1e-3), np.inf)
            self.servo.command(qa, ea)
            return
        if self._loop is not None:
            self._goal, self._speed, self._enabled = qa.copy(), sa.copy(), ea.copy()
            self._friction = friction
            self._apply_loop()
            return
        for k, (j, spec) in enumerate(zip(self.joint_indices, self.model.joints, strict=True)):
            if ea[k]:
                pb.setJointMotorControl2(
                    self.robot, j, pb.POSITION_CONTROL, targetPosition=float(qa[k]),
                    force=spec.max_effort, maxVelocity=float(min(sa[k], spec.max_speed)),
                    positionGain=self.config.position_gain,
                    velocityGain=self.config.velocity_gain, physicsClientId=self.client)
            else:
                pb.setJointMotorControl2(
                    self.robot, j, pb.VELOCITY_CONTROL, targetVelocity=0.0, force=friction,
                    physicsClientId=self.client)

    def gravity_load(self) -> FloatArray:
        """Torque ``(n,)`` (N m) each joint needs to hold the arm still where it is now: the
        static load its servo carries (inverse dynamics at zero speed and acceleration)."""
        q = [s[0] for s in pb.getJointStates(self.robot, self.joint_indices,
                                             physicsClientId=self.client)]
        zeros = [0.0] * len(q)
        return self._inverse_dynamics(q, zeros)

    def _inverse_dynamics(self, q: list[float], dq: list[float]) -> FloatArray:
        """Joint torques ``(n,)`` (N m) at angles ``q`` and speeds ``dq`` with no acceleration:
        gravity and the speed terms. Asked in the floating-base form (``flags=1``: six base
        terms, then the joints'): PyBullet 3.2.7's fixed-base form returns about 0 N m at every
        angle on a chain whose first joint is horizontal (a one-joint pendulum) and wrong
        figures on so101, where the floating-base form agrees with the simulator's own free
        fall (tests/policies/test_world_gravity.py)."""
        zeros = [0.0] * len(q)
        tau = pb.calculateInverseDynamics(self.robot, q, dq, zeros, flags=1,
                                          physicsClientId=self.client)
        return np.array(tau[-len(q):], dtype=np.float64)

    def set_servo_gains(self, p_gain: npt.ArrayLike) -> None:
        """The servos' P registers ``(n,)`` (firmware units); only the servo model has them."""
        if self.servo is not None:
            self.servo.p_gain = np.broadcast_to(np.asarray(p_gain, dtype=np.float64),
                                                (self.model.n_joints,)).copy()

    def _apply_servo(self) -> None:
        """One physics step of the servo model: the joints' speeds for the next step."""
        assert self.servo is not None
        c, idx = self.client, self.joint_indices
        states = pb.getJointStates(self.robot, idx, physicsClientId=c)
        q = [s[0] for s in states]
        dq = [s[1] for s in states]
        bias = self._inverse_dynamics(q, dq)
        mass = np.array(pb.calculateMassMatrix(self.robot, q, physicsClientId=c))
        servo = self.servo
        servo.set_state(q, dq)
        dt = self.config.time_step
        w = servo.step(dt, -bias, np.diag(mass))
        # The joint torques that give every joint the model's speed after this step (the
        # simulator integrates v + dt * M^-1 (tau - bias)); a contact still stops the arm.
        if not self._torque_mode:
            # PyBullet's default velocity motors would fight the torques: switch them off.
            pb.setJointMotorControlArray(self.robot, idx, pb.VELOCITY_CONTROL,
                                         forces=[0.0] * len(idx), physicsClientId=c)
            self._torque_mode = True
            self._joint_damping = np.array([pb.getJointInfo(self.robot, j, physicsClientId=c)[6]
                                            for j in idx])
        # The URDF's joint damping is the simulator's, not the servo's: it is paid back.
        dq_a = np.array(dq)
        tau = bias + self._joint_damping * dq_a + mass @ ((w - dq_a) / dt)
        pb.setJointMotorControlArray(self.robot, idx, pb.TORQUE_CONTROL, forces=tau.tolist(),
                                     physicsClientId=c)

    def _apply_loop(self) -> None:
        """One physics step of the imperfect servo loops: goals -> motor angles."""
        assert self._loop is not None
        loop = self._loop
        targets = loop.link_targets(self._goal, self.gravity_load())
        c = self.client
        for k, (j, spec) in enumerate(zip(self.joint_indices, self.model.joints, strict=True)):
            if self._enabled[k]:
                pb.setJointMotorControl2(
                    self.robot, j, pb.POSITION_CONTROL, targetPosition=float(targets[k]),
                    force=float(self._torque_limit[k]),
                    maxVelocity=float(min(self._speed[k], spec.max_speed)),
                    positionGain=self.config.position_gain,
                    velocityGain=self.config.velocity_gain, physicsClientId=c)
            else:
                # A limp joint: the loop starts again from wherever it is left.
                qk = pb.getJointState(self.robot, j, physicsClientId=c)[0]
                loop.rest[k] = loop.link[k] = qk
                pb.setJointMotorControl2(self.robot, j, pb.VELOCITY_CONTROL, targetVelocity=0.0,
                                         force=self._friction, physicsClientId=c)

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` time steps."""
        for _ in range(n):
            if self.servo is not None:
                self._apply_servo()
            elif self._loop is not None:
                self._apply_loop()
            pb.stepSimulation(physicsClientId=self.client)
        self.sim_time += n * self.config.time_step

    def joint_state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Measured joint angles (rad), velocities (rad/s) and applied torques (N m), ``(n,)``."""
        states = pb.getJointStates(self.robot, self.joint_indices, physicsClientId=self.client)
        q = np.array([s[0] for s in states])
        dq = np.array([s[1] for s in states])
        # Under torque control the simulator reports no motor torque: the servo model's.
        tau = (self.servo.tau_motor.copy() if self.servo is not None
               else np.array([s[3] for s in states]))
        return q, dq, tau

    def tool_transform(self) -> FloatArray:
        """True ``T_base_ee`` from the simulator (URDF link frame of ``tool``), ``(4, 4)``."""
        st = pb.getLinkState(self.robot, self.tool_link, computeForwardKinematics=True,
                             physicsClientId=self.client)
        pos, quat = st[4], st[5]
        T = np.eye(4)
        T[:3, :3] = np.array(pb.getMatrixFromQuaternion(quat)).reshape(3, 3)
        T[:3, 3] = pos
        return T

    def tool_pose(self) -> FloatArray:
        """True tool pose vector ``(x, y, z, heading, pitch, roll)`` from the simulator."""
        T = self.tool_transform()
        return np.concatenate([T[:3, 3], euler_from_matrix(T[:3, :3])])

    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(physicsClientId=self.client)
            self.client = -1
        self._tmp.cleanup()

    def __enter__(self) -> SimWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
