"""BlockLocator following the block from frame to frame: the same answers as the whole image's,
and never a block the whole image would refuse."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest

from calibration.localize import BlockLocator, locate_block
from calibration.store import load_calibration
from policies.robot import RobotModel

pb = pytest.importorskip("pybullet")

from hil.sim.camera import default_virtual_camera  # noqa: E402
from policies.world import SimWorld  # noqa: E402


@pytest.fixture(scope="module")
def cal(arm4: RobotModel, wizard_file: Path):
    return load_calibration(wizard_file, arm4)


def noisy(image: np.ndarray, rng: np.random.Generator, sigma: float = 2.0) -> np.ndarray:
    return np.clip(image + rng.normal(0.0, sigma, image.shape), 0, 255).astype(np.uint8)


def render(world: SimWorld, xy: tuple[float, float], yaw: float) -> np.ndarray:
    world.place_block(xy[0], xy[1], yaw)
    return default_virtual_camera(world).render()


def test_followed_frames_agree_with_the_whole_image(world: SimWorld, arm4: RobotModel,
                                                    cal) -> None:
    rng = np.random.default_rng(1)
    loc = BlockLocator(cal, arm4)
    for xy, yaw in (((0.15, 0.06), 0.3), ((0.2, -0.05), -0.5)):
        image = render(world, xy, yaw)
        for _ in range(6):
            frame = noisy(image, rng)
            whole, followed = locate_block(frame, cal, arm4), loc(frame)
            assert whole.found and followed.found, (whole.reason, followed.reason)
            assert np.linalg.norm(followed.xy - whole.xy) < 5e-5
            assert np.linalg.norm(followed.xy - xy) < 0.003
    # Each placement looked at whole once (the second is far from the first's window), then
    # followed in a window.
    assert loc.stats["full"] == 2
    assert loc.stats["window"] + loc.stats["same"] == 10


def test_the_same_region_gives_the_last_detection(world: SimWorld, arm4: RobotModel,
                                                  cal) -> None:
    image = render(world, (0.17, 0.02), 0.1)
    loc = BlockLocator(cal, arm4)
    first = loc(image)
    assert loc(image.copy()) is first
    assert loc.stats == {"full": 1, "window": 0, "same": 1}
    plain = BlockLocator(cal, arm4, track=False)
    plain(image)
    plain(image)
    assert plain.stats["full"] == 2


def test_a_second_block_far_away_is_not_followed_past(world: SimWorld, arm4: RobotModel,
                                                      cal) -> None:
    loc = BlockLocator(cal, arm4)
    image = render(world, (0.14, 0.07), 0.2)
    assert loc(image).found
    h = arm4.block_size / 2
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[h, h, h], rgbaColor=[0.85, 0.1, 0.1, 1],
                               physicsClientId=world.client)
    other = pb.createMultiBody(0, -1, vis, basePosition=[0.2, -0.08, h],
                               physicsClientId=world.client)
    try:
        two = default_virtual_camera(world).render()
    finally:
        pb.removeBody(other, physicsClientId=world.client)
    det = loc(two)
    assert not det.found and det.count == 2 and "several blocks" in det.reason
    assert loc.stats["full"] == 2
    assert loc(image).found  # one block again: found afresh
    assert loc.stats["full"] == 3


def test_a_hidden_moved_or_removed_block_is_what_the_whole_image_says(
        world: SimWorld, arm4: RobotModel, cal) -> None:
    loc = BlockLocator(cal, arm4)
    image = render(world, (0.16, -0.04), -0.3)
    det = loc(image)
    assert det.found
    u, v = (round(float(c)) for c in det.pixel)
    half = image.copy()
    half[v - 40:v + 40, u:u + 40] = image[5:85, 5:45]  # the table covers half the block
    gone = image.copy()
    gone[v - 40:v + 40, u - 40:u + 40] = image[5:85, 5:85]
    speck = image.copy()
    speck[v - 40:v - 36, u + 45:u + 49] = (30, 30, 220)  # a red speck by the block
    for frame in (half, image, gone, image, speck):
        whole, followed = locate_block(frame, cal, arm4), loc(frame)
        assert followed.found == whole.found, (followed.reason, whole.reason)
        assert followed.reason == whole.reason
        if whole.found:
            assert np.linalg.norm(followed.xy - whole.xy) < 5e-5
    moved = render(world, (0.22, 0.08), 0.6)
    det = loc(moved)
    assert det.found and np.linalg.norm(det.xy - (0.22, 0.08)) < 0.003


def test_a_followed_locator_pickles_and_goes_on(world: SimWorld, arm4: RobotModel,
                                                cal) -> None:
    image = render(world, (0.18, 0.0), 0.4)
    loc = BlockLocator(cal, arm4)
    first = loc(image)
    copy = pickle.loads(pickle.dumps(loc))
    again = copy(noisy(image, np.random.default_rng(2)))
    assert again.found and np.linalg.norm(again.xy - first.xy) < 1e-3
    assert copy.stats["full"] == 1 and copy.stats["window"] + copy.stats["same"] == 1
