"""Networks: fixed observation features, deterministic and Gaussian actors, critics.

Sizes follow section 3.1 of the paper: two hidden layers of 256 units with ReLU for the
deterministic actor and the critics; the SAC actor shares two 256-unit layers between a mean
head and a log-standard-deviation head.

:class:`ObsFeatures` is part of every network and of the exported graph, so the policy's
input stays the raw paper observation ``[q, p_e, p_g]``. It maps joint angles onto
``[-1, 1]`` by their limits, positions around the workspace centre, adds the goal-minus-tool
position, and replaces each Euler triple by its rotation matrix: Euler angles jump at
``+-pi`` (arm7's top-down targets have ``roll = pi``) and at gimbal lock, the matrix does not.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from policies.collision import CollisionModel
from policies.envs.spaces import reach_radius
from policies.kinematics_torch import TorchFK, matrix_from_euler, pose_distance_to_transform
from policies.task import ReachTask

DP_SCALE = 0.05  # m: goal-minus-tool offsets are mostly a few centimetres near the end
TIE_MARGIN = 1e-5
"""How much better (in :class:`PoseScore` units, m: 10 micrometres) a later actor head must
reach the goal than an earlier one to be chosen over it (:class:`Actor`)."""


class ObsFeatures(nn.Module):
    """``(..., n + 12)`` raw observation -> ``(..., n + 27)`` features (no parameters)."""

    q_mid: torch.Tensor
    q_half: torch.Tensor
    centre: torch.Tensor

    def __init__(self, task: ReachTask) -> None:
        super().__init__()
        m = task.model
        self.n = task.n
        ws = m.workspace
        centre = [sum(ws.x) / 2, sum(ws.y) / 2, m.table_height + m.target.tip_height]
        self.register_buffer("q_mid", torch.tensor((task.upper + task.lower) / 2, dtype=torch.float32))
        self.register_buffer("q_half", torch.tensor((task.upper - task.lower) / 2, dtype=torch.float32))
        self.register_buffer("centre", torch.tensor(centre, dtype=torch.float32))
        self.pos_scale = reach_radius(task) / 2
        self.dim = self.n + 27

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        n = self.n
        q, p_e, p_g = obs[..., :n], obs[..., n:n + 6], obs[..., n + 6:n + 12]
        R_e = matrix_from_euler(p_e[..., 3:6]).flatten(-2)
        R_g = matrix_from_euler(p_g[..., 3:6]).flatten(-2)
        return torch.cat([
            (q - self.q_mid) / self.q_half,
            (p_e[..., :3] - self.centre) / self.pos_scale,
            (p_g[..., :3] - self.centre) / self.pos_scale,
            (p_g[..., :3] - p_e[..., :3]) / DP_SCALE,
            R_e, R_g,
        ], dim=-1)


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


TABLE_MARGIN = 0.01
"""m: how far above the table :class:`PoseScore` wants every collision capsule."""
SELF_MARGIN = 0.005
"""m: the gap :class:`PoseScore` wants between two checked capsules of the arm."""
BLOCK_MARGIN = 0.003
"""m: the gap :class:`PoseScore` wants between the arm and the block on the way to the goal."""
PATH_TIMES = (0.2, 0.4, 0.6, 0.8, 0.9, 0.95)
"""Where on each step's path (fractions of its duration; its end is the pose itself)
:class:`PoseScore` checks the block, the table and the arm's own capsules: denser near the end,
where the tool settles beside the block."""
PATH_PAIR_GAP = 0.02
"""m: the self-collision pairs :class:`PoseScore` checks along the path are those of a capsule
on the last two links that come within this of each other somewhere in the joint ranges."""
AXIS_POINTS = 9
"""Points along each capsule's axis that :class:`PoseScore` keeps off the block."""


def segment_distances_torch(p0: torch.Tensor, p1: torch.Tensor, q0: torch.Tensor,
                            q1: torch.Tensor) -> torch.Tensor:
    """:func:`policies.collision.segment_distances` in torch (``(..., 3)`` each -> ``(...)``),
    differentiable and exportable to ONNX."""
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a = (d1 * d1).sum(-1)
    e = (d2 * d2).sum(-1)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    tiny = 1e-12
    a_safe, e_safe = a.clamp_min(tiny), e.clamp_min(tiny)
    denom = a * e - b * b
    s = torch.where(denom > tiny, ((b * f - c * e) / denom.clamp_min(tiny)).clamp(0.0, 1.0),
                    torch.zeros_like(a))
    s = torch.where(e > tiny, s, (-c / a_safe).clamp(0.0, 1.0))
    t = torch.where(e > tiny, (b * s + f) / e_safe, torch.zeros_like(a))
    t_c = t.clamp(0.0, 1.0)
    s = torch.where(t != t_c, ((t_c * b - c) / a_safe).clamp(0.0, 1.0), s)
    s = torch.where(a > tiny, s, torch.zeros_like(s))
    t = torch.where(a > tiny, t_c, (f / e_safe).clamp(0.0, 1.0))
    diff = (p0 + s.unsqueeze(-1) * d1) - (q0 + t.unsqueeze(-1) * d2)
    return torch.sqrt((diff * diff).sum(-1) + 1e-12)


class PoseScore(nn.Module):
    """What joint angles ``q`` ``(..., n)`` cost for the goal of ``obs`` ``(..., n + 12)``, per
    sample: the pose distance of FK(q) to the goal (m, the rotation weighted in), plus
    ``table_weight`` times how far the arm's collision capsules (:mod:`policies.collision`,
    those the safety filter checks) dip below ``TABLE_MARGIN`` above the table and come
    within ``SELF_MARGIN`` of each other (m, summed; a solution through the table or through
    the arm itself is no solution on a real arm, and the runner's safety filter refuses it).

    With block targets, ``table_weight`` also weighs how far the arm would push into the block
    on its way from the observed joints to ``q``: the servos each run at their joint's
    ``max_speed`` until they arrive (the simulator's position control and the safety filter's
    per-tick step limit both move so), and at the :data:`PATH_TIMES` of that path the axis
    points of every capsule on the last two links must stay :data:`BLOCK_MARGIN` beyond their
    radius outside the block (a box on the table under the goal's tool point, its half-width
    the block's circumscribed one, since the goal does not say the block's yaw). The goal
    itself is 5 mm above the block, so the term only shapes the approach: a step that would
    sweep the block off its place costs what it pushes in. At the same points those capsules
    must keep ``TABLE_MARGIN`` above the table and ``SELF_MARGIN`` from the capsules they can
    meet (:data:`PATH_PAIR_GAP`): the safety filter checks the whole path, and refuses a step
    that passes through the table or the arm on its way to a clear pose."""

    cap_a: torch.Tensor
    cap_b: torch.Tensor
    cap_r: torch.Tensor
    speed: torch.Tensor

    def __init__(self, task: ReachTask, table_weight: float = 0.0) -> None:
        super().__init__()
        m = task.model
        self.fk = TorchFK(m)
        self.n = task.n
        self.rot_weight = task.config.rot_weight
        self.table_weight = table_weight
        self.table_floor = m.table_height + TABLE_MARGIN
        col = CollisionModel(m)
        self.cap_frame = [c.frame for c in col.capsules]
        self.moving = [int(k) for k in col.moving]
        self.pairs = [tuple(p) for p in col.pairs]
        self.register_buffer("cap_a", torch.tensor([c.a for c in col.capsules], dtype=torch.float32),
                             persistent=False)
        self.register_buffer("cap_b", torch.tensor([c.b for c in col.capsules], dtype=torch.float32),
                             persistent=False)
        self.register_buffer("cap_r", torch.tensor([c.radius for c in col.capsules], dtype=torch.float32),
                             persistent=False)
        self.register_buffer("speed", torch.tensor(m.max_speed, dtype=torch.float32),
                             persistent=False)
        self.block = task.config.targets == "blocks"
        # The capsules of the last two links: those that come down to a block on the table
        # (the others stay above the links that carry the tool).
        self.near = [k for k in self.moving if self.cap_frame[k] >= self.n - 1]
        near = set(self.near)
        candidates = [(int(p[0]), int(p[1])) for p in self.pairs if p[0] in near or p[1] in near]
        self.path_pairs: list[tuple[int, int]] = []
        if candidates:
            rng = np.random.default_rng(0)
            qs = rng.uniform(m.lower, m.upper, size=(2000, m.n_joints))
            least = col.pair_clearances(qs).min(axis=0)
            index = {(int(a), int(b)): i for i, (a, b) in enumerate(col.pairs)}
            self.path_pairs = [p for p in candidates if float(least[index[p]]) < PATH_PAIR_GAP]
        # The capsules the path cost places, and where the near ones and the pairs are among them.
        self.path_caps = sorted(near | {k for p in self.path_pairs for k in p})
        at = {k: i for i, k in enumerate(self.path_caps)}
        self._path_near = [at[k] for k in self.near]
        self._path_pairs = [(at[i], at[j]) for i, j in self.path_pairs]
        self.block_half = m.block_size / 2.0 * 2.0 ** 0.5
        self.block_size = m.block_size
        self.table_height = m.table_height

    def _capsule_points(self, q: torch.Tensor, which: list[int] | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """Capsule ends in the base frame, ``(..., K, 3)`` each (of the capsules ``which``,
        default all)."""
        which = list(range(len(self.cap_frame))) if which is None else which
        mats = self.fk.link_transforms(q)
        frames = [torch.eye(4, dtype=q.dtype).expand(*q.shape[:-1], 4, 4)]
        acc = mats[..., 0, :, :]
        frames.append(acc)
        for i in range(1, self.n):
            acc = acc @ mats[..., i, :, :]
            frames.append(acc)
        F = torch.stack([frames[self.cap_frame[k]] for k in which], dim=-3)  # (..., K, 4, 4)
        R, t = F[..., :3, :3], F[..., :3, 3]
        a = (R @ self.cap_a[which].to(q.dtype).unsqueeze(-1)).squeeze(-1) + t
        b = (R @ self.cap_b[which].to(q.dtype).unsqueeze(-1)).squeeze(-1) + t
        return a, b

    def forward(self, obs: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        d = pose_distance_to_transform(self.fk(q), obs[..., self.n + 6:self.n + 12],
                                       self.rot_weight)
        if self.table_weight > 0:
            a, b = self._capsule_points(q)
            r = self.cap_r.to(q.dtype)
            mv = self.moving
            low = torch.minimum(a[..., mv, 2], b[..., mv, 2]) - r[mv]
            cost = torch.relu(self.table_floor - low).sum(-1)
            if self.pairs:
                i = [p[0] for p in self.pairs]
                j = [p[1] for p in self.pairs]
                gap = segment_distances_torch(a[..., i, :], b[..., i, :], a[..., j, :],
                                              b[..., j, :]) - r[i] - r[j]
                cost = cost + torch.relu(SELF_MARGIN - gap).sum(-1)
            cost = cost + self.path_cost(obs, q)
            d = d + self.table_weight * cost
        return d

    def path(self, q0: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Joint angles ``(..., S, n)`` at the :data:`PATH_TIMES` of the move from ``q0`` to
        ``q``, every joint at its ``max_speed`` until it arrives."""
        delta = q - q0
        v = self.speed.to(q.dtype)
        T = (delta.abs() / v).amax(-1, keepdim=True)  # (..., 1) s
        t = torch.tensor(PATH_TIMES, dtype=q.dtype)  # (S,)
        reach = (T.unsqueeze(-2) * t.unsqueeze(-1)) * v  # (..., S, n) rad
        step = torch.maximum(torch.minimum(delta.unsqueeze(-2), reach), -reach)
        return q0.unsqueeze(-2) + step

    def path_cost(self, obs: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """What the move from the observed joints to ``q`` costs on its way (m, summed): the
        last two links' capsules into the block (block targets), below ``TABLE_MARGIN``, and
        within ``SELF_MARGIN`` of the capsules they can meet."""
        qs = self.path(obs[..., :self.n], q)  # (..., S, n)
        a, b = self._capsule_points(qs, self.path_caps)  # (..., S, C, 3)
        r = self.cap_r.to(q.dtype)[self.path_caps]
        near = self._path_near
        low = torch.minimum(a[..., near, 2], b[..., near, 2]) - r[near]
        cost = torch.relu(self.table_floor - low).sum(dim=(-1, -2))
        if self._path_pairs:
            i = [p[0] for p in self._path_pairs]
            j = [p[1] for p in self._path_pairs]
            gap = segment_distances_torch(a[..., i, :], b[..., i, :], a[..., j, :],
                                          b[..., j, :]) - r[i] - r[j]
            cost = cost + torch.relu(SELF_MARGIN - gap).sum(dim=(-1, -2))
        if self.block:
            cost = cost + self.block_cost(obs, a[..., near, :], b[..., near, :])
        return cost

    def block_cost(self, obs: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """How far (m, summed) the last two links' capsules (ends ``a``, ``b``,
        ``(..., S, M, 3)``) push into the block."""
        u = torch.linspace(0.0, 1.0, AXIS_POINTS, dtype=a.dtype).view(-1, 1)
        pts = a[..., None, :] + u * (b[..., None, :] - a[..., None, :])  # (..., S, M, P, 3)
        goal = obs[..., self.n + 6:self.n + 9]
        z = torch.full_like(goal[..., 2], self.table_height + self.block_size / 2.0)
        centre = torch.stack([goal[..., 0], goal[..., 1], z], dim=-1)
        half = torch.tensor([self.block_half, self.block_half, self.block_size / 2.0], dtype=a.dtype)
        c = centre[..., None, None, None, :]
        out = torch.relu((pts - c).abs() - half)
        dist = torch.sqrt((out * out).sum(-1) + 1e-12)
        r = self.cap_r.to(a.dtype)[self.near].unsqueeze(-1)
        return torch.relu(BLOCK_MARGIN - (dist - r)).sum(dim=(-1, -2, -3))


class Actor(nn.Module):
    """Deterministic actor: observation -> normalised action in ``[-1, 1]^n`` (tanh).

    With ``heads > 1`` it is several actors in one (each its own MLP) and the action is the
    head whose joint angles reach the goal best in the robot's forward kinematics
    (:class:`PoseScore` with ``table_weight``). Each head is trained as a whole actor, so each
    settles on an inverse-kinematics branch of its own; where one head's branch runs into a
    joint limit or the table, another's takes over. The selection is part of the exported
    graph, so the ONNX policy chooses the same way.
    """

    q_mid: torch.Tensor
    q_half: torch.Tensor
    tie_break: torch.Tensor

    def __init__(self, task: ReachTask, hidden: tuple[int, ...], heads: int = 1,
                 table_weight: float = 0.0) -> None:
        super().__init__()
        if heads < 1:
            raise ValueError(f"heads must be >= 1, got {heads}")
        self.features = ObsFeatures(task)
        self.heads = heads
        sizes = [self.features.dim, *hidden, task.act_dim]
        if heads == 1:
            self.net = mlp(sizes)
        else:
            self.nets = nn.ModuleList([mlp(sizes) for _ in range(heads)])
            self.score = PoseScore(task, table_weight)
            # Heads that reach the goal equally well (saturated alike, or a joint the pose
            # does not depend on) would be chosen by rounding, which differs between torch
            # and onnxruntime: the earlier head wins unless a later one is better by more.
            self.register_buffer("tie_break", TIE_MARGIN * torch.arange(heads, dtype=torch.float32))
            self.register_buffer("q_mid", torch.tensor((task.upper + task.lower) / 2, dtype=torch.float32))
            self.register_buffer("q_half", torch.tensor((task.upper - task.lower) / 2, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.from_features(self.features(obs), obs)

    def from_features(self, f: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """The action from precomputed :class:`ObsFeatures` ``f`` of ``obs`` (shared within
        an update; ``obs`` gives the goal the heads are chosen by)."""
        if self.heads == 1:
            return torch.tanh(self.net(f))
        return self.select(obs, self.all_heads(f))

    def all_heads(self, f: torch.Tensor) -> torch.Tensor:
        """Every head's action ``(..., heads, n)`` from the features ``f`` ``(..., F)`` of an
        actor with several heads."""
        return torch.stack([torch.tanh(net(f)) for net in self.nets], dim=-2)

    def head_costs(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """What each head's action of ``actions`` ``(..., heads, n)`` costs for the goal of
        ``obs`` (:class:`PoseScore`, m, with the tie break), ``(..., heads)``. The choice is
        an argmin, so no gradient flows through it and none is kept."""
        with torch.no_grad():
            obs_k = obs.unsqueeze(-2).expand(*actions.shape[:-1], obs.shape[-1])
            return self.score(obs_k, self.q_mid + self.q_half * actions.detach()) + self.tie_break

    def select(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The action ``(..., n)`` of the best head of ``actions`` ``(..., heads, n)`` for the
        goal of ``obs`` (gradients reach the chosen head only)."""
        pick = F.one_hot(self.head_costs(obs, actions).argmin(-1), self.heads).to(actions.dtype)
        return (pick.unsqueeze(-1) * actions).sum(-2)


class GaussianActor(nn.Module):
    """SAC actor: shared trunk, mean and log-std heads, tanh-squashed samples."""

    LOG_STD_MIN = -5.0
    LOG_STD_MAX = 2.0

    def __init__(self, task: ReachTask, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.features = ObsFeatures(task)
        self.trunk = nn.Sequential(mlp([self.features.dim, *hidden]), nn.ReLU())
        self.mu = nn.Linear(hidden[-1], task.act_dim)
        self.log_std = nn.Linear(hidden[-1], task.act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The deterministic (mean) action ``tanh(mu)``, used for evaluation and export."""
        return torch.tanh(self.mu(self.trunk(self.features(obs))))

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(action, log_prob, mean_action)`` with the tanh change of variables."""
        return self.sample_from_features(self.features(obs))

    def sample_from_features(self, f: torch.Tensor
                             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.trunk(f)
        mu = self.mu(h)
        log_std = self.log_std(h).clamp(self.LOG_STD_MIN, self.LOG_STD_MAX)
        std = log_std.exp()
        u = mu + std * torch.randn_like(mu)
        a = torch.tanh(u)
        log_prob = (-0.5 * ((u - mu) / std) ** 2 - log_std - 0.5 * torch.log(
            torch.tensor(2 * torch.pi))).sum(-1)
        log_prob = log_prob - torch.log(1 - a.pow(2) + 1e-6).sum(-1)
        return a, log_prob, torch.tanh(mu)


class Critic(nn.Module):
    """``Q(s, a)``: features of the observation concatenated with the action."""

    def __init__(self, task: ReachTask, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.features = ObsFeatures(task)
        self.net = mlp([self.features.dim + task.act_dim, *hidden, 1])

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.from_features(self.features(obs), action)

    def from_features(self, f: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([f, action], dim=-1)).squeeze(-1)


class PolicyGraph(nn.Module):
    """The exported policy: raw observation -> joint targets (rad) within the limits."""

    q_mid: torch.Tensor
    q_half: torch.Tensor

    def __init__(self, actor: nn.Module, task: ReachTask) -> None:
        super().__init__()
        self.actor = actor
        self.register_buffer("q_mid", torch.tensor((task.upper + task.lower) / 2, dtype=torch.float32))
        self.register_buffer("q_half", torch.tensor((task.upper - task.lower) / 2, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        a = self.actor(obs).clamp(-1.0, 1.0)
        return self.q_mid + self.q_half * a
