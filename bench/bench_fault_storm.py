"""A long fault storm against the servo bus of every family: what got through, what was
caught, and what it cost.

Run from the repository root::

    python bench/bench_fault_storm.py [--transactions 100000] [--seconds S] [--seed 1]
                                      [--protocols feetech,scs,dynamixel,lx]

Each family's bus runs against a lock-stepped mock robot under the issue's hostile wire
faults (:data:`hil.mock.storm.STORM_FAULTS`: per reply frame 2 % dropped, 5 % corrupted,
2 % behind garbage, 1 % 50 ms late) until it has written ``--transactions`` requests, or for
``--seconds`` of wall time per family if that comes first. Every value the bus returns is
checked against what the mock's servos answered to that very call (see
:mod:`hil.mock.storm`). Printed per family:

* ``transactions`` (requests written, retries included), ``calls`` and ``ok`` (calls that
  returned), ``retries``;
* ``errors``: typed errors raised after the retries, by class;
* ``escapes``: exceptions that were not a ``ServoBusError``; ``wrong``: returned values
  the servos did not send to that call (``stale``: ones an earlier call's answers held);
* what the bus counted (timeouts, broken frames, late frames dropped, mismatched frames,
  drains: waits for late replies before a request they could pass for);
* the faults injected, and simulated and wall-clock seconds.

Lock-step and seeded, so the counts are the same on every machine; only the wall-clock
seconds depend on the machine and its load. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import time

from hil.bus import PROTOCOLS
from hil.mock.storm import STORM_FAULTS, StormReport, run_storm


def _counts(items: dict[str, int]) -> str:
    shown = {k: v for k, v in items.items() if v}
    return ", ".join(f"{k} {v}" for k, v in sorted(shown.items())) or "none"


def show(r: StormReport) -> None:
    s = r.stats
    print(f"{r.protocol} ({r.robot}, seed {r.seed})")
    print(f"  transactions {r.transactions}  calls {r.calls}  ok {r.ok}  "
          f"retries {s['retries']}  failures {s['failures']}")
    print(f"  errors by type: {_counts(dict(r.errors))}")
    print(f"  escapes {r.escaped}  wrong values {r.wrong} of {r.checked} checked "
          f"(stale {r.stale}, worst {r.worst_ticks} ticks)")
    for what, n in sorted(r.escapes.items()):
        print(f"    escaped {n} x {what}")
    for example in r.examples:
        print(f"    wrong: {example}")
    print(f"  bus counted: timeouts {s['timeouts']}, checksum errors {s['checksum_errors']}, "
          f"length errors {s['length_errors']}, malformed {s['malformed']}, "
          f"late frames dropped {s['late_frames']}, mismatched {s['mismatched']}, "
          f"wrong ids {s['wrong_ids']}, drains {s['drains']}, garbage bytes {s['garbage_bytes']}")
    print(f"  injected: {_counts(r.injected)}")
    print(f"  simulated {r.sim_s:.1f} s ({r.sim_s / max(1, r.calls) * 1e3:.2f} ms per call), "
          f"wall {r.wall_s:.1f} s ({r.transactions / max(r.wall_s, 1e-9):.0f} transactions/s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--transactions", type=int, default=100_000,
                        help="requests per family (default 100000)")
    parser.add_argument("--seconds", type=float, default=None,
                        help="wall-clock budget per family (default: none)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--protocols", default=",".join(PROTOCOLS),
                        help="comma-separated families (default: all)")
    args = parser.parse_args()
    protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    f = STORM_FAULTS
    print(f"fault storm: {args.transactions} transactions per family"
          + (f" (at most {args.seconds} s each)" if args.seconds else "")
          + f"; per reply frame drop {f.drop}, corrupt {f.corrupt}, garbage {f.garbage}, "
            f"delay {f.delay} ({f.delay_s * 1e3:.0f} ms); encoder noise {f.encoder_noise} tick")
    total = {"transactions": 0, "escapes": 0, "wrong": 0, "checked": 0}
    t0 = time.perf_counter()
    for protocol in protocols:
        report = run_storm(protocol, args.transactions, seed=args.seed, seconds=args.seconds)
        show(report)
        total["transactions"] += report.transactions
        total["escapes"] += report.escaped
        total["wrong"] += report.wrong
        total["checked"] += report.checked
    print(f"all: {total['transactions']} transactions, {total['escapes']} escapes, "
          f"{total['wrong']} wrong values of {total['checked']} checked, "
          f"{time.perf_counter() - t0:.0f} s wall")


if __name__ == "__main__":
    main()
