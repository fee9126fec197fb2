"""Kinematic identification on seeded synthetic data.

A "true" arm is the nominal robot with zero offsets of 1-2 degrees on every joint and D-H length
errors of up to 3 mm (a perturbed copy of the model); its tool poses at random joint angles
within the limits, seen through a slightly wrong observation frame and with 1 mm / 0.5 degree
noise, are what a camera marker would give. The fit must bring the held-out tool position
error under 2 mm, recover every identifiable parameter within a few of its reported standard
uncertainties (and those uncertainties must be calibrated), and refuse data that cannot
determine a parameter, naming it.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from calibration.kinematics_id import (
    MAX_STD_ANGLE,
    IdentificationError,
    IdentificationResult,
    _all_params,
    _tool_jacobian,
    _update_base,
    _with_corrections,
    default_parameters,
    expected_corrections,
    format_identification,
    identify_kinematics,
    write_corrected_robot,
)
from policies.kinematics import fk, matrix_from_rotation_vector, rotation_vector_from_matrix
from policies.robot import DerivedFrom, RobotModel, load_robot, robot_from_dict

ARMS = ["arm4", "arm7"]
NOISE_M = 1e-3
NOISE_RAD = math.radians(0.5)


def perturbed(model: RobotModel, rng: np.random.Generator, *, base_row: bool = True
              ) -> tuple[RobotModel, dict[str, float]]:
    """A "true" arm: every zero offset 1-2 deg off (random sign), every ``a`` of rows 1.., every
    ``d`` and the tool's ``a``, ``d`` up to 3 mm off. ``base_row=False`` leaves joint 1's zero
    and ``dh[0].d`` nominal."""
    n = model.n_joints
    delta: dict[str, float] = {}
    for i in range(n):
        delta[f"dh[{i}].theta"] = math.radians(rng.uniform(1.0, 2.0)) * rng.choice([-1.0, 1.0])
    for i in range(1, n):
        delta[f"dh[{i}].a"] = rng.uniform(-3e-3, 3e-3)
    for i in range(n):
        delta[f"dh[{i}].d"] = rng.uniform(-3e-3, 3e-3)
    delta["tool.a"] = rng.uniform(-3e-3, 3e-3)
    delta["tool.d"] = rng.uniform(-3e-3, 3e-3)
    if not base_row:
        delta["dh[0].theta"] = delta["dh[0].d"] = 0.0
    table = _all_params(model, "known")
    truth = _with_corrections(model, [table[k] for k in delta], np.array(list(delta.values())))
    return truth, delta


def random_base(rng: np.random.Generator) -> np.ndarray:
    """An observation frame a degree and a few millimetres off the base frame."""
    T = np.eye(4)
    T[:3, :3] = matrix_from_rotation_vector(rng.normal(0.0, math.radians(1.0), 3))
    T[:3, 3] = rng.normal(0.0, 4e-3, 3)
    return T


def observe(truth: RobotModel, q: np.ndarray, rng: np.random.Generator, T_obs_base: np.ndarray,
            rotations: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Noisy tool positions (and orientations) of ``truth`` at ``q``, in the observation frame."""
    T = T_obs_base @ fk(truth, q)
    p = T[:, :3, 3] + rng.normal(0.0, NOISE_M, (len(q), 3))
    if not rotations:
        return p, None
    R = matrix_from_rotation_vector(rng.normal(0.0, NOISE_RAD, (len(q), 3))) @ T[:, :3, :3]
    return p, R


def z_scores(result: IdentificationResult, expected: dict[str, float]) -> dict[str, float]:
    return {p.name: (p.correction - expected.get(p.name, 0.0)) / p.std for p in result.parameters}


def synthetic_fit(name: str, seed: int, *, rotations: bool = False, base: str = "estimate",
                  count: int = 300, **kwargs: Any
                  ) -> tuple[RobotModel, RobotModel, dict[str, float], np.ndarray,
                             IdentificationResult]:
    nominal = load_robot(name)
    rng = np.random.default_rng(seed)
    truth, delta = perturbed(nominal, rng)
    T_obs_base = random_base(rng) if base == "estimate" else np.eye(4)
    q = rng.uniform(nominal.lower, nominal.upper, size=(count, nominal.n_joints))
    p, R = observe(truth, q, rng, T_obs_base, rotations)
    result = identify_kinematics(nominal, q, p, rotations=R, base=base, **kwargs)
    return nominal, truth, delta, T_obs_base, result


# --------------------------------------------------------------------------------------------
# The Jacobian
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ARMS)
def test_jacobian_matches_central_differences_of_fk(name: str) -> None:
    nominal = load_robot(name)
    rng = np.random.default_rng(11)
    model, _ = perturbed(nominal, rng)
    T_b = random_base(rng)
    params = list(_all_params(model, "estimate").values())  # every kind, alphas and base too
    q = rng.uniform(model.lower, model.upper, size=(20, model.n_joints))
    T, dp, w = _tool_jacobian(model, T_b, params, q)
    np.testing.assert_allclose(T, T_b @ fk(model, q), atol=1e-15)
    h = 1e-6
    for j, par in enumerate(params):
        Tp = _perturbed_pose(model, T_b, params, j, h, q)
        Tm = _perturbed_pose(model, T_b, params, j, -h, q)
        np.testing.assert_allclose(dp[:, :, j], (Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h),
                                   atol=1e-8, err_msg=par.name)
        w_num = rotation_vector_from_matrix(Tp[:, :3, :3] @ np.swapaxes(Tm[:, :3, :3], 1, 2))
        np.testing.assert_allclose(w[:, :, j], w_num / (2 * h), atol=1e-8, err_msg=par.name)


def _perturbed_pose(model: RobotModel, T_b: np.ndarray, params: list[Any], j: int, h: float,
                    q: np.ndarray) -> np.ndarray:
    """``T_obs_ee`` with parameter ``j`` changed by ``h`` (base: on the left, as the fit does)."""
    par = params[j]
    if par.kind.startswith("base"):
        delta = np.zeros(6)
        delta[par.index + (3 if par.kind == "base_t" else 0)] = h
        return _update_base(T_b, delta) @ fk(model, q)
    step = np.zeros(len(params))
    step[j] = h
    out: np.ndarray = T_b @ fk(_with_corrections(model, params, step), q)
    return out


# --------------------------------------------------------------------------------------------
# The default parameter sets (documented in the module docstring)
# --------------------------------------------------------------------------------------------

_BASE = ["base.rx", "base.ry", "base.rz", "base.x", "base.y", "base.z"]


def _rows(kind: str, rows: range) -> list[str]:
    return [f"dh[{i}].{kind}" for i in rows]


DEFAULTS = {
    ("arm4", False, "estimate"): (
        _BASE + _rows("theta", range(1, 4)) + _rows("a", range(1, 4)) + ["dh[1].d", "tool.a"],
        {"dh[0].theta": "base.rz", "dh[0].d": "base.z", "dh[2].d": "dh[1].d",
         "dh[3].d": "dh[1].d", "tool.d": "dh[1].d", "tool.theta": "orientations"}),
    ("arm4", True, "estimate"): (
        _BASE + _rows("theta", range(1, 4)) + _rows("a", range(1, 4))
        + ["dh[1].d", "tool.a", "tool.theta"],
        {"dh[0].theta": "base.rz", "dh[0].d": "base.z", "dh[2].d": "dh[1].d",
         "dh[3].d": "dh[1].d", "tool.d": "dh[1].d"}),
    ("arm4", False, "known"): (
        _rows("theta", range(4)) + _rows("a", range(1, 4)) + ["dh[0].d", "dh[1].d", "tool.a"],
        {"dh[2].d": "dh[1].d", "dh[3].d": "dh[1].d", "tool.d": "dh[1].d",
         "tool.theta": "orientations"}),
    ("arm7", False, "estimate"): (
        _BASE + _rows("theta", range(1, 6)) + _rows("a", range(1, 6)) + _rows("d", range(1, 7))
        + ["tool.a"],
        {"dh[0].theta": "base.rz", "dh[0].d": "base.z", "dh[6].theta": "orientations",
         "dh[6].a": "dh[5].theta", "tool.d": "dh[6].d", "tool.theta": "orientations"}),
    ("arm7", True, "estimate"): (
        _BASE + _rows("theta", range(1, 7)) + _rows("a", range(1, 7)) + _rows("d", range(1, 7))
        + ["tool.a"],
        {"dh[0].theta": "base.rz", "dh[0].d": "base.z", "tool.d": "dh[6].d",
         "tool.theta": "dh[6].theta"}),
    ("arm7", True, "known"): (
        _rows("theta", range(7)) + _rows("a", range(1, 7)) + _rows("d", range(7)) + ["tool.a"],
        {"tool.d": "dh[6].d", "tool.theta": "dh[6].theta"}),
}


@pytest.mark.parametrize(("name", "rotations", "base"), list(DEFAULTS),
                         ids=[f"{n}-{'poses' if r else 'positions'}-{b}" for n, r, b in DEFAULTS])
def test_default_parameters_are_the_documented_sets(name: str, rotations: bool, base: str) -> None:
    kept, excluded = default_parameters(load_robot(name), with_rotations=rotations, base=base)
    want_kept, want_excluded = DEFAULTS[(name, rotations, base)]
    assert kept == want_kept
    assert {e.name for e in excluded} == set(want_excluded)
    for e in excluded:
        # the note says what stands in for it (or that it needs orientations)
        assert want_excluded[e.name] in e.reason, (e.name, e.reason)


# --------------------------------------------------------------------------------------------
# Recovery on synthetic arms
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rotations", [False, True], ids=["positions", "poses"])
@pytest.mark.parametrize("name", ARMS)
def test_identification_corrects_the_model(name: str, rotations: bool) -> None:
    nominal, truth, delta, T_obs_base, result = synthetic_fit(name, 1, rotations=rotations)
    rng = np.random.default_rng(99)
    q_held = rng.uniform(nominal.lower, nominal.upper, size=(500, nominal.n_joints))
    true_p = (T_obs_base @ fk(truth, q_held))[:, :3, 3]
    before_mm = np.linalg.norm(fk(nominal, q_held)[:, :3, 3] - true_p, axis=1) * 1e3
    after_mm = np.linalg.norm(result.predict(q_held)[:, :3, 3] - true_p, axis=1) * 1e3
    print(f"{name} {'poses' if rotations else 'positions'}: held-out tool position error "
          f"median {np.median(before_mm):.2f} -> {np.median(after_mm):.3f} mm, p95 "
          f"{np.percentile(before_mm, 95):.2f} -> {np.percentile(after_mm, 95):.3f} mm")
    assert np.median(before_mm) > 5.0  # the injected errors matter ...
    assert np.median(after_mm) < 2.0  # ... and the fit removes them
    assert np.percentile(after_mm, 95) < 2.0
    # over the samples: down to the observation noise (|N(0, 1 mm^2 I_3)| has median 1.54 mm)
    assert result.residual_before.median_mm > 5.0
    assert 1.2 < result.residual_after.median_mm < 1.9
    assert 0.85 < result.sigma0 < 1.15
    z = z_scores(result, expected_corrections(result, delta, T_obs_base))
    worst = max(z, key=lambda k: abs(z[k]))
    assert abs(z[worst]) < 4.0, (worst, z[worst])
    assert result.condition_number < 100.0


@pytest.mark.parametrize("name", ARMS)
def test_known_base_estimates_joint_one_directly(name: str) -> None:
    _, _, delta, T_obs_base, result = synthetic_fit(name, 2, base="known")
    np.testing.assert_array_equal(result.T_obs_base, np.eye(4))
    offset = result.parameter("dh[0].theta")
    assert abs(offset.correction - delta["dh[0].theta"]) < 4.0 * offset.std
    assert offset.std < math.radians(0.1)
    z = z_scores(result, expected_corrections(result, delta, T_obs_base))
    assert max(abs(v) for v in z.values()) < 4.0


@pytest.mark.parametrize("name", ARMS)
def test_reported_uncertainty_is_calibrated(name: str) -> None:
    """Over ten independent arms and recordings, (estimate - truth) / std must look standard
    normal: RMS about 1 and about 95 % within 2."""
    zs: list[float] = []
    for seed in range(10):
        _, _, delta, T_obs_base, result = synthetic_fit(name, 100 + seed, count=200)
        zs += list(z_scores(result, expected_corrections(result, delta, T_obs_base)).values())
    z = np.array(zs)
    rms, within2 = float(np.sqrt(np.mean(z**2))), float(np.mean(np.abs(z) < 2.0))
    print(f"{name}: {z.size} z-scores, RMS {rms:.3f}, {100 * within2:.1f}% within 2")
    assert 0.85 < rms < 1.15
    assert 0.90 < within2 < 0.99


def test_sigma0_reports_noise_larger_than_assumed() -> None:
    """With 2 mm noise but the default a-priori 1 mm, sigma0 says so and the uncertainties grow
    with it (they stay calibrated)."""
    nominal = load_robot("arm4")
    rng = np.random.default_rng(7)
    truth, delta = perturbed(nominal, rng)
    q = rng.uniform(nominal.lower, nominal.upper, size=(400, 4))
    p = fk(truth, q)[:, :3, 3] + rng.normal(0.0, 2e-3, (400, 3))
    loud = identify_kinematics(nominal, q, p, base="known")
    assert 1.8 < loud.sigma0 < 2.2
    p1 = fk(truth, q)[:, :3, 3] + rng.normal(0.0, 1e-3, (400, 3))
    quiet = identify_kinematics(nominal, q, p1, base="known")
    ratio = loud.parameter("dh[2].theta").std / quiet.parameter("dh[2].theta").std
    assert 1.7 < ratio < 2.3
    z = z_scores(loud, expected_corrections(loud, delta, np.eye(4)))
    assert max(abs(v) for v in z.values()) < 4.0


def test_corrected_camera_extrinsics() -> None:
    """Observations through a wrong ``T_base_cam``: the base estimate turns it into the true one."""
    nominal = load_robot("arm4")
    rng = np.random.default_rng(5)
    truth, _ = perturbed(nominal, rng, base_row=False)
    T_base_cam_true = np.eye(4)
    T_base_cam_true[:3, :3] = matrix_from_rotation_vector([2.2, -0.1, 0.3])
    T_base_cam_true[:3, 3] = [0.45, 0.05, 0.40]
    T_base_cam_stored = random_base(rng) @ T_base_cam_true  # what the calibration file holds
    q = rng.uniform(nominal.lower, nominal.upper, size=(300, 4))
    p_cam = (np.linalg.inv(T_base_cam_true) @ fk(truth, q))[:, :3, 3]
    p_obs = p_cam @ T_base_cam_stored[:3, :3].T + T_base_cam_stored[:3, 3]
    p_obs += rng.normal(0.0, NOISE_M, p_obs.shape)
    result = identify_kinematics(nominal, q, p_obs)
    T = result.corrected_T_base_cam(T_base_cam_stored)
    angle = np.linalg.norm(rotation_vector_from_matrix(T[:3, :3] @ T_base_cam_true[:3, :3].T))
    assert math.degrees(float(angle)) < 0.1
    assert np.linalg.norm(T[:3, 3] - T_base_cam_true[:3, 3]) < 0.5e-3


def test_zero_weight_drops_a_sample_and_missing_orientations_are_nan() -> None:
    nominal = load_robot("arm4")
    rng = np.random.default_rng(3)
    truth, _ = perturbed(nominal, rng)
    q = rng.uniform(nominal.lower, nominal.upper, size=(200, 4))
    p, R = observe(truth, q, rng, np.eye(4), rotations=True)
    assert R is not None
    R[::2] = np.nan  # every other sample has no orientation
    p_bad = p.copy()
    p_bad[0] += [0.05, 0.0, 0.0]  # a misdetection, 5 cm off
    weights = np.ones(200)
    weights[0] = 0.0
    dropped = identify_kinematics(nominal, q, p_bad, rotations=R, weights=weights)
    without = identify_kinematics(nominal, q[1:], p[1:], rotations=R[1:])
    assert dropped.samples == 199 and dropped.rotation_samples == 100
    for a, b in zip(dropped.parameters, without.parameters, strict=True):
        assert a.name == b.name
        assert a.correction == pytest.approx(b.correction, abs=1e-9)
    assert "tool.theta" in [p_.name for p_ in dropped.parameters]  # orientations seen
    kept_outlier = identify_kinematics(nominal, q, p_bad, rotations=R)
    assert kept_outlier.sigma0 > 1.5 * dropped.sigma0


# --------------------------------------------------------------------------------------------
# Refusals
# --------------------------------------------------------------------------------------------


def _recording(name: str, count: int, seed: int = 4) -> tuple[RobotModel, np.ndarray, np.ndarray]:
    model = load_robot(name)
    rng = np.random.default_rng(seed)
    q = rng.uniform(model.lower, model.upper, size=(count, model.n_joints))
    truth, _ = perturbed(model, rng)
    return model, q, fk(truth, q)[:, :3, 3]


def test_joint_held_fixed_is_refused_naming_its_parameters() -> None:
    model, q, _ = _recording("arm4", 300)
    q[:, 2] = 0.3  # the elbow never moves
    p = fk(model, q)[:, :3, 3]
    with pytest.raises(IdentificationError) as info:
        identify_kinematics(model, q, p)
    err = info.value
    print(err)
    assert "dh[2].theta" in err.parameters  # the elbow's zero offset ...
    assert "dh[2].theta" in str(err)
    assert any("move joint 3 'elbow' over a wider range" in h for h in err.hints)  # ... and why


def test_joint_held_fixed_is_refused_arm7() -> None:
    model, q, _ = _recording("arm7", 300)
    q[:, 3] = -0.4  # joint 4 never moves
    with pytest.raises(IdentificationError) as info:
        identify_kinematics(model, q, fk(model, q)[:, :3, 3])
    err = info.value
    assert err.parameters
    # every named parameter sits next to joint 4: rows 2..4 (the links around the elbow)
    assert all(nm.split(".")[0] in ("dh[2]", "dh[3]", "dh[4]") for nm in err.parameters), err
    assert any("joint 4 'joint4'" in h for h in err.hints)


def test_joint_moved_too_little_is_refused_by_its_uncertainty() -> None:
    model, q, _ = _recording("arm4", 300)
    q[:, 2] = 0.3 + np.random.default_rng(0).uniform(-0.5, 0.5, 300) * math.radians(10.0)
    rng = np.random.default_rng(1)
    p = fk(model, q)[:, :3, 3] + rng.normal(0.0, NOISE_M, (300, 3))
    with pytest.raises(IdentificationError, match=r"determine dh\[2\]\.theta only to ±1\.\d+ deg"
                       ) as info:
        identify_kinematics(model, q, p)
    assert info.value.parameters[0] == "dh[2].theta"
    assert any("joint 3 'elbow'" in h for h in info.value.hints)
    # the same recording with the elbow swept over its range is accepted
    q[:, 2] = np.random.default_rng(2).uniform(model.lower[2], model.upper[2], 300)
    ok = identify_kinematics(model, q, fk(model, q)[:, :3, 3] + rng.normal(0.0, NOISE_M, (300, 3)))
    assert ok.parameter("dh[2].theta").std < MAX_STD_ANGLE


def test_too_few_samples_are_refused() -> None:
    model, q, _ = _recording("arm4", 5)
    with pytest.raises(IdentificationError, match=r"5 samples for 14 parameters .* at least 42"):
        identify_kinematics(model, q, fk(model, q)[:, :3, 3])
    model7, q7, _ = _recording("arm7", 5)
    with pytest.raises(IdentificationError, match="rank-deficient") as info:
        identify_kinematics(model7, q7, fk(model7, q7)[:, :3, 3])
    assert "dh[1].theta" in info.value.parameters
    assert any("5 give 15 equations for 23 parameters" in h for h in info.value.hints)


def test_structurally_unidentifiable_parameter_is_named_with_its_reason() -> None:
    model, q, _ = _recording("arm4", 300)
    p = fk(model, q)[:, :3, 3]
    names = ["base.rz", "dh[0].theta", "dh[1].theta", "dh[2].theta", "dh[3].theta"]
    with pytest.raises(IdentificationError) as info:
        identify_kinematics(model, q, p, params=names)
    assert set(info.value.parameters) == {"base.rz", "dh[0].theta"}
    assert any("dh[0].theta" in h and "base.rz" in h and "leave it out of params" in h
               for h in info.value.hints)
    with pytest.raises(IdentificationError, match=r"cannot identify tool\.theta"):
        identify_kinematics(model, q, p, params=["dh[1].theta", "tool.theta"], base="known")


def test_explicit_parameters_are_fitted() -> None:
    """Only the zero offsets, base known: a servo-horn-only correction."""
    model = load_robot("arm4")
    rng = np.random.default_rng(8)
    offsets = np.radians([1.5, -1.2, 1.8, -1.1])
    table = _all_params(model, "known")
    names = [f"dh[{i}].theta" for i in range(4)]
    truth = _with_corrections(model, [table[k] for k in names], offsets)
    q = rng.uniform(model.lower, model.upper, size=(150, 4))
    p = fk(truth, q)[:, :3, 3] + rng.normal(0.0, NOISE_M, (150, 3))
    result = identify_kinematics(model, q, p, params=names, base="known")
    assert [x.name for x in result.parameters] == names
    assert result.excluded == ()
    for est, true in zip(result.parameters, offsets, strict=True):
        assert abs(est.correction - true) < 4.0 * est.std


@pytest.mark.parametrize(
    ("change", "message"),
    [
        pytest.param(lambda a: a.update(q=a["q"][:, :3]), r"q must have shape \(N, 4\)",
                     id="q-shape"),
        pytest.param(lambda a: a.update(q=np.degrees(a["q"])),
                     r"q\[\d+\]\[\d\] = .* is not an angle in radians", id="degrees"),
        pytest.param(lambda a: a["observed"].__setitem__((7, 1), np.nan),
                     r"observed\[7\] is not finite", id="nan"),
        pytest.param(lambda a: a.update(observed=a["observed"] * 1e3),
                     r"\d+ mm \(median\) from the positions robot 'arm4' predicts.* in metres",
                     id="millimetres"),
        pytest.param(lambda a: a.update(observed=a["observed"][:10]),
                     r"observed positions must have shape \(60, 3\)", id="observed-shape"),
        pytest.param(lambda a: a.update(params=["dh[1].theta", "dh[9].a"]),
                     r"unknown parameter 'dh\[9\]\.a'", id="unknown-param"),
        pytest.param(lambda a: a.update(params=["base.x"], base="known"),
                     r"unknown parameter 'base\.x' .*need base='estimate'", id="base-param-known"),
        pytest.param(lambda a: a.update(params="dh[1].theta"), r"list of parameter names",
                     id="params-string"),
        pytest.param(lambda a: a.update(base="fixed"), r"base is 'fixed'", id="base-mode"),
        pytest.param(lambda a: a.update(weights=-np.ones(60)), r"weights\[0\] = -1.0 must be",
                     id="negative-weight"),
        pytest.param(lambda a: a.update(rotations=np.ones((60, 3, 3))),
                     r"rotations\[0\] is not a rotation matrix", id="not-rotation"),
        pytest.param(lambda a: a.update(sigma_position=0.0), r"sigma_position must be a positive number",
                     id="sigma"),
    ],
)
def test_bad_input_is_refused_naming_the_value(change: Any, message: str) -> None:
    model, q, p = _recording("arm4", 60)
    args: dict[str, Any] = {"q": q, "observed": p.copy()}
    change(args)
    q_arg, p_arg = args.pop("q"), args.pop("observed")
    with pytest.raises(IdentificationError, match=message):
        identify_kinematics(model, q_arg, p_arg, **args)


# --------------------------------------------------------------------------------------------
# The corrected robot file and the summary
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ARMS)
def test_written_robot_round_trips(name: str, tmp_path: Path) -> None:
    nominal, _, _, _, result = synthetic_fit(name, 1, rotations=True)
    path = tmp_path / "robots" / f"{name}-corrected.yaml"
    loaded = write_corrected_robot(result, path, derived_from="runs/reach-2025-06-01",
                                   date="2025-06-01")
    assert loaded == load_robot(path)
    q = np.random.default_rng(0).uniform(nominal.lower, nominal.upper, (300, nominal.n_joints))
    np.testing.assert_array_equal(fk(loaded, q), fk(result.model, q))
    assert np.max(np.abs(fk(loaded, q) - fk(nominal, q))) > 1e-3  # it is corrected
    # same name, its own hash, the source recorded
    text = path.read_text(encoding="utf-8")
    assert loaded.name == nominal.name
    assert loaded.sha256 == hashlib.sha256(text.encode()).hexdigest() != nominal.sha256
    assert loaded.derived_from == DerivedFrom(nominal.name, nominal.sha256)
    assert result.model.derived_from == DerivedFrom(nominal.name, nominal.sha256)
    doc = yaml.safe_load(text)
    assert doc["derived_from"]["samples"] == 300
    assert doc["derived_from"]["date"] == "2025-06-01"
    assert doc["derived_from"]["data"] == "runs/reach-2025-06-01"
    after = doc["derived_from"]["residual_mm"]["after"]["median"]
    assert after == pytest.approx(result.residual_after.median_mm, abs=1e-4)
    assert f"sha256 {nominal.sha256[:12]}" in loaded.description
    # everything but the kinematics is the nominal robot's
    for attr in ("joints", "home", "workspace", "target", "servos", "geometry", "block_size",
                 "table_height"):
        assert _close(getattr(loaded, attr), getattr(nominal, attr)), attr
    # corrections land where the fit put them
    offset = result.parameter("dh[2].theta")
    assert loaded.dh[2].theta == pytest.approx(nominal.dh[2].theta + offset.correction, abs=1e-12)


def _close(a: Any, b: Any) -> bool:
    """Dataclass trees equal up to the degree <-> radian round trip of the file (1 ulp)."""
    if isinstance(a, float):
        return math.isclose(a, b, rel_tol=1e-14, abs_tol=1e-15)
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if hasattr(a, "__dataclass_fields__"):
        return all(_close(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return bool(a == b)


def test_a_policy_and_a_calibration_hold_for_the_corrected_robot(tmp_path: Path) -> None:
    """A corrected file is the same arm: the shipped arm4 policy and a calibration made for the
    nominal file load with it (its ``derived_from`` names the nominal file's sha256), while a
    robot file that merely shares the name is still refused; a file corrected again keeps
    naming the original."""
    from calibration.store import Calibration, check_matches
    from policies.onnx_policy import OnnxPolicy, PolicyLoadError, shipped_policy_path

    nominal = load_robot("arm4")
    _, _, _, _, result = synthetic_fit("arm4", 1)
    corrected = write_corrected_robot(result, tmp_path / "arm4.yaml", derived_from="synthetic")
    assert corrected.sha256 != nominal.sha256 and corrected.is_or_corrects(nominal.sha256)
    OnnxPolicy.load(shipped_policy_path("arm4"), corrected)
    assert not check_matches(Calibration.empty(nominal), corrected).warnings
    edited = tmp_path / "edited.yaml"
    text = (tmp_path / "arm4.yaml").read_text()
    edited.write_text(text[:text.index("derived_from:")])
    stranger = load_robot(edited)
    with pytest.raises(PolicyLoadError, match="sha256"):
        OnnxPolicy.load(shipped_policy_path("arm4"), stranger)
    assert check_matches(Calibration.empty(nominal), stranger).warnings
    rng = np.random.default_rng(3)
    q = rng.uniform(nominal.lower, nominal.upper, size=(100, 4))
    again = identify_kinematics(corrected, q, fk(corrected, q)[:, :3, 3])
    twice = write_corrected_robot(again, tmp_path / "arm4-2.yaml", derived_from="synthetic")
    assert twice.derived_from is not None and twice.derived_from.sha256 == nominal.sha256


def test_write_refuses_a_source_without_a_hash(tmp_path: Path) -> None:
    nominal = load_robot("arm4")
    text = (Path(__file__).parents[2] / "policies" / "robots" / "arm4.yaml").read_text()
    unhashed = robot_from_dict(yaml.safe_load(text))  # no file, no sha256
    rng = np.random.default_rng(2)
    q = rng.uniform(nominal.lower, nominal.upper, size=(100, 4))
    result = identify_kinematics(unhashed, q, fk(nominal, q)[:, :3, 3]
                                 + rng.normal(0.0, NOISE_M, (100, 3)))
    with pytest.raises(IdentificationError, match="has no file hash"):
        write_corrected_robot(result, tmp_path / "x.yaml", derived_from="synthetic")
    _, _, _, _, good = synthetic_fit("arm4", 1)
    with pytest.raises(IdentificationError, match="not an ISO date"):
        write_corrected_robot(good, tmp_path / "x.yaml", derived_from="synthetic", date="1/6/25")


def test_format_identification_lists_residuals_and_every_parameter() -> None:
    _, _, _, _, result = synthetic_fit("arm4", 1, rotations=True)
    text = format_identification(result)
    print(text)
    assert "300 samples (positions and orientations), base frame estimated" in text
    assert f"{result.residual_before.median_mm:7.2f}" in text
    assert f"{result.residual_after.p95_mm:7.2f}" in text
    lines = text.splitlines()
    for p in result.parameters:
        scale, unit = (1e3, "mm") if p.unit == "m" else (180.0 / math.pi, "deg")
        line = next(ln for ln in lines if ln.strip().startswith(p.name + " "))
        assert f"{p.correction * scale:+.3f} ± {p.std * scale:.3f} {unit}" in " ".join(line.split())
    for e in result.excluded:
        assert any(ln.strip().startswith(e.name) for ln in lines)
