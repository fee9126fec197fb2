"""Joint radians <-> servo ticks: zero offset, direction, resolution and the encoder wrap;
and the bus configuration's timing math."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.bus import BusConfig
from hil.joint_map import JointMap, merge_servo_map
from policies.robot import ServoSpec, load_robot

ARM4 = load_robot("arm4")


def _map(zero: int, direction: int, tpr: int = 4096, lower: float = -2.0, upper: float = 2.0,
         tick_range: tuple[int, int] | None = None) -> JointMap:
    spec = ServoSpec("j", 1, "feetech", "sts3215", tpr, direction, zero)
    return JointMap((spec,), (tick_range or (0, tpr - 1),), ((lower + upper) / 2,))


@settings(max_examples=300, deadline=None)
@given(zero=st.integers(0, 4095), direction=st.sampled_from([1, -1]),
       q=st.floats(-2.5, 2.5), center=st.floats(-0.5, 0.5))
def test_round_trip_within_half_a_tick(zero: int, direction: int, q: float, center: float) -> None:
    jm = _map(zero, direction, lower=center - 2.6, upper=center + 2.6)
    t = jm.ticks_from_radians([q])
    assert 0 <= t[0] <= 4095
    back = jm.radians_from_ticks(t)[0]
    assert abs(back - q) <= math.pi / 4096 + 1e-12


def test_readings_unwrap_across_the_encoder_wrap() -> None:
    jm = _map(zero=10, direction=1)
    # 30 ticks below the zero is past tick 0: the servo reports 4076.
    t = jm.ticks_from_radians([-30 * 2 * math.pi / 4096])
    assert t[0] == 4076
    assert jm.radians_from_ticks(t)[0] == pytest.approx(-30 * 2 * math.pi / 4096)
    # A sweep across the wrap reads continuously.
    q = np.linspace(-0.3, 0.3, 61)
    back = np.array([jm.radians_from_ticks(jm.ticks_from_radians([v]))[0] for v in q])
    assert np.all(np.diff(back) > 0)


def test_direction_and_zero() -> None:
    jm = _map(zero=2048, direction=-1)
    assert jm.ticks_from_radians([math.pi / 2])[0] == 2048 - 1024
    assert jm.radians_from_ticks([3072])[0] == pytest.approx(-math.pi / 2)


def test_unwrap_centre_follows_the_joint_range() -> None:
    # A joint living at 150..210 degrees around a zero at 0 ticks: ticks near 2048 mean
    # +180 degrees, not -180.
    jm = _map(zero=0, direction=1, lower=math.radians(150), upper=math.radians(210))
    assert jm.radians_from_ticks([2100])[0] == pytest.approx(2100 * 2 * math.pi / 4096)
    assert jm.radians_from_ticks([1990])[0] == pytest.approx(1990 * 2 * math.pi / 4096)


def test_servos_that_cannot_wrap_are_clipped() -> None:
    jm = _map(zero=500, direction=1, tpr=1500, tick_range=(0, 1000))
    assert jm.ticks_from_radians([10.0])[0] == 1000
    assert jm.ticks_from_radians([-10.0])[0] == 0
    assert jm.radians_from_ticks([500 + 375])[0] == pytest.approx(math.pi / 2)


def test_bad_angles_are_refused() -> None:
    jm = JointMap.for_model(ARM4)
    with pytest.raises(ValueError, match="4 joint angles"):
        jm.ticks_from_radians([0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        jm.ticks_from_radians([0.0, math.nan, 0.0, 0.0])


def test_overrides_merge_by_joint_name() -> None:
    s = ARM4.servos[2]
    override = ServoSpec(s.joint, 12, s.family, s.model, s.ticks_per_rev, -1, 1000)
    merged = merge_servo_map(ARM4, [override])
    assert [m.id for m in merged] == [1, 2, 12, 4]
    assert merged[2].direction == -1 and merged[2].zero_ticks == 1000
    bad = ServoSpec("nose", 9, s.family, s.model, s.ticks_per_rev, 1, 0)
    with pytest.raises(ValueError, match="nose"):
        merge_servo_map(ARM4, [bad])
    dup = ServoSpec(s.joint, 1, s.family, s.model, s.ticks_per_rev, 1, 0)
    with pytest.raises(ValueError, match="unique"):
        merge_servo_map(ARM4, [dup])


def test_default_map_home_pose_ticks() -> None:
    jm = JointMap.for_model(ARM4)
    np.testing.assert_array_equal(jm.ticks_from_radians(ARM4.home_q), [2048, 3072, 1024, 1820])


# -- bus configuration ---------------------------------------------------------------------
def test_timeout_is_byte_time_plus_delays_plus_margin() -> None:
    cfg = BusConfig(baudrate=1_000_000, return_delay_s=0.0005, margin_s=0.002)
    # 11-byte sync read of 4 servos, 4 replies of 8 bytes.
    assert cfg.reply_timeout_s(11, 32, 4) == pytest.approx(43e-5 + 4 * 0.0005 + 0.002)
    assert cfg.reply_timeout_s(11, 32, 4, baudrate=115_200) == pytest.approx(
        430 / 115_200 + 0.004)
    echo = BusConfig(baudrate=1_000_000, return_delay_s=0.0, margin_s=0.0, echo=True)
    assert echo.reply_timeout_s(10, 8, 1) == pytest.approx(28e-5)


def test_backoff_grows() -> None:
    cfg = BusConfig(backoff_s=0.001, backoff_factor=2.0)
    assert [cfg.backoff_before(k) for k in (1, 2, 3)] == pytest.approx([0.001, 0.002, 0.004])


def test_config_errors_name_the_field() -> None:
    with pytest.raises(ValueError, match="retries"):
        BusConfig(retries=-1)
    with pytest.raises(ValueError, match="margin_s"):
        BusConfig(margin_s=math.inf)
    with pytest.raises(ValueError, match=r"unknown field.*retry"):
        BusConfig.from_dict({"retry": 3})
    assert BusConfig.from_dict({"retries": 2}).retries == 2
    with pytest.raises(AttributeError):
        BusConfig().retries = 3  # type: ignore[misc]
