"""The realism model: seeded draws within the profile's magnitudes, the perturbed body, the
servo loop's effects one at a time, and the PyBullet environment reading through encoders."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from policies.envs.pybullet_env import PyBulletReachEnv
from policies.kinematics import fk, pose_from_transform
from policies.realism import (
    PROFILES,
    STS3215_TICK,
    WORN,
    LinkErrors,
    Realism,
    RealismError,
    RealismProfile,
    ServoErrors,
    ServoLoop,
    apply_deadband,
    resolve_realism,
)
from policies.robot import load_robot
from policies.servo_model import hold_figures, load_servo_params
from policies.world import SimWorld

ARM4 = load_robot("arm4")
ARM7 = load_robot("arm7")


# -- drawing an arm ----------------------------------------------------------------------


@pytest.mark.parametrize("model", [ARM4, ARM7], ids=["arm4", "arm7"])
def test_worn_draw_is_seeded_and_within_the_profile(model) -> None:  # type: ignore[no-untyped-def]
    a, b = Realism.draw(model, "worn", 3), Realism.draw(model, "worn", 3)
    assert a == b
    assert Realism.draw(model, "worn", 4) != a
    # worn's loop is the identified STS3215: how it holds a load at the factory P (per N m
    # of the servo's own torque, whatever the robot file rates the joint), no play.
    hold = hold_figures(load_servo_params("sts3215"))
    assert a.servo_model == "sts3215"
    np.testing.assert_allclose(a.servos.array("sag"), hold.sag)
    np.testing.assert_allclose(a.servos.array("friction"), hold.friction)
    np.testing.assert_allclose(a.servos.array("friction_load"), hold.friction_load)
    assert not any(a.servos.backlash)
    # The hand-derived magnitudes still bound the draws the loop does not replace.
    a = Realism.draw(model, replace(WORN, servo_model=None), 3)
    s, effort = a.servos, np.array([j.max_effort for j in model.joints])
    assert np.all(np.abs(s.array("zero_offset")) <= WORN.zero_offset)
    assert np.all((s.array("backlash") >= WORN.backlash[0])
                  & (s.array("backlash") <= WORN.backlash[1]))
    e_limit = s.array("sag") * s.array("torque_limit")
    assert np.all((e_limit >= WORN.error_at_torque_limit[0] - 1e-12)
                  & (e_limit <= WORN.error_at_torque_limit[1] + 1e-12))
    band = s.array("friction") * s.array("sag")
    assert np.all((band >= WORN.stop_band[0] - 1e-12) & (band <= WORN.stop_band[1] + 1e-12))
    np.testing.assert_allclose(s.array("torque_limit"), effort)
    assert np.all(np.abs(a.links.a) <= WORN.link_error) and np.all(np.abs(a.links.d) <= 1e-3)
    # Signed quantities come with both signs over a few arms.
    offsets = np.concatenate([Realism.draw(model, "worn", k).servos.array("zero_offset")
                              for k in range(4)])
    assert offsets.min() < 0 < offsets.max()


def test_ideal_changes_nothing() -> None:
    for r in (Realism.ideal(ARM4), Realism.draw(ARM4, "ideal", 5), resolve_realism(ARM4, None),
              resolve_realism(ARM4, "ideal", 7)):
        assert r.is_ideal and r.servos.loop_is_ideal(ARM4)
        assert r.true_model(ARM4) is ARM4
    assert not Realism.draw(ARM4, "worn", 0).is_ideal


def test_unknown_profiles_and_mismatched_arms_are_refused() -> None:
    with pytest.raises(RealismError, match="unknown realism profile 'rusty'"):
        Realism.draw(ARM4, "rusty")
    with pytest.raises(RealismError, match="cannot describe arm4"):
        resolve_realism(ARM4, Realism.draw(ARM7, "worn", 0))
    with pytest.raises(RealismError, match="torque_limit"):
        RealismProfile("bad", torque_limit=(0.5, 1.5))
    with pytest.raises(RealismError, match="unknown realism part"):
        Realism.ideal(ARM4).only("gearbox")
    assert set(PROFILES) == {"ideal", "worn", "worn-x2"}


def test_the_doubled_profile_draws_the_same_arm_twice_as_far_off() -> None:
    """``worn-x2`` is ``worn`` with every magnitude doubled: the same seed gives the same arm
    with every departure twice as large (the torque limit, a rating, alike). Its loop is the
    hand loop set from the STS3215 model's hold figures, the sag (so the band) doubled."""
    worn = Realism.draw(ARM4, "worn", 5)
    doubled = Realism.draw(ARM4, "worn-x2", 5)
    assert doubled.servo_model is None and worn.servo_model == "sts3215"
    for name in ("zero_offset", "sag", "deadband", "encoder_noise"):
        assert np.allclose(doubled.servos.array(name), 2 * worn.servos.array(name)), name
    for name in ("friction", "friction_load", "torque_limit", "backlash"):
        assert np.allclose(doubled.servos.array(name), worn.servos.array(name)), name
    assert np.allclose(doubled.links.a, 2 * np.array(worn.links.a))
    # The sag is the servo's, not a share of the robot file's rating.
    weak = replace(ARM4, joints=tuple(replace(j, max_effort=0.5 * j.max_effort)
                                      for j in ARM4.joints))
    np.testing.assert_allclose(Realism.draw(weak, "worn-x2", 5).servos.array("sag"),
                               doubled.servos.array("sag"))


def test_true_model_changes_only_the_link_lengths() -> None:
    r = Realism.draw(ARM4, "worn", 2)
    true = r.true_model(ARM4)
    assert true is not ARM4 and true.sha256 == "" and "as built" in true.source
    for row, nominal, da, dd in zip((*true.dh, true.tool), (*ARM4.dh, ARM4.tool), r.links.a,
                                    r.links.d, strict=True):
        assert (row.alpha, row.theta) == (nominal.alpha, nominal.theta)
        assert row.a == pytest.approx(nominal.a + da) and row.d == pytest.approx(nominal.d + dd)
    assert load_robot("arm4").sha256 == ARM4.sha256  # the robot file is untouched
    q = ARM4.home_q
    gap = np.linalg.norm(fk(true, q)[:3, 3] - fk(ARM4, q)[:3, 3])
    assert 1e-4 < gap < 5e-3


def test_the_simulated_body_is_the_true_model() -> None:
    r = Realism.draw(ARM4, "worn", 2).only("links")
    q = np.array([0.3, 0.8, -0.6, -0.4])
    with SimWorld(ARM4, realism=r) as world:
        world.reset_joints(q)
        T = world.tool_transform()
    np.testing.assert_allclose(T, fk(r.true_model(ARM4), q), atol=1e-6)  # PyBullet: float32
    assert np.linalg.norm(T[:3, 3] - fk(ARM4, q)[:3, 3]) > 1e-4


def test_only_keeps_the_named_parts() -> None:
    r = Realism.draw(ARM4, "worn", 1)
    z = r.only("zero_offset")
    assert z.servos.zero_offset == r.servos.zero_offset and z.links.is_ideal
    assert not any(z.servos.backlash) and not any(z.servos.sag) and not z.quantise
    assert z.servos.loop_is_ideal(ARM4)
    enc = r.only("encoder")
    assert enc.quantise and enc.servos.encoder_noise == r.servos.encoder_noise
    assert r.only(*Realism.PARTS) == r


def test_servo_errors_combine_in_series() -> None:
    a = ServoErrors.from_arrays(zero_offset=[0.01, 0.0], backlash=[0.01, 0.0], sag=[0.1, 0.0],
                                friction=[0.02, 0.0], torque_limit=[1.5, 1.5],
                                deadband=[0.002, 0.0], encoder_noise=[0.003, 0.0])
    b = ServoErrors.from_arrays(zero_offset=[0.005, 0.0], backlash=[0.004, 0.0],
                                sag=[0.05, 0.0], friction=[0.01, 0.0], torque_limit=[0.9, 1.5],
                                deadband=[0.003, 0.0], encoder_noise=[0.004, 0.0])
    c = a.combined(b)
    np.testing.assert_allclose(c.zero_offset, [0.015, 0.0])
    np.testing.assert_allclose(c.backlash, [0.014, 0.0])
    np.testing.assert_allclose(c.sag, [0.15, 0.0])
    np.testing.assert_allclose(c.friction, [0.03, 0.0])
    np.testing.assert_allclose(c.torque_limit, [0.9, 1.5])
    np.testing.assert_allclose(c.deadband, [0.003, 0.0])
    np.testing.assert_allclose(c.encoder_noise, [0.005, 0.0])
    with pytest.raises(RealismError, match="must be >= 0"):
        ServoErrors.from_arrays(zero_offset=[0.0], backlash=[-0.1], sag=[0], friction=[0],
                                torque_limit=[1], deadband=[0], encoder_noise=[0])
    assert LinkErrors.none(ARM4).is_ideal


# -- the servo loop alone ----------------------------------------------------------------


def _loop(**errors: float) -> ServoLoop:
    base = dict(zero_offset=0.0, backlash=0.0, sag=0.0, friction=0.0, torque_limit=1.5,
                deadband=0.0, encoder_noise=0.0) | errors
    return ServoLoop(ServoErrors.from_arrays(**{k: [v] for k, v in base.items()}), [0.0])


def test_loop_sags_in_proportion_to_the_load() -> None:
    loop = _loop(sag=0.08)
    for load in (0.1, 0.4, -0.3):
        assert loop.link_targets([0.5], [load])[0] == pytest.approx(0.5 - 0.08 * load)


def test_the_band_grows_with_the_load() -> None:
    """Friction that grows with the load: lifting it the loop stops short by the sag and the
    band, lowering it by the sag less the band, the band ``sag * (friction + friction_load *
    load)``."""
    sag, friction, growth = 0.03, 0.02, 0.6
    for load in (0.5, 1.5):
        band = sag * (friction + growth * load)
        up = _loop(sag=sag, friction=friction, friction_load=growth)
        assert up.link_targets([0.5], [load])[0] == pytest.approx(0.5 - sag * load - band)
        down = _loop(sag=sag, friction=friction, friction_load=growth)
        down.reset([1.0])
        assert down.link_targets([0.5], [load])[0] == pytest.approx(0.5 - sag * load + band)


def test_loop_stops_short_by_the_friction_band_on_the_side_it_came_from() -> None:
    loop = _loop(sag=0.08, friction=0.025)  # band 2 mrad
    band = 0.08 * 0.025
    assert loop.link_targets([0.5], [0.0])[0] == pytest.approx(0.5 - band)  # came from below
    assert loop.link_targets([0.2], [0.0])[0] == pytest.approx(0.2 + band)  # from above
    assert loop.link_targets([0.2 + 0.5 * band], [0.0])[0] == pytest.approx(0.2 + band)


def test_backlash_follows_the_load_or_else_the_last_motion() -> None:
    b = math.radians(1.0)
    loop = _loop(backlash=b, friction=0.02)
    # Unloaded: the link lags the motion by half the play, on reversal it crosses the gap.
    assert loop.link_targets([0.3], [0.0])[0] == pytest.approx(0.3 - b / 2)
    assert loop.link_targets([0.1], [0.0])[0] == pytest.approx(0.1 + b / 2)
    assert loop.link_targets([0.1 + b / 4], [0.0])[0] == pytest.approx(0.1 + b / 2)  # in the gap
    # Loaded beyond friction: the load's side, whatever the direction of approach.
    for goal in (0.4, 0.2, 0.6):
        assert loop.link_targets([goal], [0.3])[0] == pytest.approx(goal - b / 2)
        assert loop.link_targets([goal], [-0.3])[0] == pytest.approx(goal + b / 2)


def test_deadband_keeps_the_present_reading_for_small_goals() -> None:
    out = apply_deadband([0.1, 0.2, -0.3], [0.1015, 0.19, -0.3], [0.002, 0.002, 0.0])
    np.testing.assert_allclose(out, [0.1015, 0.2, -0.3])


def test_torque_limit_lets_a_heavy_load_pull_the_joint_down() -> None:
    r = Realism.ideal(ARM4)
    weak = r.with_servos(torque_limit=(1.5, 0.2, 1.5, 1.5))
    q = np.array([0.0, 0.6, 0.0, 0.0])  # raised and stretched: 0.37 N m on the shoulder
    with SimWorld(ARM4, realism=weak) as world:
        world.reset_joints(q)
        world.step(240)
        assert world.joint_state()[0][1] < 0.0  # it fell until the arm lay on the table
    with SimWorld(ARM4, realism=r.with_servos(sag=(0.0, 1e-9, 0.0, 0.0))) as world:
        world.reset_joints(q)
        world.step(240)
        assert abs(world.joint_state()[0][1] - q[1]) < 5e-3  # the full torque holds it


# -- the PyBullet environment through the encoders ------------------------------------------


def _env_episode(realism: Realism | str, seed: int = 0) -> tuple[np.ndarray, dict, PyBulletReachEnv]:
    env = PyBulletReachEnv(ARM4, realism=realism, realism_seed=seed)
    env.reset(seed=1, options={"q0": ARM4.home_q, "block": (0.17, 0.04, 0.2)})
    q_cmd = np.array([0.25, 0.9, -0.8, -0.5])
    obs, *_rest, info = env.step(env.task.action_from_joints(q_cmd))
    return obs, info, env


def test_env_observes_the_readings_and_reports_the_truth() -> None:
    r = Realism.draw(ARM4, "worn", 1).only("zero_offset")
    obs, info, env = _env_episode(r)
    try:
        q_true = env.world.joint_state()[0]
        offset = r.servos.array("zero_offset")
        # The servos drive their readings to the command; the links sit off by the offsets.
        # (to within the tracking the step's settle criterion leaves, a few mrad)
        np.testing.assert_allclose(obs[:4], [0.25, 0.9, -0.8, -0.5], atol=3e-3)
        np.testing.assert_allclose(q_true, obs[:4] - offset, atol=1e-6)
        assert np.all(np.abs(offset) > 1e-4)
        true_pose = env.world.tool_pose()
        np.testing.assert_allclose(true_pose, pose_from_transform(fk(ARM4, q_true)), atol=1e-6)
        pos, rot = env.task.errors(true_pose, env._goal)
        assert info["true_pos_error"] == pytest.approx(float(pos))
        assert info["true_rot_error"] == pytest.approx(float(rot))
        assert abs(info["true_pos_error"] - info["pos_error"]) > 1e-3
    finally:
        env.close()


def test_env_readings_are_whole_ticks_with_the_drawn_noise() -> None:
    r = Realism.draw(ARM4, "worn", 2).only("encoder")
    noisy = r.with_servos(encoder_noise=(3 * STS3215_TICK,) * 4)
    env = PyBulletReachEnv(ARM4, realism=noisy)
    try:
        env.reset(seed=0, options={"q0": ARM4.home_q, "target": np.zeros(6)})
        reads = np.array([env._read_joints() for _ in range(400)])
        ticks = reads / STS3215_TICK
        np.testing.assert_allclose(ticks, np.rint(ticks), atol=1e-6)
        spread = ticks.std(axis=0)
        assert np.all((spread > 2.7) & (spread < 3.3))
        np.testing.assert_allclose(reads.mean(axis=0), env.world.joint_state()[0],
                                   atol=0.5 * STS3215_TICK)
    finally:
        env.close()


def test_env_worn_is_reproducible_and_differs_by_seed() -> None:
    runs = []
    for seed in (3, 3, 4):
        obs, info, env = _env_episode("worn", seed)
        runs.append((obs.tobytes(), info["true_pos_error"]))
        env.close()
    assert runs[0] == runs[1] and runs[0] != runs[2]


@pytest.mark.parametrize("profile", ["worn", "worn-x2"])
def test_a_one_joint_arm_sags_under_its_gravity_load(profile: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The load each joint carries comes from the simulator's inverse dynamics for every
    chain, a one-joint robot too (it once read 0 N m there, so nothing sagged): lifted into
    its horizontal pose, the link settles short by about the servo's sag times its load, the
    band on top (``worn``: the servo model; ``worn-x2``: the hand loop at twice the sag)."""
    from tests.policies.test_world_gravity import PENDULUM

    path = tmp_path / "pendulum.yaml"
    path.write_text(PENDULUM, encoding="utf-8")
    model = load_robot(str(path))
    realism = Realism.draw(model, profile, 0).only("loop")
    hold = hold_figures(load_servo_params("sts3215"))
    with SimWorld(model, realism=realism) as world:
        world.reset_joints([-0.4])
        for g in np.linspace(-0.4, 0.0, 240):
            world.set_joint_targets([g])
            world.step(1)
        world.step(360)
        load = float(world.gravity_load()[0])
        short = -float(world.joint_state()[0][0])
    sag = realism.servos.sag[0]
    assert load > 0.05
    assert sag == pytest.approx(hold.sag * (2.0 if profile == "worn-x2" else 1.0))
    band = sag * (hold.friction + hold.friction_load * load)
    assert short == pytest.approx(sag * load + band, rel=0.35, abs=STS3215_TICK)
