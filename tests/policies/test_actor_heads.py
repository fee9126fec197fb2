"""Several actor heads chosen by the forward kinematics (``--set heads=K``): the chosen head is
the one that reaches the goal best, only it gets the gradient of the chosen action, ties go to
the earlier head, and the ONNX graph chooses as torch does (a run with heads trains and
resumes: ``test_algos.py``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from policies.algos.config import ConfigError, build_config
from policies.algos.networks import Actor, PolicyGraph
from policies.export import export_policy, parity_observations
from policies.onnx_policy import OnnxPolicy
from policies.robot import load_robot
from policies.task import ReachTask, StepSemantics

ARM7 = ReachTask(load_robot("arm7"))


def _obs(task: ReachTask, count: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.as_tensor(task.observation(task.sample_start(rng, count),
                                            task.sample_targets(rng, count)), dtype=torch.float32)


def test_the_head_that_reaches_the_goal_best_is_chosen() -> None:
    torch.manual_seed(0)
    actor = Actor(ARM7, (32, 32), heads=3)
    rng = np.random.default_rng(0)
    # Per goal, one head (a different one for different goals) holds joints that reach it.
    q_goal = rng.uniform(ARM7.lower, ARM7.upper, size=(64, 7))
    obs = torch.as_tensor(ARM7.observation(ARM7.sample_start(rng, 64), ARM7.tool_pose(q_goal)),
                          dtype=torch.float32)
    heads = rng.uniform(-1, 1, size=(64, 3, 7))
    right = rng.integers(0, 3, size=64)
    heads[np.arange(64), right] = ARM7.action_from_joints(q_goal)
    with torch.no_grad():
        chosen = actor.select(obs, torch.as_tensor(heads, dtype=torch.float32)).numpy()
        assert np.allclose(chosen, heads[np.arange(64), right], atol=1e-6)
        # The actor's own action is its best head's, by the same score.
        each = actor.all_heads(actor.features(obs))
        cost = torch.stack([actor.score(obs, actor.q_mid + actor.q_half * each[:, k])
                            for k in range(3)], dim=-1)
        assert torch.equal(actor(obs), each[torch.arange(64), cost.argmin(-1)])


def test_only_the_chosen_head_gets_the_gradient() -> None:
    torch.manual_seed(1)
    actor = Actor(ARM7, (16,), heads=2)
    obs = _obs(ARM7, 1)
    with torch.no_grad():
        each = actor.all_heads(actor.features(obs))[0]
        k = int(torch.stack([actor.score(obs[0], actor.q_mid + actor.q_half * each[j])
                             for j in range(2)]).argmin())
    actor(obs).sum().backward()
    grads = [net[-1].weight.grad for net in actor.nets]
    assert grads[k] is not None and float(grads[k].abs().sum()) > 0
    other = grads[1 - k]
    assert other is None or float(other.abs().sum()) == 0.0


def test_equal_heads_go_to_the_first_in_torch_and_in_onnx(tmp_path: Path) -> None:
    torch.manual_seed(2)
    actor = Actor(ARM7, (16,), heads=3).eval()
    with torch.no_grad():
        actor.nets[1].load_state_dict(actor.nets[0].state_dict())
        actor.nets[2].load_state_dict(actor.nets[0].state_dict())
        for p in actor.nets[1].parameters():  # head 1 differs; heads 0 and 2 tie exactly
            p.add_(0.3)
    out = tmp_path / "heads.onnx"
    export_policy(actor, ARM7, out, algorithm="fkg-td3", run_id="test-run", env="fk",
                  step=StepSemantics(), versions={"test": "1"}, parity_samples=2_000)
    obs = parity_observations(ARM7, 2_000, seed=3)
    with torch.no_grad():
        o = torch.as_tensor(obs, dtype=torch.float32)
        each = actor.all_heads(actor.features(o))
        ref = PolicyGraph(actor, ARM7)(o).numpy()
        first = actor.q_mid + actor.q_half * each[:, 0]
    not_head_1 = ~np.all(np.isclose(ref, (actor.q_mid + actor.q_half * each[:, 1]).numpy()), axis=1)
    assert not_head_1.any()
    assert np.allclose(ref[not_head_1], first.numpy()[not_head_1])  # never head 2
    got = OnnxPolicy.load(out, ARM7.model).act_batch(obs)
    assert np.max(np.abs(got - ref)) < 1e-5


@pytest.mark.parametrize(("algo", "heads", "why"), [
    ("fkg-sac", 2, "fkg-ddpg or fkg-td3"), ("td3", 2, "fkg-ddpg or fkg-td3"),
    ("fkg-td3", 0, "at least 1")])
def test_heads_are_refused_where_they_do_not_apply(algo: str, heads: int, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        build_config(robot=ARM7.model, algo=algo, preset="fast", overrides=[f"heads={heads}"])



def test_parity_accepts_the_other_head_only_where_the_two_score_alike(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Where two heads reach the goal alike (within float32 rounding), onnxruntime may choose
    the other one: the export's parity check accepts that head's action there, and nowhere
    else (the regression: an export refused at 4.6e-2 rad on a newly fine-tuned policy)."""
    from policies.export import HEAD_TIE_TOL, ExportError, parity

    torch.manual_seed(3)
    task = ReachTask(load_robot("arm4"))
    actor = Actor(task, (16,), heads=2).eval()
    graph = PolicyGraph(actor, task).eval()
    obs = parity_observations(task, 8)
    o = torch.as_tensor(obs, dtype=torch.float32)
    with torch.no_grad():
        ref = graph(o).numpy().astype(np.float64)
        heads = actor.all_heads(actor.features(o))
        costs = actor.head_costs(o, heads)
        q = (actor.q_mid + actor.q_half * heads).numpy().astype(np.float64)
    chosen = costs.argmin(-1).numpy()
    got = ref.copy()
    got[5] = q[5, 1 - chosen[5]]  # sample 5: onnxruntime chose the other head
    assert np.max(np.abs(got[5] - ref[5])) > 1e-3
    real = actor.head_costs

    def scored(gap: float):  # sample 5's two heads score `gap` apart
        def fake(obs_: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            c = real(obs_, actions).clone()
            if len(c) == len(obs):
                c[5, 1 - chosen[5]] = c[5, chosen[5]] + gap
            else:  # the parity check rescores only the observations that differ
                c[0, 1 - chosen[5]] = c[0, chosen[5]] + gap
            return c
        return fake

    monkeypatch.setattr(actor, "head_costs", scored(HEAD_TIE_TOL / 10))
    diff, ties = parity(graph, obs, ref, got)
    assert ties == 1 and diff < 1e-6
    monkeypatch.setattr(actor, "head_costs", scored(HEAD_TIE_TOL * 10))
    with pytest.raises(ExportError, match=r"parity check failed: .* at 1 of 8 observations, "
                                          r"the worst number 5"):
        parity(graph, obs, ref, got)
    got[5] += 0.01  # not any head's action: refused even where the heads tie
    monkeypatch.setattr(actor, "head_costs", scored(0.0))
    with pytest.raises(ExportError, match="parity check failed"):
        parity(graph, obs, ref, got)
