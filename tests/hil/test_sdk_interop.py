"""The vendors' own Python SDKs against ``fkdrl mock serve`` in another process, through a
pseudo-terminal, as they would talk to a USB adapter: ping every id, read present
positions, write a goal and see the simulated joint arrive, sync write and sync read.

Both SDKs open the path with ``serial.Serial(port, timeout=0)`` and poll until a packet
timeout of ``bytes * 10 / baud + 2 * 16 ms + 2 ms`` (``LATENCY_TIMER = 16`` in their
``port_handler.py``): the mock must answer well inside ~34 ms.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from mock_serve import MockServer

scservo_sdk = pytest.importorskip("scservo_sdk")
dynamixel_sdk = pytest.importorskip("dynamixel_sdk")

ARRIVE_TIMEOUT_S = 5.0
BAUD = 1_000_000


def _serve(robot: str, protocol: str) -> Iterator[MockServer]:
    server = MockServer(robot, protocol)
    try:
        yield server
    finally:
        assert server.stop() == 0, "mock serve should exit cleanly on SIGTERM"


@pytest.fixture(scope="module")
def feetech_server() -> Iterator[MockServer]:
    yield from _serve("arm4", "feetech")


@pytest.fixture(scope="module")
def dynamixel_server() -> Iterator[MockServer]:
    yield from _serve("arm7", "dynamixel")


def _sdk(call: Callable[[], tuple[Any, ...]], attempts: int = 3) -> tuple[Any, ...]:
    """One SDK transaction, tried again if it failed. The SDKs give up after ~34 ms; on a
    loaded machine the server process can be scheduled later than that, and the SDKs then
    take the late reply for the answer to their next request (their ``txRxPacket`` accepts
    any status from the right id), so a failed call is followed by a pause that lets the
    late bytes arrive and be cleared by the next request's ``clearPort``."""
    out: tuple[Any, ...] = ()
    for _ in range(attempts):
        try:
            out = call()
        except IndexError:  # a stale, shorter status packet taken for the reply
            time.sleep(0.05)
            continue
        result = out[-2] if len(out) >= 2 else out[0]
        if result == 0:  # COMM_SUCCESS in both SDKs
            return out
        time.sleep(0.05)
    return out


def _until(check: Callable[[], bool], timeout_s: float = ARRIVE_TIMEOUT_S) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if check():
            return True
        time.sleep(0.02)
    return False


# -- Feetech STS (scservo_sdk) -------------------------------------------------------------
STS_GOAL_POSITION = 42
STS_PRESENT_POSITION = 56
STS_IDS = (1, 2, 3, 4)


@pytest.fixture
def sts(feetech_server: MockServer) -> Iterator[tuple[object, object]]:
    port = scservo_sdk.PortHandler(feetech_server.path)
    assert port.openPort()
    assert port.setBaudRate(BAUD)
    packet = scservo_sdk.PacketHandler(0)  # protocol_end 0: STS/SMS, little-endian words
    try:
        yield port, packet
    finally:
        port.closePort()


def test_scservo_sdk_pings_every_id(sts: tuple[object, object]) -> None:
    port, ph = sts
    for sid in STS_IDS:
        model, result, error = _sdk(lambda sid=sid: ph.ping(port, sid))  # type: ignore[attr-defined]
        assert result == scservo_sdk.COMM_SUCCESS, ph.getTxRxResult(result)  # type: ignore[attr-defined]
        assert error == 0
        assert model == 777  # STS3215
    _, result, _ = ph.ping(port, 9)  # type: ignore[attr-defined]
    assert result == scservo_sdk.COMM_RX_TIMEOUT


def test_scservo_sdk_reads_and_moves_a_joint(sts: tuple[object, object]) -> None:
    port, ph = sts
    present = []
    for sid in STS_IDS:
        pos, result, error = _sdk(lambda sid=sid: ph.read2ByteTxRx(port, sid, STS_PRESENT_POSITION))  # type: ignore[attr-defined]
        assert result == scservo_sdk.COMM_SUCCESS and error == 0
        present.append(pos)
    assert all(0 < p < 4096 for p in present)
    goal = present[0] + 150
    result, error = _sdk(lambda: ph.write2ByteTxRx(port, 1, STS_GOAL_POSITION, goal))  # type: ignore[attr-defined]
    assert result == scservo_sdk.COMM_SUCCESS and error == 0

    def arrived() -> bool:
        pos, res, _ = _sdk(lambda: ph.read2ByteTxRx(port, 1, STS_PRESENT_POSITION))  # type: ignore[attr-defined]
        return bool(res == scservo_sdk.COMM_SUCCESS and abs(pos - goal) <= 4)

    assert _until(arrived), "joint 1 did not reach the goal written by the SDK"


def test_scservo_sdk_sync_write_and_sync_read(sts: tuple[object, object]) -> None:
    port, ph = sts
    reader = scservo_sdk.GroupSyncRead(port, ph, STS_PRESENT_POSITION, 2)
    for sid in STS_IDS:
        assert reader.addParam(sid)
    assert _sdk(lambda: (reader.txRxPacket(), 0))[0] == scservo_sdk.COMM_SUCCESS
    start = [reader.getData(sid, STS_PRESENT_POSITION, 2) for sid in STS_IDS]
    goals = [p + (60 if k % 2 else -60) for k, p in enumerate(start)]
    writer = scservo_sdk.GroupSyncWrite(port, ph, STS_GOAL_POSITION, 2)
    for sid, g in zip(STS_IDS, goals, strict=True):
        assert writer.addParam(sid, [g & 0xFF, (g >> 8) & 0xFF])
    assert writer.txPacket() == scservo_sdk.COMM_SUCCESS

    def arrived() -> bool:
        if reader.txRxPacket() != scservo_sdk.COMM_SUCCESS:
            return False
        now = [reader.getData(sid, STS_PRESENT_POSITION, 2) for sid in STS_IDS]
        return all(abs(a - b) <= 4 for a, b in zip(now, goals, strict=True))

    assert _until(arrived), "sync-written goals were not reached"


# -- Dynamixel 2.0 (dynamixel_sdk) ---------------------------------------------------------
DXL_GOAL_POSITION = 116
DXL_PRESENT_POSITION = 132
DXL_IDS = (1, 2, 3, 4, 5, 6, 7)


@pytest.fixture
def dxl(dynamixel_server: MockServer) -> Iterator[tuple[object, object]]:
    port = dynamixel_sdk.PortHandler(dynamixel_server.path)
    assert port.openPort()
    assert port.setBaudRate(BAUD)
    packet = dynamixel_sdk.PacketHandler(2.0)
    try:
        yield port, packet
    finally:
        port.closePort()


def test_dynamixel_sdk_pings_every_id(dxl: tuple[object, object]) -> None:
    port, ph = dxl
    for sid in DXL_IDS:
        model, result, error = _sdk(lambda sid=sid: ph.ping(port, sid))  # type: ignore[attr-defined]
        assert result == dynamixel_sdk.COMM_SUCCESS, ph.getTxRxResult(result)  # type: ignore[attr-defined]
        assert error == 0
        assert model == 1060  # XL430-W250


def test_dynamixel_sdk_reads_and_moves_a_joint(dxl: tuple[object, object]) -> None:
    port, ph = dxl
    for sid in DXL_IDS:
        pos, result, error = _sdk(lambda sid=sid: ph.read4ByteTxRx(port, sid, DXL_PRESENT_POSITION))  # type: ignore[attr-defined]
        assert result == dynamixel_sdk.COMM_SUCCESS and error == 0
        assert 0 < pos < 4096
    pos, _, _ = _sdk(lambda: ph.read4ByteTxRx(port, 1, DXL_PRESENT_POSITION))  # type: ignore[attr-defined]
    goal = pos - 200
    result, error = _sdk(lambda: ph.write4ByteTxRx(port, 1, DXL_GOAL_POSITION, goal))  # type: ignore[attr-defined]
    assert result == dynamixel_sdk.COMM_SUCCESS and error == 0

    def arrived() -> bool:
        p, res, _ = _sdk(lambda: ph.read4ByteTxRx(port, 1, DXL_PRESENT_POSITION))  # type: ignore[attr-defined]
        return bool(res == dynamixel_sdk.COMM_SUCCESS and abs(p - goal) <= 4)

    assert _until(arrived), "joint 1 did not reach the goal written by the SDK"


def test_dynamixel_sdk_sync_write_and_sync_read(dxl: tuple[object, object]) -> None:
    port, ph = dxl
    reader = dynamixel_sdk.GroupSyncRead(port, ph, DXL_PRESENT_POSITION, 4)
    for sid in DXL_IDS:
        assert reader.addParam(sid)
    assert _sdk(lambda: (reader.txRxPacket(), 0))[0] == dynamixel_sdk.COMM_SUCCESS
    start = [reader.getData(sid, DXL_PRESENT_POSITION, 4) for sid in DXL_IDS]
    goals = [p + (50 if k % 2 else -50) for k, p in enumerate(start)]
    writer = dynamixel_sdk.GroupSyncWrite(port, ph, DXL_GOAL_POSITION, 4)
    for sid, g in zip(DXL_IDS, goals, strict=True):
        assert writer.addParam(sid, list(int(g).to_bytes(4, "little")))
    assert writer.txPacket() == dynamixel_sdk.COMM_SUCCESS

    def arrived() -> bool:
        if reader.txRxPacket() != dynamixel_sdk.COMM_SUCCESS:
            return False
        now = [reader.getData(sid, DXL_PRESENT_POSITION, 4) for sid in DXL_IDS]
        return all(abs(a - b) <= 4 for a, b in zip(now, goals, strict=True))

    assert _until(arrived), "sync-written goals were not reached"


def test_our_bus_reads_the_served_pty(feetech_server: MockServer) -> None:
    """The bus opens the pty the way the runner's separate process would."""
    from hil.bus import open_bus
    from policies.robot import load_robot

    with open_bus(feetech_server.path, "feetech", load_robot("arm4")) as bus:
        assert [h.servo_id for h in bus.scan(range(0, 8))] == [1, 2, 3, 4]
        q = bus.read_joint_positions()
        assert q.shape == (4,)
        assert bus.stats.errors == 0


def test_mock_serve_prints_only_the_path_first() -> None:
    server = MockServer("arm4", "feetech")
    try:
        assert os.path.exists(server.path)
    finally:
        assert server.stop() == 0
