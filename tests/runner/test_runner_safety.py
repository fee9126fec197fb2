"""The safety filter: nothing it lets through violates the limits (hypothesis properties)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.safety import (
    Flag,
    SafetyConfig,
    SafetyError,
    SafetyFilter,
    check_measured_pose,
    default_workspace_margin,
)
from policies.ik import solve_ik
from policies.kinematics import frame_positions
from policies.robot import load_robot
from policies.targets import target_pose_for_block

MODELS = {name: load_robot(name) for name in ("arm4", "arm7")}
FILTERS = {name: SafetyFilter(m, SafetyConfig(), dt=0.01) for name, m in MODELS.items()}

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
moderate = st.floats(min_value=-10.0, max_value=10.0)


def _safe_start(flt: SafetyFilter, fractions: list[float]) -> np.ndarray | None:
    q = flt.lower + np.asarray(fractions) * (flt.upper - flt.lower)
    return q if flt.is_safe(q) else None


@pytest.mark.parametrize("robot", sorted(MODELS))
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_nothing_let_through_violates_limits(robot: str, data: st.DataObject) -> None:
    flt = FILTERS[robot]
    n = flt.model.n_joints
    fractions = data.draw(st.lists(st.floats(0, 1), min_size=n, max_size=n), label="start")
    prev = _safe_start(flt, fractions)
    if prev is None:
        prev = flt.model.home_q
    request = np.array(data.draw(st.lists(st.one_of(any_float, moderate), min_size=n,
                                          max_size=n), label="request"))
    out = flt.filter(request, prev)
    q = out.q
    assert np.all(np.isfinite(q))
    assert np.all(q >= flt.lower - 1e-12) and np.all(q <= flt.upper + 1e-12)
    assert np.all(np.abs(q - prev) <= flt.step_limit + 1e-12)
    assert flt.is_safe(q)
    if out.accepted:
        assert not (out.flags & (Flag.NOT_FINITE | Flag.BELOW_TABLE | Flag.OUTSIDE_WORKSPACE))
    else:
        np.testing.assert_array_equal(q, prev)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.lists(st.floats(-5, 5), min_size=4, max_size=4), min_size=1, max_size=40))
def test_sequences_stay_safe(requests: list[list[float]]) -> None:
    flt = FILTERS["arm4"]
    prev = flt.model.home_q
    for r in requests:
        out = flt.filter(np.array(r), prev)
        assert flt.is_safe(out.q)
        assert np.all(np.abs(out.q - prev) <= flt.step_limit + 1e-12)
        prev = out.q


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_non_finite_rejected_and_previous_held(bad: float) -> None:
    flt = FILTERS["arm4"]
    prev = flt.model.home_q
    req = prev.copy()
    req[2] = bad
    out = flt.filter(req, prev)
    assert not out.accepted and out.flags & Flag.NOT_FINITE
    np.testing.assert_array_equal(out.q, prev)


def test_wrong_shape_rejected() -> None:
    flt = FILTERS["arm4"]
    out = flt.filter(np.zeros(3), flt.model.home_q)
    assert out.flags & Flag.WRONG_SHAPE and not out.accepted


def test_clamp_and_step_limit() -> None:
    flt = FILTERS["arm4"]
    prev = flt.model.home_q
    req = prev + np.array([0.0, 0.0, 0.0, 10.0])
    out = flt.filter(req, prev)
    assert out.accepted
    assert out.flags & Flag.CLAMPED and out.flags & Flag.STEP_LIMITED
    assert out.q[3] == pytest.approx(prev[3] + flt.step_limit[3])


def test_speed_limit_sets_step_at_high_dt() -> None:
    model = MODELS["arm4"]
    flt = SafetyFilter(model, SafetyConfig(max_step=1.0, speed_fraction=0.5), dt=0.02)
    np.testing.assert_allclose(flt.step_limit, 0.5 * model.max_speed * 0.02)


def test_below_table_rejected() -> None:
    model = MODELS["arm4"]
    flt = SafetyFilter(model, SafetyConfig(max_step=10.0, speed_fraction=1.0), dt=10.0)
    prev = model.home_q
    # Shoulder forward and down, elbow and wrist down: the tool goes through the table.
    req = np.radians([0.0, 10.0, -60.0, -90.0])
    assert np.min(frame_positions(model, req)[:, 2]) < 0
    out = flt.filter(req, prev)
    assert out.flags & Flag.BELOW_TABLE and not out.accepted
    np.testing.assert_array_equal(out.q, prev)


def test_outside_workspace_rejected() -> None:
    model = MODELS["arm4"]
    flt = SafetyFilter(model, SafetyConfig(max_step=10.0, speed_fraction=1.0,
                                           workspace_margin=0.02), dt=10.0)
    req = model.home_q.copy()
    req[0] = np.radians(150)  # tool behind the base
    out = flt.filter(req, model.home_q)
    assert out.flags & Flag.OUTSIDE_WORKSPACE and not out.accepted


def test_ramp_steps_within_limit_and_ends_at_target() -> None:
    flt = FILTERS["arm4"]
    a = flt.model.home_q
    b = a + np.array([0.3, -0.2, 0.1, 0.0])
    pts = flt.ramp(a, b)
    np.testing.assert_allclose(pts[-1], b)
    prev = a
    for p in pts:
        assert np.all(np.abs(p - prev) <= flt.step_limit + 1e-12)
        prev = p


def test_measured_pose_checks() -> None:
    flt = FILTERS["arm4"]
    check_measured_pose(flt, flt.model.home_q)
    q = flt.model.home_q.copy()
    q[1] = np.radians(170)
    with pytest.raises(SafetyError, match="shoulder"):
        check_measured_pose(flt, q)
    with pytest.raises(SafetyError, match="finite"):
        check_measured_pose(flt, np.full(4, np.nan))


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="max_step"):
        SafetyConfig(max_step=0)
    with pytest.raises(ValueError, match="workspace_margin"):
        SafetyConfig(workspace_margin=-1)


def test_default_margin_lets_arm7_go_home_from_a_top_down_reach() -> None:
    # A joint-space move from a top-down reach back to arm7's straight-up home swings the tool
    # beyond the workspace rectangle's far edge; the default margin (half the reach for a
    # large arm) admits it, while the tool box still refuses a tool far off to the side.
    model = load_robot("arm7")
    assert default_workspace_margin(load_robot("arm4")) == pytest.approx(0.5 * 0.3315)
    assert default_workspace_margin(model) == pytest.approx(0.5 * 0.9799)
    filt = SafetyFilter(model)
    q_reach = solve_ik(model, target_pose_for_block(model, np.array([0.4, 0.0]), 0.3), model.home_q)
    for s in np.linspace(0.0, 1.0, 41):
        q = (1 - s) * q_reach + s * model.home_q
        assert not filt.pose_violations(q) & Flag.OUTSIDE_WORKSPACE
    side = np.zeros(7)
    side[1] = np.radians(90)  # the arm laid flat at shoulder height (0.78 m long) ...
    side[0] = np.radians(90)  # ... and turned toward y, far beside the rectangle
    assert filt.pose_violations(side) & Flag.OUTSIDE_WORKSPACE


def test_max_speed_caps_the_step_limit() -> None:
    model = MODELS["arm4"]
    flt = SafetyFilter(model, SafetyConfig(max_speed_rad_s=1.0), dt=0.01)
    np.testing.assert_allclose(flt.step_limit, 0.01)  # under 0.8 * 3.14 rad/s and max_step
    prev = model.home_q
    out = flt.filter(prev + 1.0, prev)
    assert np.all(np.abs(out.q - prev) <= 0.01 + 1e-12)


@pytest.mark.parametrize(("field", "value", "expected"), [
    ("max_speed_rad_s", "fast", "a number > 0, or null"),
    ("max_speed_rad_s", 0, "a number > 0, or null"),
    ("speed_fraction", 1.5, "a number > 0 and <= 1"),
    ("limit_margin", float("nan"), "a number >= 0 and <= 1"),
    ("max_step", True, "a number > 0"),
])
def test_config_errors_name_the_field(field: str, value: object, expected: str) -> None:
    with pytest.raises(ValueError) as err:
        SafetyConfig(**{field: value})  # type: ignore[arg-type]
    assert str(err.value) == f"SafetyConfig.{field}: expected {expected}, got {value!r}"
