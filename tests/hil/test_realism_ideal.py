"""The mock and the PyBullet environment before any realism model: digests of their behaviour
for a fixed seed and fixed traffic, taken on the code without a realism model (retaken when
the simulated arm gained its collision capsules, a solid block and start poses clear of it). The ``ideal`` realism profile must reproduce them exactly (same wire bytes, same
readings, same simulated time), so adding the model changed nothing for anyone not asking
for it.

The mock digests cover integers only (the tick readings the bus returned and the reply frames
the servos encoded); the environment digest covers observations rounded to 1e-6, far above
the last-bit differences another CPU could produce.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import pytest

from hil.bus import open_bus
from hil.mock import FaultConfig, MockRobot
from hil.mock.protocol_simservo import robot_from_url
from policies.envs.pybullet_env import PyBulletReachEnv
from policies.realism import Realism
from policies.robot import load_robot

ARM4 = load_robot("arm4")

# (faults, digest of the readings, digest of the reply frames, simulated clock at the end)
MOCK_GOLDEN = [
    (FaultConfig(),
     "94dbb0bd364d82c3ae697972223aab9695bdacff958e0bbd1594902ef9b6c8df",
     "30761dbc45592276f8515b13fc47bb360a4430b63d5c47dc2b1d6e9f45932662", 2.408040000000005),
    (FaultConfig(drop=0.05, corrupt=0.05, encoder_noise=1.5),
     "30e8b3d262bef413fda6c0022c0d2c35d44d8ec16c1704a4cebc303548a2e391",
     "b6f85cb6b6b57f63cbec9ad08bb278e09c4b1cf10d221ff131988a1ea0dead05", 2.6567900000000026),
]
ENV_GOLDEN = "7bca88bc1010bea7e47b906fab2154d5c07d32851de981bfb672613f4bc630a5"


def _traffic(mock: MockRobot) -> str:
    """Forty rounds of read, write a random goal near home, wait; digest of the readings."""
    h = hashlib.sha256()
    with open_bus(mock.url, mock.protocol_name, mock.model) as bus:
        rng = np.random.default_rng(5)
        for k in range(40):
            h.update(np.asarray(bus.read_ticks(), dtype=np.int64).tobytes())
            bus.write_joint_positions(ARM4.home_q + rng.uniform(-0.4, 0.4, 4))
            bus.transport.sleep(0.05 + 0.01 * (k % 3))
        h.update(np.asarray(bus.read_ticks(), dtype=np.int64).tobytes())
    return h.hexdigest()


def _mock_run(faults: FaultConfig, **kw: Any) -> tuple[str, str, float, np.ndarray]:
    with MockRobot(ARM4, faults=faults, seed=3, realtime=False, record_answers=True,
                   **kw) as mock:
        readings = _traffic(mock)
        frames = hashlib.sha256(b"".join(a.frame for a in mock.answers)).hexdigest()
        return readings, frames, mock.clock(), mock.joint_positions()


def _env_run(**kw: Any) -> tuple[str, np.ndarray]:
    env = PyBulletReachEnv(ARM4, **kw)
    try:
        h = hashlib.sha256()
        obs, _ = env.reset(seed=4)
        h.update(np.round(obs.astype(np.float64), 6).tobytes())
        rng = np.random.default_rng(9)
        for _ in range(6):
            obs, *_rest = env.step(rng.uniform(-1, 1, 4))
            h.update(np.round(obs.astype(np.float64), 6).tobytes())
        return h.hexdigest(), obs
    finally:
        env.close()


@pytest.mark.parametrize(("faults", "readings", "frames", "clock"), MOCK_GOLDEN,
                         ids=["no-faults", "wire-faults-and-noise"])
def test_mock_without_realism_is_todays_mock(faults: FaultConfig, readings: str, frames: str,
                                             clock: float) -> None:
    got = _mock_run(faults)
    assert got[:3] == (readings, frames, clock)


def test_env_without_realism_is_todays_env() -> None:
    assert _env_run()[0] == ENV_GOLDEN


@pytest.mark.parametrize("realism", ["ideal", "ideal-object", "url"])
def test_ideal_realism_is_todays_mock_bit_for_bit(realism: str) -> None:
    """Same seed, same traffic: the same wire bytes, clock and simulated joint angles (to the
    last bit) as the mock without a realism model, which is the golden one above."""
    faults, readings, frames, clock = MOCK_GOLDEN[1]
    plain = _mock_run(faults)
    if realism == "url":
        mock, _ = robot_from_url("simservo://arm4?realtime=0&seed=3&drop=0.05&corrupt=0.05"
                                 "&encoder_noise=1.5&realism=ideal&realism_seed=9")
        with mock:
            mock.record_answers = True
            got = (_traffic(mock),
                   hashlib.sha256(b"".join(a.frame for a in mock.answers)).hexdigest(),
                   mock.clock(), mock.joint_positions())
    else:
        arg = Realism.ideal(ARM4) if realism == "ideal-object" else "ideal"
        got = _mock_run(faults, realism=arg, realism_seed=9)
    assert got[:3] == (readings, frames, clock)
    assert got[3].tobytes() == plain[3].tobytes()


def test_ideal_realism_is_todays_env_bit_for_bit() -> None:
    plain_digest, plain_obs = _env_run()
    digest, obs = _env_run(realism="ideal", realism_seed=4)
    assert digest == plain_digest == ENV_GOLDEN
    assert obs.tobytes() == plain_obs.tobytes()
