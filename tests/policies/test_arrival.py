"""The arrival model: where a servo arm settles when commanded (``policies.arrival``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from policies.arrival import (
    FREE_ALWAYS,
    ArrivalError,
    ArrivalModel,
    fit_arrival,
    gravity_features,
    load_arrival,
)
from policies.collision import CollisionModel
from policies.robot import RobotModel, load_robot

DEG = math.radians(1.0)


def true_arrival(name: str) -> ArrivalModel:
    """A known arm: sag on the loaded joints, play on the load's side and with the motion."""
    model = load_robot(name)
    n = model.n_joints
    beta = tuple(tuple(0.05 * (k + 1) * (-1) ** k for k in range(n - j)) for j in range(n))
    return ArrivalModel(robot=name, beta=beta, play=tuple([0.4 * DEG] * n),
                        follow=tuple([0.3 * DEG] * n), bias=tuple([0.1 * DEG] * n),
                        residual_rad=(0.0,) * n, samples=0)


def growing_arrival(name: str, growth: float = 0.64) -> ArrivalModel:
    """``true_arrival``'s arm whose friction stop grows with the load: ``growth`` rad of stop
    per rad of sag on every joint (a real STS3215's is about 0.64)."""
    truth = true_arrival(name)
    return ArrivalModel(**{**truth.__dict__, "follow_load": (growth,) * len(truth.beta)})


def free_arrival(name: str) -> ArrivalModel:
    """A known arm whose light joints sit in their free play: the base and the last joint
    always, the middle ones below a sag of 0.5 deg."""
    truth = true_arrival(name)
    n = len(truth.beta)
    free = (FREE_ALWAYS, *([0.5 * DEG] * (n - 2)), FREE_ALWAYS)
    return ArrivalModel(robot=name, beta=truth.beta, play=tuple([0.6 * DEG] * n),
                        follow=truth.follow, bias=truth.bias, residual_rad=(0.0,) * n,
                        samples=0, free=free)


def probed(name: str, truth: ArrivalModel, count: int, seed: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A probe session on ``truth``'s arm: large moves, each followed by a small one (within
    2 deg, as a policy's corrections); ``(command, settled q, q before)``, each reading where
    the previous step left the link."""
    model = load_robot(name)
    rng = np.random.default_rng(seed)
    big, _ = commands(name, count, seed)
    c = np.repeat(big, 2, axis=0)
    c[1::2] += rng.uniform(-2 * DEG, 2 * DEG, big.shape)
    c = np.clip(c, model.lower, model.upper)
    q = np.empty_like(c)
    p = np.empty_like(c)
    prev = model.home_q.copy()
    for i in range(len(c)):
        p[i] = prev
        q[i] = prev = truth.arrive(model, c[i], prev)
    return c, q, p


def _sag(model: RobotModel, truth: ArrivalModel, c: np.ndarray) -> np.ndarray:
    """``(N, n)``: the size of each joint's sag (rad) at commands ``c``."""
    return np.abs(np.stack([f @ np.asarray(b) for f, b in
                            zip(gravity_features(model, c), truth.beta, strict=True)], -1))


def commands(name: str, count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    model = load_robot(name)
    rng = np.random.default_rng(seed)
    half = math.radians(40.0)
    lo = np.maximum(model.lower, model.home_q - half)
    hi = np.minimum(model.upper, model.home_q + half)
    c = rng.uniform(lo, hi, size=(4 * count, model.n_joints))
    # Clear of the table (the SO-101's shoulder part turns 3.8 mm above it whatever the pose).
    c = c[np.min(CollisionModel(model).table_clearances(c), axis=-1) > 0.003][:count]
    start = np.roll(c, 1, axis=0)
    return c, start


@pytest.mark.parametrize("name", ["arm4", "arm7", "so101"])
def test_the_fit_recovers_a_known_arm(name: str) -> None:
    model = load_robot(name)
    truth = true_arrival(name)
    c, p = commands(name, 300, 1)
    rng = np.random.default_rng(2)
    q = truth.arrive(model, c, p) + rng.normal(0.0, 0.05 * DEG, c.shape)
    fitted = fit_arrival(model, c[:200], q[:200], p[:200])
    err = np.abs(fitted.arrive(model, c[200:], p[200:]) - truth.arrive(model, c[200:], p[200:]))
    raw = np.abs(c[200:] - truth.arrive(model, c[200:], p[200:]))
    assert np.median(raw) > 0.3 * DEG
    assert np.median(err) < 0.05 * DEG
    # A band that does not grow with the load is fitted as one that does not (where the
    # load is large enough to tell).
    loaded = _sag(model, truth, c).mean(axis=0) > 0.5 * DEG
    assert loaded.any()
    assert np.max(np.abs(np.array(fitted.follow_load)[loaded])) < 0.05


@pytest.mark.parametrize("name", ["arm4", "so101"])
def test_the_fit_recovers_a_band_that_grows_with_the_load(name: str) -> None:
    """Steps whose friction stop grows with the load (the stop lifting a load several times
    the one lowering it): the fit finds the growth on the loaded joints and predicts held-out
    steps; a band that cannot grow leaves the difference unexplained."""
    model = load_robot(name)
    truth = growing_arrival(name)
    c, p = commands(name, 300, 1)
    rng = np.random.default_rng(2)
    q = truth.arrive(model, c, p) + rng.normal(0.0, 0.05 * DEG, c.shape)
    fitted = fit_arrival(model, c[:200], q[:200], p[:200])
    # Where the load is large enough to tell (the base carries none).
    loaded = np.flatnonzero(_sag(model, truth, c).mean(axis=0) > 0.5 * DEG)
    assert len(loaded)
    for j in loaded:
        assert fitted.follow_load[j] == pytest.approx(0.64, abs=0.1), j
    held = truth.arrive(model, c[200:], p[200:])
    err = np.abs(fitted.arrive(model, c[200:], p[200:]) - held)
    assert np.median(err) < 0.05 * DEG
    constant = ArrivalModel(**{**fitted.__dict__, "follow_load": (0.0,) * model.n_joints})
    err_constant = np.abs(constant.arrive(model, c[200:], p[200:]) - held)
    assert np.median(err_constant[:, loaded]) > 3 * np.median(err[:, loaded])


@pytest.mark.parametrize("name", ["arm4", "arm7"])
def test_the_fit_recovers_joints_in_their_free_play(name: str) -> None:
    """Where a joint's link stays put on a small reversal (the play operator), the fit finds
    it from probe steps, and predicts held-out ones; the loaded model alone cannot."""
    model = load_robot(name)
    truth = free_arrival(name)
    c, q, p = probed(name, truth, 200, 7)
    rng = np.random.default_rng(8)
    noisy = q + rng.normal(0.0, 0.05 * DEG, q.shape)
    fitted = fit_arrival(model, c[:300], noisy[:300], p[:300])
    assert fitted.free[0] == FREE_ALWAYS and fitted.free[-1] == FREE_ALWAYS
    loaded = ArrivalModel(**{**fitted.__dict__, "free": (0.0,) * model.n_joints})
    err = np.abs(fitted.arrive(model, c[300:], p[300:]) - q[300:])
    assert np.median(err) < 0.05 * DEG
    # The small moves: the loaded model puts the link on a flank it is not on.
    small = slice(301, None, 2)
    err_loaded = np.abs(loaded.arrive(model, c[small], p[small]) - q[small])
    assert np.max(np.median(err_loaded, axis=0)) > 3 * np.max(np.median(err[1::2], axis=0))


def test_a_small_reversal_leaves_a_free_link_where_it_was() -> None:
    model = load_robot("arm4")
    truth = free_arrival("arm4")
    up = model.home_q + 10 * DEG
    q1 = truth.arrive(model, up, model.home_q)
    back = truth.arrive(model, up - 0.5 * DEG, q1)  # within the play: the link stays
    assert back[0] == pytest.approx(q1[0], abs=1e-12)
    further = truth.arrive(model, up + 0.5 * DEG, q1)  # the motor pushes it along
    assert further[0] == pytest.approx(q1[0] + 0.5 * DEG, abs=1e-9)


@pytest.mark.parametrize("name", ["arm4", "so101"])
def test_a_vertical_axis_carries_no_load(name: str) -> None:
    model = load_robot(name)
    c, _ = commands(name, 20, 3)
    f = gravity_features(model, c)
    # The base turns about the vertical: gravity has no torque about it.
    np.testing.assert_allclose(f[0], 0.0, atol=1e-5)  # (so101: 3 urad off in its URDF)
    assert np.all(np.abs(f[1]).max(axis=-1) > 1e-3)


def test_few_distinct_poses_give_modest_terms() -> None:
    """A reach policy repeats its command: 3 poses, 40 times each, must not produce large,
    cancelling coefficients."""
    model = load_robot("arm4")
    truth = true_arrival("arm4")
    c, p = commands("arm4", 3, 4)
    c, p = np.repeat(c, 40, axis=0), np.repeat(p, 40, axis=0)
    fitted = fit_arrival(model, c, truth.arrive(model, c, p), p)
    for j in range(model.n_joints):
        assert abs(fitted.play[j]) < 2 * DEG and abs(fitted.bias[j]) < 2 * DEG
        assert max((abs(b) for b in fitted.beta[j]), default=0.0) < 1.0


@pytest.mark.parametrize("name", ["arm4", "arm7", "so101"])
def test_torch_and_numpy_agree(name: str) -> None:
    model = load_robot(name)
    for truth in (true_arrival(name), free_arrival(name), growing_arrival(name)):
        c, _, p = probed(name, truth, 25, 5)
        got = truth.torch_delta(model)(torch.tensor(c, dtype=torch.float32),
                                       torch.tensor(p, dtype=torch.float32)).numpy()
        np.testing.assert_allclose(got, truth.delta(model, c, p), atol=2e-5)


def test_save_and_load(tmp_path: Path) -> None:
    model = load_robot("arm4")
    truth = true_arrival("arm4")
    truth.save(tmp_path / "a.json")
    assert load_arrival(tmp_path / "a.json", model) == truth
    with pytest.raises(ArrivalError, match="not of 'arm7'"):
        load_arrival(tmp_path / "a.json", load_robot("arm7"))
    free = free_arrival("arm4")
    free.save(tmp_path / "f.json")
    assert load_arrival(tmp_path / "f.json", model) == free
    # A file of the first format (no free play) reads as the loaded model everywhere.
    old = {k: v for k, v in truth.to_dict().items() if k != "free"}
    (tmp_path / "old.json").write_text(json.dumps({**old, "format": "fkdrl-arrival/1"}))
    assert load_arrival(tmp_path / "old.json", model) == truth
    # One of the second format (no growth of the band with the load) reads with none.
    growing = growing_arrival("arm4")
    growing.save(tmp_path / "g.json")
    assert load_arrival(tmp_path / "g.json", model) == growing
    second = {k: v for k, v in free.to_dict().items() if k != "follow_load"}
    (tmp_path / "second.json").write_text(json.dumps({**second, "format": "fkdrl-arrival/2"}))
    assert load_arrival(tmp_path / "second.json", model) == free
    (tmp_path / "b.json").write_text("{}")
    with pytest.raises(ArrivalError, match="fkdrl-arrival/3"):
        load_arrival(tmp_path / "b.json", model)


def test_too_few_steps_are_refused() -> None:
    model = load_robot("arm4")
    c, p = commands("arm4", 5, 6)
    with pytest.raises(ArrivalError, match="too few"):
        fit_arrival(model, c, c, p)
    with pytest.raises(ArrivalError, match=r"\(N, 4\)"):
        fit_arrival(model, c[:, :3], c[:, :3], p[:, :3])


def test_repeated_steps_count_once_and_unexplained_ones_are_left_out() -> None:
    """A timed-out episode repeats one command, its joints held off their arrival by a
    contact: counted once and left out as an outlier, it does not bend the fit."""
    model = load_robot("arm7")
    truth = free_arrival("arm7")
    c, q, p = probed("arm7", truth, 100, 9)
    held = c[0] + 0.1
    stuck = truth.arrive(model, held, q[-1]) + np.radians([0.0, 1.5, 2.5, -2.0, 0, 0, 0])
    C = np.vstack([c[:150], np.tile(held, (40, 1))])
    Q = np.vstack([q[:150], np.tile(stuck, (40, 1))])
    S = np.vstack([p[:150], q[149], np.tile(stuck, (39, 1))])
    fitted = fit_arrival(model, C, Q, S)
    assert fitted.samples == 151
    err = np.abs(fitted.arrive(model, c[150:], p[150:]) - q[150:])
    assert np.median(err) < 0.05 * DEG
