"""The servo model: one joint per servo on a pendulum the test builds itself (no recordings).

Each test drives a pendulum (zero = hanging down, gravity torque ``-D sin q``) and checks one
effect the model is for: sag proportional to 1/P, the direction-dependent stop, the delay
from goal write to motion, the torque-speed curve, the limp joint, the zero-load stop, and
overshoot at high P only.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from policies.servo_model import (
    KNEE_MAX,
    ServoModel,
    ServoModelError,
    ServoParams,
    hold_figures,
    load_servo_params,
)

DT = 1.0 / 240.0
PARAMS = ServoParams(
    name="test", ticks_per_rev=4096, duty_per_p_tick=2.5e-4, stall_torque=6.0,
    no_load_speed=5.0, armature=0.02, friction_on=0.02, friction_load=0.3,
    friction_limp=0.1, viscous=0.03, friction_moving=1.0, brake=0.6, duty_lag_s=0.002,
    friction_braking=1.0, torque_max=20.0, torque_knee=4.0, startup_duty=0.0,
    duty_knee=KNEE_MAX, sense_delay_s=0.0,
    delay_s=0.0375, deadband_ticks=1.0, p_gain=32)
INERTIA = 0.012  # kg m2: the bench's 0.97 N m pendulum


def run(model: ServoModel, seconds: float, d: float, goal: float | None = None,
        inertia: float = INERTIA) -> np.ndarray:
    """Step ``model`` for ``seconds`` on pendulums of gravity factor ``d`` (N m); the
    angles (rad) at every step, ``(steps, n)``."""
    if goal is not None:
        model.command(np.full(model.n, goal))
    out = []
    for _ in range(round(seconds / DT)):
        model.step(DT, -d * np.sin(model.q), inertia)
        out.append(model.q.copy())
    return np.array(out)


def settle(goal_deg: float, d: float, p: int, start_deg: float) -> float:
    """Error (deg, goal minus angle) after the joint settled at ``goal_deg`` from
    ``start_deg``, approached slowly (a smooth 3 s ramp of the goal, as the bench's
    ``up_and_down``)."""
    m = ServoModel(PARAMS, [math.radians(start_deg)], p_gain=p)
    s = np.linspace(0.0, 1.0, 720)
    for g in start_deg + (goal_deg - start_deg) * s * s * (3.0 - 2.0 * s):
        m.command([math.radians(g)])
        m.step(DT, -d * np.sin(m.q), INERTIA)
    run(m, 1.5, d)
    return math.degrees(math.radians(goal_deg) - float(m.q[0]))


def test_the_sag_is_proportional_to_the_load_and_to_one_over_p() -> None:
    e32 = settle(60.0, 1.0, 32, 0.0)
    e16 = settle(60.0, 1.0, 16, 0.0)
    e32_half = settle(60.0, 0.5, 32, 0.0)
    assert e32 > 0.5
    assert e16 == pytest.approx(2.0 * e32, rel=0.15)
    assert e32_half == pytest.approx(0.5 * e32, rel=0.2)


def test_the_stop_depends_on_the_direction_of_approach() -> None:
    against = settle(60.0, 1.0, 32, 0.0)     # lifting: friction adds to gravity
    with_gravity = settle(60.0, 1.0, 32, 90.0)  # lowering: friction helps hold it
    assert against > with_gravity > 0.0
    assert against - with_gravity > 0.5


def test_a_goal_takes_effect_after_the_delay() -> None:
    m = ServoModel(PARAMS, [0.0])
    q = run(m, 0.2, 0.5, goal=math.radians(30.0))
    moved = np.flatnonzero(np.abs(q[:, 0]) > math.radians(0.05))
    first = (moved[0] + 1) * DT
    assert PARAMS.delay_s <= first <= PARAMS.delay_s + 0.02


def test_the_goal_delay_grows_as_the_p_register_falls() -> None:
    """Each servo takes a write after ``delay_s + delay_p_s / P``, at its own P."""
    slow = dataclasses.replace(PARAMS, delay_s=0.02, delay_p_s=0.64)  # 40 ms at P 32, 60 at P 16
    m = ServoModel(slow, [0.0, 0.0], p_gain=[32, 16])
    np.testing.assert_allclose(m.delays(), [0.04, 0.06])
    q = run(m, 0.3, 0.5, goal=math.radians(30.0))
    first = [(np.flatnonzero(np.abs(q[:, j]) > math.radians(0.05))[0] + 1) * DT for j in (0, 1)]
    assert 0.04 <= first[0] <= 0.04 + 0.02
    assert 0.06 <= first[1] <= 0.06 + 0.02
    assert first[1] > first[0]
    # Two writes in flight: each servo takes both, in order, each at its own delay.
    m = ServoModel(slow, [0.0, 0.0], p_gain=[32, 16])
    m.command(np.radians([30.0, 30.0]))
    goals = {}
    for k in range(1, round(0.2 / DT) + 1):
        if k == round(0.05 / DT):
            m.command(np.radians([-30.0, -30.0]))
        m.step(DT, -0.5 * np.sin(m.q), INERTIA)
        goals[k] = np.degrees(m.goal)
    np.testing.assert_allclose(goals[round(0.08 / DT)], [30.0, 30.0])
    np.testing.assert_allclose(goals[round(0.10 / DT)], [-30.0, 30.0])
    np.testing.assert_allclose(goals[round(0.12 / DT)], [-30.0, -30.0])


def test_a_step_from_rest_starts_later_at_low_p_behind_a_limited_set_point() -> None:
    """``setpoint_speed``: the set point runs towards the goal at that speed, so the loop's
    error, and its duty, build up over the first milliseconds, faster at higher P."""

    def to_5_deg_s(params: ServoParams, p: int) -> float:
        m = ServoModel(params, [0.0], p_gain=p)
        q = run(m, 0.5, 0.5, goal=math.radians(90.0))
        return float((np.flatnonzero(q[:, 0] > math.radians(5.0))[0] + 1) * DT)

    limited = dataclasses.replace(PARAMS, setpoint_speed=5.0)
    m = ServoModel(limited, [0.0])
    run(m, 0.1, 0.5, goal=math.radians(90.0))  # 62.5 ms after the delay
    assert float(m.setpoint[0]) == pytest.approx(5.0 * (0.1 - PARAMS.delay_s), abs=5.0 * DT)
    unlimited_gap = to_5_deg_s(PARAMS, 4) - to_5_deg_s(PARAMS, 32)
    limited_gap = to_5_deg_s(limited, 4) - to_5_deg_s(limited, 32)
    assert limited_gap > unlimited_gap + 0.01


def test_the_peak_speed_follows_the_torque_speed_curve() -> None:
    light = dataclasses.replace(PARAMS, friction_on=0.0, friction_load=0.0, viscous=0.0)
    m = ServoModel(light, [0.0])
    run(m, 0.6, 0.0, goal=math.radians(170.0), inertia=0.001)
    # Unloaded and saturated: the line from stall torque to the no-load speed.
    assert float(m.w[0]) == pytest.approx(light.no_load_speed, rel=0.05)
    # Against a load the speed is lower, by the curve's slope.
    loaded = ServoModel(light, [0.0])
    loaded.command([math.radians(170.0)])
    for _ in range(round(0.6 / DT)):
        loaded.step(DT, -1.5, 0.001)
    expect = light.no_load_speed * (1.0 - 1.5 / light.stall_torque)
    assert float(loaded.w[0]) == pytest.approx(expect, rel=0.05)


def test_a_limp_joint_falls_and_limp_friction_holds_a_small_load() -> None:
    m = ServoModel(PARAMS, [math.radians(60.0)])
    m.command(enabled=[False])
    q = run(m, 1.0, 1.0)
    assert abs(q[-1, 0]) < math.radians(60.0) - 0.5
    held = ServoModel(PARAMS, [math.radians(1.0)])
    held.command(enabled=[False])
    # 1 deg on a 1 N m pendulum: 0.017 N m, under the limp friction.
    q = run(held, 0.5, 1.0)
    assert q[-1, 0] == pytest.approx(math.radians(1.0))


def test_unloaded_it_stops_within_the_dead_band() -> None:
    m = ServoModel(PARAMS, [0.0])
    run(m, 1.5, 0.0, goal=math.radians(20.0))
    error_ticks = abs(math.radians(20.0) - float(m.q[0])) / PARAMS.tick
    assert error_ticks <= PARAMS.deadband_ticks + 1.0


def test_a_step_overshoots_at_high_p_and_not_at_low_p() -> None:
    def overshoot(p: int) -> float:
        m = ServoModel(PARAMS, [math.radians(90.0)], p_gain=p)
        q = run(m, 1.5, 0.2, goal=0.0)
        return -math.degrees(float(q[:, 0].min()))

    assert overshoot(32) > overshoot(8) + 0.2
    assert overshoot(8) < 0.5


def test_the_current_limit_makes_a_heavy_load_sag_more_than_in_proportion() -> None:
    """Held against a load near ``torque_max`` the motor's torque rounds off: the sag grows
    faster than the load (the bench: 1.32 deg at 0.54 N m, 4.66 at 1.75 N m, P 32)."""
    limited = dataclasses.replace(PARAMS, torque_max=1.5)

    def sag(params: ServoParams, d: float) -> float:
        m = ServoModel(params, [0.0])
        s = np.linspace(0.0, 1.0, 720)
        for g in 60.0 * s * s * (3.0 - 2.0 * s):
            m.command([math.radians(g)])
            m.step(DT, -d * np.sin(m.q), INERTIA)
        run(m, 1.5, d)
        return math.radians(60.0) - float(m.q[0])

    light, heavy = sag(limited, 0.3), sag(limited, 1.2)
    assert heavy > 1.25 * 4.0 * light
    # Far below the limit the sag stays proportional.
    assert sag(PARAMS, 1.2) == pytest.approx(4.0 * sag(PARAMS, 0.3), rel=0.2)


def test_a_higher_current_limit_while_braking_stops_a_swing_sooner() -> None:
    """``torque_braking``: the limit while the motor's torque opposes the motion."""

    def reversal_s(torque_braking: float) -> float:
        params = dataclasses.replace(PARAMS, torque_max=1.0, torque_braking=torque_braking)
        m = ServoModel(params, [0.0])
        run(m, 0.4, 0.0, goal=math.radians(170.0))
        assert float(m.w[0]) > 2.0
        m.command([math.radians(-170.0)])
        for k in range(1, 241):
            m.step(DT, 0.0, INERTIA)
            if m.w[0] < 0.0:
                return k * DT
        raise AssertionError("the joint never reversed")

    assert reversal_s(2.0) < 0.8 * reversal_s(1.0)


def test_hold_figures_read_the_sag_and_the_growing_band_off_the_model() -> None:
    h32, h16 = hold_figures(PARAMS, 32), hold_figures(PARAMS, 16)
    assert h16.sag == pytest.approx(2.0 * h32.sag, rel=0.1)
    # The band grows with the load as the model's friction does with the gears' torque.
    assert h32.friction_load == pytest.approx(PARAMS.friction_load, abs=0.15)
    assert hold_figures(dataclasses.replace(PARAMS, friction_load=0.0)).friction_load < 0.05


def test_the_registers_are_per_servo_and_broadcast() -> None:
    m = ServoModel(PARAMS, [0.0, 0.0], p_gain=[32, 16])
    np.testing.assert_array_equal(m.p_gain, [32.0, 16.0])
    s = np.linspace(0.0, 1.0, 720)
    for g in 60.0 * s * s * (3.0 - 2.0 * s):
        m.command(np.radians([g, g]))
        m.step(DT, -np.sin(m.q), INERTIA)
    run(m, 1.5, 1.0)
    err = math.radians(60.0) - m.q
    assert err[1] == pytest.approx(2.0 * err[0], rel=0.15)


def test_the_shipped_sts3215_parameters_load() -> None:
    p = load_servo_params("sts3215")
    assert p.ticks_per_rev == 4096 and p.p_gain == 32
    # About 0.5-1.2 N m per degree at P 32: the bench's 2.4 deg per N m against gravity.
    assert 0.4 < math.radians(1.0) * p.stiffness(32) < 1.5


def test_the_shipped_sts3215_holds_a_load_as_the_bench_did() -> None:
    """The bench at P 32: the two stops centre 1.48 deg per N m short (error x P constant,
    so twice that at P 16) and lie +-0.95 deg per N m about it."""
    p = load_servo_params("sts3215")
    h32, h16 = hold_figures(p, 32), hold_figures(p, 16)
    assert 1.0 < math.degrees(h32.sag) < 2.0
    assert h16.sag == pytest.approx(2.0 * h32.sag, rel=0.15)
    band = math.degrees(h32.sag * h32.friction_load)  # deg per N m
    assert 0.3 < band < 1.3


def test_bad_parameters_are_refused_by_name() -> None:
    with pytest.raises(ServoModelError, match="armature"):
        dataclasses.replace(PARAMS, armature=-1.0)
    with pytest.raises(ServoModelError, match="duty_knee"):
        dataclasses.replace(PARAMS, duty_knee=KNEE_MAX + 1.0)
    with pytest.raises(ServoModelError, match="torque_braking"):
        dataclasses.replace(PARAMS, torque_braking=0.0)
    with pytest.raises(ServoModelError, match="setpoint_speed"):
        dataclasses.replace(PARAMS, setpoint_speed=-1.0)
    with pytest.raises(ServoModelError, match="unknown field"):
        ServoParams.from_dict({**PARAMS.as_dict(), "kp": 1})
    with pytest.raises(ServoModelError, match="no servo parameters"):
        load_servo_params("nonesuch")
