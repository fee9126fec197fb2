"""``fkdrl run --camera mock`` on a lock-stepped ``simservo://`` port: the virtual camera is on
the mock's clock, as the demo's is, so two runs with the same seed record the same ticks
whatever the machine's load (with the wall-clock camera the tick counts varied)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

from hil.camera import LockstepCamera, ThreadedCamera
from hil.cli import main
from policies.episodes import load_run

PORT = "simservo://arm4?realtime=0&seed=4"


def _run(out: Path) -> list[dict[str, np.ndarray]]:
    argv = ["run", "--robot", "arm4", "--port", PORT, "--protocol", "feetech",
            "--policy", "shipped:arm4", "--camera", "mock", "--calibration", "shipped:arm4",
            "--episodes", "1", "--out", str(out), "--no-video"]
    assert main(argv) == 0
    rec = load_run(out)
    assert [e.status for e in rec.episodes] == ["complete"]
    return [{name: e.table().column(name).to_numpy(zero_copy_only=False)
             for name in ("t", "q", "command", "frame_seq")} for e in rec.episodes]


def test_the_mock_camera_of_a_lock_stepped_port_is_on_its_clock(tmp_path: Path) -> None:
    from hil.app.session import _open_camera
    from hil.bus import open_bus
    from policies.robot import load_robot

    bus = open_bus(PORT, "feetech", load_robot("arm4"))
    try:
        camera = _open_camera("mock", bus, 0.5)
        try:
            assert isinstance(camera, LockstepCamera)
        finally:
            camera.stop()
        realtime = open_bus("simservo://arm4", "feetech", load_robot("arm4"))
        try:
            wall = _open_camera("mock", realtime, 0.5)
            assert isinstance(wall, ThreadedCamera)
            wall.stop()
        finally:
            realtime.close()
    finally:
        bus.close()

    first, second = _run(tmp_path / "a"), _run(tmp_path / "b")
    assert len(first) == len(second) == 1
    for a, b in zip(first, second, strict=True):
        assert len(a["t"]) == len(b["t"]) > 0
        for name in a:
            np.testing.assert_array_equal(np.stack(a[name]), np.stack(b[name]), err_msg=name)
