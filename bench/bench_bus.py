"""Servo-bus control-cycle throughput against the mock robot, beside the line-rate limit.

Run from the repository root::

    python bench/bench_bus.py [--repeats 5] [--seconds 0.5]

One cycle is what a control loop does each tick: a sync read of every present position
and a sync write of every goal (position and speed). Figures are medians over
``--repeats`` runs of cycles per second, wall clock, for 4 and 7 servos at 1 Mbaud:

* ``modelled``: the mock in real time with byte and return-delay times modelled, so the
  figure can only approach the limit; the issue's target is 80 % of it;
* ``timing off``: the mock answers at once, so the figure is the software's own ceiling
  (bus, protocol, mock and physics in one process);
* ``limit``: ``1 / cycle time`` from the byte counts of the frames the bus sends and the
  replies they draw (10 bits per byte at 1 Mbaud), plus the servos' return delays
  (Feetech STS factory value 0, Dynamixel X 250 = 500 us per reply). ``bytes only``
  leaves the return delays out.

Nothing is asserted; the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import statistics
import time

from hil.bus import BusConfig, ServoBus, open_bus
from hil.mock import MockRobot
from policies.robot import load_robot

BAUD = 1_000_000
BITS_PER_BYTE = 10


def cycle_bytes(bus: ServoBus) -> tuple[int, int]:
    """Bytes on the wire for one cycle of ``bus`` (requests plus replies) and the number of
    replies, from the very frames the bus encodes."""
    p = bus.profile
    proto = bus.protocol
    reg = p.present_position
    read = proto.sync_read(reg.address, reg.size, bus.ids)
    replies = proto.expected_replies(read)
    start, length = ServoBus._span([p.goal_position, p.goal_speed])
    write = proto.sync_write(start, {i: bytes(length) for i in bus.ids})
    return len(read) + replies.total_length + len(write), len(replies.frames)


def measure(bus: ServoBus, seconds: float) -> float:
    """Cycles per second (wall clock) over about ``seconds``."""
    q = bus.read_joint_positions()
    n = 0
    t0 = time.perf_counter()
    end = t0 + seconds
    while True:
        q = bus.read_joint_positions()
        bus.write_joint_positions(q)
        n += 1
        if n % 20 == 0 and time.perf_counter() >= end:
            break
    return n / (time.perf_counter() - t0)


def run(protocol: str, robot: str, timing: bool, repeats: int, seconds: float) -> tuple[float, ServoBus]:
    model = load_robot(robot)
    rates = []
    with MockRobot(model, protocol, realtime=True, timing=timing, baud=BAUD) as mock, \
            open_bus(mock.url, protocol, model, config=BusConfig(baudrate=BAUD)) as bus:
        for _ in range(repeats):
            rates.append(measure(bus, seconds))
        assert bus.stats.errors == 0, bus.stats
        return statistics.median(rates), bus


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=0.5)
    args = parser.parse_args()
    print(f"servo bus: sync read + sync write cycles/s at {BAUD} baud, "
          f"median of {args.repeats} x {args.seconds} s")
    print(f"{'protocol':<10} {'servos':>6} {'bytes':>6} {'bytes only':>11} {'limit':>8} "
          f"{'modelled':>9} {'ratio':>6} {'timing off':>11} {'x limit':>8}")
    for protocol, robot, delay in (("feetech", "arm4", 0.0), ("feetech", "arm7", 0.0),
                                   ("dynamixel", "arm4", 0.0005), ("dynamixel", "arm7", 0.0005)):
        modelled, bus = run(protocol, robot, True, args.repeats, args.seconds)
        off, _ = run(protocol, robot, False, args.repeats, args.seconds)
        n_bytes, n_replies = cycle_bytes(bus)
        wire = n_bytes * BITS_PER_BYTE / BAUD
        bytes_only = 1.0 / wire
        limit = 1.0 / (wire + n_replies * delay)
        print(f"{protocol:<10} {len(bus.ids):>6} {n_bytes:>6} {bytes_only:>11.0f} {limit:>8.0f} "
              f"{modelled:>9.0f} {modelled / limit:>6.2f} {off:>11.0f} {off / limit:>8.2f}")


if __name__ == "__main__":
    main()
