"""Randomised worn arms in the FK model, stepped in torch: the training and evaluation world
of the learnt closed-loop correction (:mod:`policies.closed_loop_train`).

Each episode is one arm drawn within the magnitudes of the ``worn`` realism profile times a
factor (``worn`` is 1, ``worn-x2`` is 2; :mod:`policies.realism`), and one target. What the
arm does with a command ``c`` (rad, in the encoders' frame), per joint:

* the servo drives its *reading* to ``c``, so the link aims at ``c - zero`` (the zero
  offset, up to ``factor`` deg);
* its proportional loop sags along the static gravity torque ``G`` (N m): ``+ sag * G``, with
  ``sag = error_at_torque_limit / max_effort`` (rad per N m, the profile's hand-derived loop,
  not the identified STS3215 model the mock's ``worn`` runs);
* it stops short on the side it came from by the friction band, ``band + band_load * |sag G|``
  (the band grows with the load the gears carry);
* where ``|sag G|`` beats the band the link sits on the loaded flank of the gears' free play
  (half the backlash along gravity), else where the last motion left it within the play;
* the encoders read the link plus the zero offset plus noise.

The tool is the forward kinematics of the *built* arm (every D-H ``a`` and ``d`` off by up to
``factor`` mm); the camera sees its pose with noise (position, per axis; orientation), one
step late with probability ``latency``, and misses it with probability ``miss``. The static
gravity torque is that of point masses at the frame origins: a servo's mass and the link
cylinder's that ends there (the robot file's ``geometry``). All of it is differentiable in
the command (the sign and regime choices are piecewise constant), so an FK-gradient loss on
the true tool pose flows back through several steps.

Only D-H robots (arm4, arm7): a URDF-chain robot's link errors are not modelled here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch

from policies.kinematics import FloatArray
from policies.kinematics_torch import TorchFK, matrix_from_euler, pose_from_transform
from policies.realism import WORN, RealismProfile
from policies.robot import RobotModel

GRAVITY = 9.81
"""m/s^2."""

FACTORS = (1.0, 2.0)
"""The magnitudes the training arms span: ``worn`` (1) to ``worn-x2`` (2)."""

BAND_LOAD = (0.0, 0.3)
"""Growth of the friction band with the load, rad of band per rad of sag, at factor 1. The
profile records none for its hand-derived loop (its STS3215 model has one); this range is an
assumption that the band of a loaded gear can grow by up to a third of its sag."""

CAMERA_POS_NOISE = (0.3e-3, 0.6e-3)
"""m, per axis, at factor 1: the mock's tool marker, 0.4-0.6 mm median (docs/reality-gap.md)."""
CAMERA_ROT_NOISE = math.radians(0.3)
"""rad, per axis, at factor 1: a few tenths of a degree."""
CAMERA_LATENCY = (0.0, 0.3)
"""Probability that the camera's observation is the step before's pose."""
CAMERA_MISS = (0.0, 0.15)
"""Probability that the camera does not see the tool marker at a step."""


class ClosedLoopEnvError(ValueError):
    """An arm or environment setting that cannot be used; the message names it."""


@dataclass(frozen=True)
class Arms:
    """``B`` drawn arms, arrays ``(B, n)`` rad unless named (``da``, ``dd``: ``(B, n+1)`` m;
    ``sag``: rad per N m; ``band_load``: rad per rad; ``cam_pos``: m; ``cam_rot``: rad;
    ``latency``, ``miss``: probabilities ``(B,)``; ``factor``: ``(B,)``)."""

    factor: FloatArray
    zero: FloatArray
    da: FloatArray
    dd: FloatArray
    half_play: FloatArray
    sag: FloatArray
    band: FloatArray
    band_load: FloatArray
    enc_noise: FloatArray
    cam_pos: FloatArray
    cam_rot: FloatArray
    latency: FloatArray
    miss: FloatArray

    @property
    def count(self) -> int:
        return int(self.zero.shape[0])

    def take(self, index: npt.ArrayLike) -> Arms:
        """The arms at ``index`` (an integer array), e.g. one per episode."""
        i = np.asarray(index)
        return Arms(**{k: np.asarray(getattr(self, k))[i] for k in self.__dataclass_fields__})


def draw_arms(model: RobotModel, rng: np.random.Generator, count: int,
              factor: float | tuple[float, float] = FACTORS,
              profile: RealismProfile = WORN) -> Arms:
    """``count`` arms of ``model``, each at a factor drawn uniformly in ``factor`` (or at that
    one factor) times ``profile``'s magnitudes, per-joint values uniform in their ranges."""
    if model.chain is not None:
        raise ClosedLoopEnvError(f"robot {model.name!r} is a URDF chain: the closed-loop "
                                 "environment models D-H robots only")
    lo, hi = (factor, factor) if isinstance(factor, int | float) else factor
    if not 0.0 <= lo <= hi:
        raise ClosedLoopEnvError(f"factor must be 0 <= low <= high, got {factor!r}")
    n = model.n_joints
    f = rng.uniform(lo, hi, count)
    fj = f[:, None]
    effort = np.array([j.max_effort for j in model.joints], dtype=np.float64)

    def within(r: tuple[float, float], cols: int = n) -> FloatArray:
        return np.asarray(rng.uniform(r[0], r[1], (count, cols)), dtype=np.float64)

    def signed(m: float, cols: int = n) -> FloatArray:
        return np.asarray(rng.uniform(-m, m, (count, cols)), dtype=np.float64)

    return Arms(
        factor=f,
        zero=signed(profile.zero_offset) * fj,
        da=signed(profile.link_error, n + 1) * fj,
        dd=signed(profile.link_error, n + 1) * fj,
        half_play=within(profile.backlash) * fj / 2.0,
        sag=within(profile.error_at_torque_limit) * fj / effort,
        band=within(profile.stop_band) * fj,
        band_load=within(BAND_LOAD) * fj,
        enc_noise=within(profile.encoder_noise) * fj,
        cam_pos=rng.uniform(*CAMERA_POS_NOISE, count) * f,
        cam_rot=np.full(count, CAMERA_ROT_NOISE) * f,
        latency=rng.uniform(*CAMERA_LATENCY, count),
        miss=rng.uniform(*CAMERA_MISS, count))


def _masses(model: RobotModel) -> FloatArray:
    """``(n,)`` kg at the origins of frames 1..n (the last is the tool's): the servo there
    (none at the tool) and the link cylinder ending there, lengths at the home pose."""
    from policies.kinematics import joint_frames

    g = model.geometry
    F = joint_frames(model, model.home_q)
    o = F[..., :3, 3]
    seg = np.linalg.norm(np.diff(o, axis=0), axis=-1)
    link = g.density * math.pi * g.link_radius ** 2 * seg
    servo = np.full(model.n_joints, g.servo_mass)
    servo[-1] = 0.0
    return np.asarray(link + servo, dtype=np.float64)


class ArmWorld:
    """Steps a batch of episodes ``(B,)`` of ``model`` on :class:`Arms` (one per episode) in
    torch (float64), differentiable in the commands."""

    def __init__(self, model: RobotModel, arms: Arms) -> None:
        self.model = model
        self.n = model.n_joints
        self.arms = arms
        t = {k: torch.as_tensor(np.asarray(getattr(arms, k)), dtype=torch.float64)
             for k in arms.__dataclass_fields__}
        self.t = t
        self.nominal = TorchFK(model, dtype=torch.float64)
        self.built = TorchFK(model, dtype=torch.float64)
        # Each episode's arm its own link lengths: (B, n+1) rows broadcast in link_transforms.
        self.built.a = self.built.a + t["da"]
        self.built.d = self.built.d + t["dd"]
        self.mass = torch.as_tensor(_masses(model), dtype=torch.float64)
        self.lower = torch.as_tensor(model.lower, dtype=torch.float64)
        self.upper = torch.as_tensor(model.upper, dtype=torch.float64)

    def _frames(self, q: torch.Tensor) -> list[torch.Tensor]:
        mats = self.built.link_transforms(q)
        frames = [mats[..., 0, :, :]]
        for i in range(1, mats.shape[-3]):
            frames.append(frames[-1] @ mats[..., i, :, :])
        return frames

    def gravity_torque(self, q: torch.Tensor) -> torch.Tensor:
        """``(B, n)`` N m: gravity's torque about each joint axis of the built arm at ``q``
        (true joint angles), point masses at the frame origins beyond it."""
        frames = self._frames(q)
        g = torch.tensor([0.0, 0.0, -GRAVITY], dtype=q.dtype)
        out = []
        for j in range(self.n):
            z, o = frames[j][..., :3, 2], frames[j][..., :3, 3]
            tau = q.new_zeros(q.shape[:-1])
            for k in range(j + 1, self.n + 1):
                r = frames[k][..., :3, 3] - o
                tau = tau + self.mass[k - 1] * (torch.linalg.cross(r, g.expand_as(r)) * z).sum(-1)
            out.append(tau)
        return torch.stack(out, -1)

    def settle(self, c: torch.Tensor, q_prev: torch.Tensor) -> torch.Tensor:
        """True joint angles ``(B, n)`` where the links settle for commands ``c`` (encoder
        frame) from true angles ``q_prev`` (module docstring)."""
        t = self.t
        aim = c - t["zero"]
        sag = t["sag"] * self.gravity_torque(aim)
        centre = aim + sag
        band = t["band"] + t["band_load"] * sag.abs()
        move = aim - q_prev
        stopped = centre - band * torch.sign(move)
        h = t["half_play"]
        loaded = sag.abs() > t["band"]  # the load beats friction (as realism.ServoLoop)
        in_play = torch.minimum(torch.maximum(q_prev, stopped - h), stopped + h)
        q = torch.where(loaded, stopped + h * torch.sign(sag), in_play)
        return torch.minimum(torch.maximum(q, self.lower), self.upper)

    def read(self, q_true: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """The encoders' readings ``(B, n)`` rad of true angles ``q_true``."""
        noise = torch.as_tensor(rng.standard_normal(q_true.shape), dtype=q_true.dtype)
        return q_true + self.t["zero"] + self.t["enc_noise"] * noise

    def tool(self, q_true: torch.Tensor) -> torch.Tensor:
        """``(B, 4, 4)``: the built arm's tool."""
        mats = self._frames(q_true)
        return mats[-1]

    def observe(self, T_now: torch.Tensor, T_before: torch.Tensor, rng: np.random.Generator
                ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """The camera's tool poses ``(B, 6)`` (NaN where not seen) and where it saw it."""
        B = T_now.shape[0]
        late = rng.random(B) < self.arms.latency
        seen = rng.random(B) >= self.arms.miss
        T = torch.where(torch.as_tensor(late)[:, None, None], T_before, T_now).detach()
        p = T[:, :3, 3].numpy() + self.arms.cam_pos[:, None] * rng.standard_normal((B, 3))
        rot = self.arms.cam_rot[:, None] * rng.standard_normal((B, 3))
        R = T[:, :3, :3].numpy() @ matrix_from_euler(torch.as_tensor(rot)).numpy()
        pose = pose_from_transform(torch.as_tensor(
            np.concatenate([np.concatenate([R, p[:, :, None]], -1),
                            np.tile([[[0.0, 0.0, 0.0, 1.0]]], (B, 1, 1))], -2))).numpy()
        pose[~seen] = np.nan
        return np.asarray(pose, dtype=np.float64), seen
