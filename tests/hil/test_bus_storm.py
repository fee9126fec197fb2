"""A fault storm against the bus of every family: seeded, lock-stepped, every returned value
checked against what the mock's servos answered to that very call (see hil/mock/storm.py).

The mix is the issue's hostile one (2 % of replies dropped, 5 % corrupted, 2 % behind garbage,
1 % 50 ms late) over more than 20 000 transactions in all. Nothing may escape the bus but a
``ServoBusError``, and no value may be one the servos did not send in answer to the call
that returned it.
"""

from __future__ import annotations

from collections import Counter

import pytest

from hil.bus import PROTOCOLS
from hil.mock.storm import STORM_FAULTS, run_storm

TRANSACTIONS = {"feetech": 6000, "scs": 4000, "dynamixel": 6000, "lx": 5000}
SEED = 11


def test_the_storms_add_up_to_20k_transactions() -> None:
    assert set(TRANSACTIONS) == set(PROTOCOLS)
    assert sum(TRANSACTIONS.values()) >= 20_000


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_fault_storm_returns_only_what_the_servos_answered(protocol: str) -> None:
    report = run_storm(protocol, TRANSACTIONS[protocol], seed=SEED, faults=STORM_FAULTS)
    assert report.transactions >= TRANSACTIONS[protocol]
    assert report.escapes == Counter(), f"exceptions escaped the bus: {dict(report.escapes)}"
    assert report.wrong == 0, (f"{report.wrong} of {report.checked} values were not what the "
                               f"servos answered ({report.stale} stale): {report.examples}")
    # It was a storm: every fault struck, replies came late and were dropped...
    for fault in ("dropped", "corrupted", "garbage", "delayed"):
        assert report.injected[fault] > 0, fault
    assert report.stats["late_frames"] > 0
    assert report.stats["timeouts"] > 0 and report.stats["checksum_errors"] > 0
    # ...and the bus still did its job: retries carried nearly every call through.
    assert report.ok >= 0.98 * report.calls, dict(report.errors)
    assert report.checked > 2 * report.ok


def test_fault_storm_is_deterministic() -> None:
    first = run_storm("feetech", 600, seed=3)
    again = run_storm("feetech", 600, seed=3)
    other = run_storm("feetech", 600, seed=4)
    assert first.stats == again.stats and first.injected == again.injected
    assert (first.calls, first.ok, first.checked) == (again.calls, again.ok, again.checked)
    assert first.injected != other.injected

