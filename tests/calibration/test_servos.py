"""Servo calibration arithmetic: zero, direction and range, across the encoder wrap."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.servos import (
    ServoCalibrationError,
    calibrate_joint,
    reference_pose,
    unwrap_ticks,
)
from policies.robot import RobotModel, ServoSpec

TPR = 4096
NOMINAL = ServoSpec("elbow", 3, "feetech", "sts3215", TPR, 1, 2048)
LOW, HIGH = math.radians(-135), math.radians(90)


def _ticks(q: np.ndarray, zero: int, direction: int) -> list[int]:
    """What a single-turn encoder reads at joint angles ``q`` (rad)."""
    return [int(v) for v in np.mod(np.rint(zero + direction * q * TPR / (2 * math.pi)), TPR)]


def _record(zero: int, direction: int, q_ref: float = 0.0, lo: float = LOW, hi: float = HIGH):  # type: ignore[no-untyped-def]
    step = math.radians(2.0)
    positive = np.arange(q_ref, q_ref + math.radians(25), step)
    sweep = np.concatenate([np.arange(q_ref, lo, -step), [lo], np.arange(lo, hi, step), [hi],
                            np.arange(hi, q_ref, -step)])
    return (_ticks(np.array([q_ref]), zero, direction)[0], _ticks(positive, zero, direction),
            _ticks(sweep, zero, direction))


def test_unwrap_across_4095_to_0() -> None:
    raw = [4090, 4094, 2, 10, 4093, 4080]
    np.testing.assert_array_equal(unwrap_ticks(raw, TPR), [4090, 4094, 4098, 4106, 4093, 4080])


@pytest.mark.parametrize("zero, direction", [
    pytest.param(2048, 1, id="centred"),
    pytest.param(4090, 1, id="zero-next-to-the-wrap"),
    pytest.param(5, -1, id="reversed-at-the-wrap"),
    pytest.param(1000, -1, id="reversed"),
])
def test_recovers_zero_direction_and_range(zero: int, direction: int) -> None:
    ref, pos, sweep = _record(zero, direction)
    res = calibrate_joint(NOMINAL, LOW, HIGH, 0.0, ref, pos, sweep)
    assert res.spec.zero_ticks == zero and res.spec.direction == direction
    assert res.range_rad[0] == pytest.approx(LOW, abs=1e-3)
    assert res.range_rad[1] == pytest.approx(HIGH, abs=1e-3)
    assert res.warnings == ()
    assert (res.spec.id, res.spec.model) == (NOMINAL.id, NOMINAL.model)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, TPR - 1), st.sampled_from([1, -1]), st.floats(-1.5, 1.0))
def test_property_any_zero_any_reference(zero: int, direction: int, q_ref: float) -> None:
    ref, pos, sweep = _record(zero, direction, q_ref)
    res = calibrate_joint(NOMINAL, LOW, HIGH, q_ref, ref, pos, sweep)
    assert res.spec.direction == direction
    # The zero is where q = 0 reads; rounding of q_ref moves it by at most one tick.
    assert min((res.spec.zero_ticks - zero) % TPR, (zero - res.spec.zero_ticks) % TPR) <= 1


def test_joint_that_stops_short_of_its_limit_warns() -> None:
    ref, pos, sweep = _record(2048, 1, hi=math.radians(60))
    res = calibrate_joint(NOMINAL, LOW, HIGH, 0.0, ref, pos, sweep)
    assert len(res.warnings) == 1 and "upper limit 90.0 deg not reached" in res.warnings[0]


def test_no_motion_in_the_direction_step_is_an_error() -> None:
    ref, _, sweep = _record(2048, 1)
    with pytest.raises(ServoCalibrationError, match="turned only"):
        calibrate_joint(NOMINAL, LOW, HIGH, 0.0, ref, [ref + 3, ref - 2], sweep)


def test_tiny_sweep_is_an_error() -> None:
    ref, pos, _ = _record(2048, 1)
    with pytest.raises(ServoCalibrationError, match="covered only"):
        calibrate_joint(NOMINAL, LOW, HIGH, 0.0, ref, pos, [ref + 10, ref - 10])


def test_potentiometer_servo_range_is_checked() -> None:
    lx = ServoSpec("elbow", 3, "lx", "lx16a", 1500, 1, 500)  # 0..1000 ticks over 240 deg
    q = np.radians(np.arange(-135, 91, 2.0))
    ticks = [int(v) for v in np.rint(100 + q * 1500 / (2 * math.pi))]
    pos = [int(v) for v in np.rint(100 + np.radians(np.arange(0, 25, 2.0)) * 1500 / (2 * math.pi))]
    with pytest.raises(ServoCalibrationError, match="outside the servo's range"):
        calibrate_joint(lx, LOW, HIGH, 0.0, 100, pos, ticks, tick_range=(0, 1000))


def test_reference_pose_is_the_model_zero(arm4: RobotModel) -> None:
    np.testing.assert_array_equal(reference_pose(arm4), np.zeros(4))
