"""SerialTransport read timeouts (kept on the port on a coarse grid, waited for exactly) and
exclusive opening."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from firmware_protocol.feetech import FEETECH_STS
from hil.bus import open_bus
from hil.errors import PortBusyError, ServoBusError
from hil.transport import TIMEOUT_STEP_S, open_transport
from policies.robot import load_robot


def test_nearby_timeouts_reuse_the_port_timeout() -> None:
    with open_transport("simservo://arm4?protocol=feetech&realtime=0") as t:
        frame = FEETECH_STS.ping(1)
        reply_len = FEETECH_STS.expected_replies(frame).total_length
        for timeout in (0.01049, 0.01048, 0.01041):
            t.write(frame)
            assert len(t.read(reply_len, timeout)) == reply_len
            assert t.port.timeout == pytest.approx(0.010)


def test_an_empty_read_waits_the_whole_timeout() -> None:
    with open_transport("simservo://arm4?protocol=feetech&realtime=0") as t:
        for timeout in (0.01049, 0.0023):
            start = t.clock()
            assert t.read(6, timeout) == b""
            assert t.clock() - start == pytest.approx(timeout, abs=1e-9)


def test_a_reply_after_the_port_timeout_is_still_read() -> None:
    # The reply comes 1.5 ms late: past the port's 1 ms timeout, within the caller's 1.9 ms.
    url = "simservo://arm4?protocol=feetech&realtime=0&delay=1&delay_s=0.0015"
    with open_transport(url) as t:
        frame = FEETECH_STS.ping(1)
        reply_len = FEETECH_STS.expected_replies(frame).total_length
        t.write(frame)
        start = t.clock()
        data = t.read(reply_len, 0.0019)
        assert len(data) == reply_len
        assert TIMEOUT_STEP_S < t.clock() - start < 0.0019


def test_short_and_long_timeouts_are_set_as_asked() -> None:
    with open_transport("simservo://arm4?protocol=feetech&realtime=0") as t:
        t.read(1, 0.0004)
        assert t.port.timeout == pytest.approx(0.0004)
        t.read(1, 2.5)
        assert t.port.timeout == pytest.approx(2.5)


@pytest.mark.skipif(sys.platform == "win32", reason="pseudo-terminals are POSIX")
def test_a_port_is_opened_exclusively() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    try:
        with open_transport(path, baudrate=115200):
            with pytest.raises(PortBusyError, match=f"port {path} is busy") as info:
                open_transport(path, baudrate=115200)
            assert info.value.port == path and isinstance(info.value, ServoBusError)
            # The bus on top says the same: a typed error naming the port.
            with pytest.raises(PortBusyError, match=path):
                open_bus(path, "lx", load_robot("arm4"))
        with open_transport(path, baudrate=115200) as again:  # free once closed
            assert again.is_open
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.skipif(sys.platform == "win32", reason="pseudo-terminals are POSIX")
def test_a_second_process_is_told_the_port_is_busy() -> None:
    master, slave = os.openpty()
    path = os.ttyname(slave)
    code = ("import sys\n"
            "from hil.errors import PortBusyError\n"
            "from hil.transport import open_transport\n"
            "try:\n"
            "    open_transport(sys.argv[1], baudrate=115200)\n"
            "except PortBusyError as err:\n"
            "    print(type(err).__name__, err.port)\n")
    try:
        with open_transport(path, baudrate=115200):
            out = subprocess.run([sys.executable, "-c", code, path], capture_output=True,
                                 text=True, timeout=60, check=True)
        assert out.stdout.split() == ["PortBusyError", path], out.stderr
    finally:
        os.close(master)
        os.close(slave)


def test_in_process_url_ports_may_be_opened_twice() -> None:
    # Handlers such as loop:// and the mock's simservo:// take the option and ignore it.
    with open_transport("loop://") as a, open_transport("loop://") as b:
        assert a.is_open and b.is_open
