"""The mock robot as an arm that is not its model: each departure of the realism model seen
alone through the bus (lock-step, so simulated time only), the truth kept off the bus, and the
runner's settle test and return home on a worn arm."""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from serial.serialutil import SerialException

from hil.bus import ServoBus, open_bus
from hil.mock import FaultConfig, MockRobot
from hil.mock.protocol_simservo import robot_from_url
from hil.runner import PolicyRunner, RunnerConfig
from policies.kinematics import fk, pose_from_transform
from policies.onnx_policy import OnnxPolicy, shipped_policy_path
from policies.realism import STS3215_TICK, WORN, Realism
from policies.robot import load_robot
from policies.targets import sample_blocks, target_pose_for_block

ARM4 = load_robot("arm4")
TICK = STS3215_TICK
WORN1 = Realism.draw(ARM4, "worn", 1)
HAND_WORN1 = Realism.draw(ARM4, replace(WORN, servo_model=None), 1)
"""worn with the hand-derived :class:`~policies.realism.ServoLoop` (drawn sag, friction,
backlash): the loop of worn-x2 and of the servo faults; worn itself runs the servo model."""


@pytest.fixture
def make() -> Iterator[Any]:
    """``make(realism, **kw) -> (mock, bus)``, lock-stepped, closed after the test."""
    opened: list[tuple[MockRobot, ServoBus]] = []

    def _make(realism: Realism | str | None = None, protocol: str = "feetech",
              **kw: Any) -> tuple[MockRobot, ServoBus]:
        mock = MockRobot(ARM4, protocol, realtime=False, realism=realism, **kw)
        bus = open_bus(mock.url, protocol, ARM4)
        opened.append((mock, bus))
        return mock, bus

    yield _make
    for mock, bus in opened:
        bus.close()
        mock.close()


def _settle(bus: ServoBus, goal: np.ndarray, seconds: float = 1.0) -> np.ndarray:
    bus.write_joint_positions(goal)
    bus.transport.sleep(seconds)
    return bus.read_joint_positions()


def _approaches(bus: ServoBus, goal: np.ndarray, joint: int, step: float) -> tuple[float, float]:
    """Readings (rad) of ``joint`` after driving to ``goal`` from ``step`` below and from
    ``step`` above it."""
    delta = np.zeros(len(goal))
    delta[joint] = step
    _settle(bus, goal - delta)
    below = float(_settle(bus, goal)[joint])
    _settle(bus, goal + delta)
    above = float(_settle(bus, goal)[joint])
    return below, above


YAWED = ARM4.home_q + np.array([0.3, 0.0, 0.0, 0.0])
"""The base turned: it turns about the vertical, so no load holds its gear on one side."""


def _true_pose(mock: MockRobot) -> np.ndarray:
    with mock.world_lock:
        return mock.world.tool_pose()


def test_zero_offset_moves_the_true_tool_and_not_the_reading(make: Any) -> None:
    r = WORN1.only("zero_offset")
    mock, bus = make(r)
    goal = np.array([0.2, 1.2, -1.1, -0.4])
    q_read = _settle(bus, goal)
    offset = np.array(mock.truth.servos.zero_offset)
    np.testing.assert_allclose(offset, r.servos.zero_offset, atol=0.5 * TICK)
    np.testing.assert_array_equal(np.array(mock.truth.zero_offset_ticks),
                                  np.rint(offset / TICK).astype(int))
    q_true = mock.joint_positions()
    # The servo drives its reading to the goal; the link sits off by the offset.
    np.testing.assert_allclose(q_read, goal, atol=3e-3)
    np.testing.assert_allclose(q_true, q_read - offset, atol=1.0 * TICK)
    true_pose = _true_pose(mock)
    np.testing.assert_allclose(true_pose, pose_from_transform(fk(ARM4, q_true)), atol=1e-5)
    believed = pose_from_transform(fk(ARM4, q_read))
    assert np.linalg.norm(true_pose[:3] - believed[:3]) > 1e-3


def test_link_errors_move_the_true_tool_and_nothing_on_the_bus_shows_them(make: Any) -> None:
    r = WORN1.only("links")
    ideal, ibus = make(None)
    real, rbus = make(r)
    goal = np.array([0.2, 1.2, -1.1, -0.4])
    a, b = _settle(ibus, goal), _settle(rbus, goal)
    # The same readings to within the tick the simulator's tracking leaves...
    np.testing.assert_allclose(a, b, atol=1.5 * TICK)
    # ...while the tools are apart, and only the simulator knows where.
    gap = np.linalg.norm(_true_pose(ideal)[:3] - _true_pose(real)[:3])
    assert gap > 3e-4
    assert real.model is ARM4 and real.model.sha256 == load_robot("arm4").sha256
    assert real.truth.model == r.true_model(ARM4) != ARM4
    np.testing.assert_allclose(_true_pose(real), pose_from_transform(
        fk(real.truth.model, real.joint_positions())), atol=1e-5)


def test_sag_grows_with_the_load(make: Any) -> None:
    r = HAND_WORN1.only("loop")
    mock, bus = make(r)
    sag = mock.truth.servos.sag[1]
    errors = {}
    for name, goal in (("stretched", np.array([0.0, 0.05, 0.0, 0.0])),
                       ("upright", np.array([0.0, math.pi / 2, 0.0, 0.0]))):
        q = _settle(bus, goal)
        with mock.world_lock:
            load = mock.world.gravity_load()[1]
        errors[name] = goal[1] - q[1]
        # Proportional loop: sag * load short, to within its friction stop and a tick.
        band = mock.truth.servos.friction[1] * sag
        assert errors[name] == pytest.approx(sag * load, abs=band + 2 * TICK)
    assert errors["stretched"] > 0.015  # about a degree, on 0.44 N m of a 1.5 N m servo
    assert errors["stretched"] > 5 * abs(errors["upright"])


def test_backlash_shows_on_reversal(make: Any) -> None:
    r = WORN1.only("backlash")
    mock, bus = make(r)
    b = mock.truth.servos.backlash
    from_below, from_above = _approaches(bus, YAWED, 0, 0.2)
    assert from_above - from_below == pytest.approx(b[0], abs=2 * TICK)
    # The shoulder carries the arm: gravity keeps its gear on the low flank either way.
    stretched = np.array([0.0, 0.3, -0.3, 0.0])
    up, down = _approaches(bus, stretched, 1, 0.2)
    assert up == pytest.approx(down, abs=2 * TICK)
    assert stretched[1] - up == pytest.approx(b[1] / 2, abs=2 * TICK)


def test_friction_stops_the_loop_short_on_the_side_it_came_from(make: Any) -> None:
    r = HAND_WORN1.only("loop")
    mock, bus = make(r)
    band = mock.truth.servos.friction[0] * mock.truth.servos.sag[0]
    from_below, from_above = _approaches(bus, YAWED, 0, 0.2)
    assert band > 1.5e-3
    assert from_above - from_below == pytest.approx(2 * band, abs=1.5 * TICK)


def test_deadband_holds_small_moves(make: Any) -> None:
    worn = make(WORN1)[0]
    assert set(np.rint(np.array(worn.truth.servos.deadband) / TICK).astype(int)) <= {1, 2}
    wide = WORN1.only("deadband").with_servos(deadband=(6 * TICK,) * 4)
    bus = make(wide)[1]
    t0 = bus.read_ticks()
    bus.write_ticks(t0 + np.array([4, 0, 0, 0]))
    bus.transport.sleep(0.5)
    assert abs(int(bus.read_ticks()[0]) - int(t0[0])) <= 1
    bus.write_ticks(t0 + np.array([40, 0, 0, 0]))
    bus.transport.sleep(0.5)
    assert abs(int(bus.read_ticks()[0]) - int(t0[0] + 40)) <= 2


def test_worn_readings_flicker_by_a_tick_or_so(make: Any) -> None:
    mock, bus = make(WORN1.only("encoder"))
    bus.transport.sleep(0.5)
    true_ticks = mock.true_map.ticks_from_radians(mock.joint_positions())
    reads = np.array([bus.read_ticks() for _ in range(400)])
    sigma = np.array(mock.truth.servos.encoder_noise) / TICK
    assert np.all((sigma >= 0.3 - 1e-9) & (sigma <= 0.6 + 1e-9))
    assert np.all(np.abs(reads - true_ticks) <= 3)
    assert np.all(np.abs(reads.mean(axis=0) - true_ticks) < 0.5)
    spread = reads.std(axis=0)
    assert np.all(spread > 0.1) and np.all(spread < 1.0)


def _digest(mock: MockRobot, bus: ServoBus) -> str:
    h = hashlib.sha256()
    rng = np.random.default_rng(2)
    for _ in range(20):
        h.update(np.asarray(bus.read_ticks(), dtype=np.int64).tobytes())
        bus.write_joint_positions(ARM4.home_q + rng.uniform(-0.3, 0.3, 4))
        bus.transport.sleep(0.1)
    return h.hexdigest()


def test_a_seed_names_one_arm(make: Any) -> None:
    a, b, c = (make("worn", realism_seed=s) for s in (3, 3, 4))
    assert a[0].truth == b[0].truth != c[0].truth
    assert a[0].truth.realism == Realism.draw(ARM4, "worn", 3)
    assert _digest(*a) == _digest(*b) != _digest(*c)


@pytest.mark.parametrize("protocol", ["feetech", "dynamixel", "lx"])
def test_every_family_reads_the_encoders_not_the_links(make: Any, protocol: str) -> None:
    mock, bus = make(WORN1.only("zero_offset"), protocol)
    goal = np.array([0.2, 1.2, -1.1, -0.4])
    q_read = _settle(bus, goal)
    quantum = 2 * math.pi / bus.joint_map.servos[0].ticks_per_rev
    offset = np.array(mock.truth.servos.zero_offset)
    np.testing.assert_allclose(mock.joint_positions(), q_read - offset, atol=1.5 * quantum)


def test_url_options_select_the_realism() -> None:
    mock, owns = robot_from_url("simservo://arm4?protocol=feetech&realtime=0&realism=worn"
                                "&realism_seed=3&backlash=4")
    with mock:
        assert owns and mock.truth.realism == Realism.draw(ARM4, "worn", 3)
        np.testing.assert_allclose(mock.truth.servos.backlash,
                                   np.array(mock.truth.realism.servos.backlash) + 4 * TICK)
    with pytest.raises(SerialException, match="unknown realism profile 'rusty'"):
        robot_from_url("simservo://arm4?realtime=0&realism=rusty")


def test_servo_faults_feed_the_same_servo_model(make: Any) -> None:
    f = FaultConfig.from_options({"backlash": "12", "friction": "0.02", "torque-limit": "0.8"})
    assert (f.backlash, f.friction, f.torque_limit) == (12.0, 0.02, 0.8)
    with pytest.raises(ValueError, match="torque_limit"):
        FaultConfig(torque_limit=1.5)
    mock, bus = make(None, faults=FaultConfig(backlash=12))
    assert mock.truth.servos.backlash == pytest.approx((12 * TICK,) * 4)
    from_below, from_above = _approaches(bus, YAWED, 0, 0.2)
    assert from_above - from_below == pytest.approx(12 * TICK, abs=2 * TICK)
    both = make(WORN1, faults=FaultConfig(sag=0.05, zero_offset=(5, 0, 0, 0)))[0]
    np.testing.assert_allclose(both.truth.servos.sag, np.array(WORN1.servos.sag) + 0.05)
    assert both.truth.zero_offset_ticks[0] == 5 + round(WORN1.servos.zero_offset[0] / TICK)


# -- the runner on a worn arm --------------------------------------------------------------

needs_policy = pytest.mark.skipif(not shipped_policy_path("arm4").is_file(),
                                  reason="no shipped arm4 policy")


def _runner(mock: MockRobot) -> PolicyRunner:
    policy = OnnxPolicy.load(shipped_policy_path("arm4"), ARM4)
    bus = open_bus(mock.url, mock.protocol_name, ARM4)
    return PolicyRunner(bus, ARM4, policy, config=RunnerConfig(), clock=mock.clock,
                        sleep=mock.sleep)


@needs_policy
@pytest.mark.parametrize("seed", [1, 2])
def test_runner_settles_and_returns_home_on_a_worn_arm(seed: int) -> None:
    with MockRobot(ARM4, realtime=False, realism="worn", realism_seed=seed) as mock:
        runner = _runner(mock)
        try:
            runner.connect()
            runner.enable()
            rng = np.random.default_rng(seed)
            max_time = runner.step_semantics.max_time
            for i in range(3):
                xy, yaw = sample_blocks(ARM4, rng)
                result = runner.run_episode(i, target_pose_for_block(ARM4, xy, float(yaw)))
                # Every step ended on the settle test, far before the step's time limit
                # (the worn arm's steps settle in 0.33-0.50 s of the 2 s limit, seeds 1-3; the
                # bench's 90 deg steps in 0.48-0.60 s).
                assert result.duration_s < result.steps * 0.4 * max_time
                t0 = mock.clock()
                assert runner.go_home()
                assert mock.clock() - t0 < 1.0
        finally:
            runner.bus.close()  # type: ignore[attr-defined]


@needs_policy
def test_runner_settles_and_returns_home_with_noisy_encoders() -> None:
    """Two ticks of reading noise: steps settle (on the half-window means) and the arm gets
    home, where the span test alone never settled and every return home timed out."""
    with MockRobot(ARM4, realtime=False, faults=FaultConfig(encoder_noise=2.0)) as mock:
        runner = _runner(mock)
        try:
            runner.connect()
            runner.enable()
            target = target_pose_for_block(ARM4, np.array([0.17, 0.04]), 0.3)
            result = runner.run_episode(0, target)
            assert result.duration_s < result.steps * 0.25 * runner.step_semantics.max_time
            assert runner.go_home()
        finally:
            runner.bus.close()  # type: ignore[attr-defined]
