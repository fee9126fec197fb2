"""Bus configuration (retry, timeout and backoff policy, set once) and the timing math.

A transaction's reply timeout is computed, never a magic number::

    timeout = (request_bytes [+ echo] + reply_bytes) * bits_per_byte / baud
              + replies * return_delay_s + margin_s

``bits_per_byte`` is 10 for 8N1 (start bit, 8 data bits, stop bit). ``return_delay_s`` is the
delay each servo waits before answering (Feetech/Dynamixel register "return delay time",
2 us per unit; the Dynamixel X factory value 250 means 500 us). ``margin_s`` covers the host
side: OS scheduling and the USB adapter's latency (an FTDI adapter holds received bytes for
up to its latency timer, 16 ms by default; set it to 1 ms, see :mod:`hil.transport`).

Late replies: the protocols carry no sequence number, so a reply that comes after its
deadline looks exactly like the answer to the next request of the same shape (same servo,
same size, same LX command). The bus remembers each reply it stopped waiting for, for
``late_reply_s`` past the deadline, and before it sends a request such a reply could pass
for, it reads and drops input until that reply has come or its time is up. Replies of
another shape are told apart by their size and command and dropped. A reply later than
``late_reply_s`` past its deadline is beyond what the bus can recognise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar, Literal

from hil.fields import Choice, ConfigFieldError, Flag, Number, Rule, check_fields

BITS_PER_BYTE_8N1 = 10


@dataclass(frozen=True)
class BusConfig:
    """Timing and retry policy of one bus; frozen, built once.

    Attributes (seconds unless stated), each within a stated range (:attr:`FIELD_RULES`):
        baudrate: line rate (bit/s) the port is opened at, 9600 to 12 Mbaud (the slowest rate
            of any family's servos to the fastest USB adapter's).
        bits_per_byte: bits on the wire per byte (10 for 8N1; 11 or 12 with parity or two
            stop bits).
        return_delay_s: each servo's configured delay before its reply, at most 1 ms (the
            register's largest, 254 units of 2 us, is 0.508 ms).
        margin_s: added to every computed timeout (host scheduling, USB latency), at most 0.5 s.
        retries: extra attempts after a failed transaction (a sync read re-asks only the
            servos whose replies are missing), at most 50.
        backoff_s: wait before the first retry (at most 0.1 s); multiplied by
            ``backoff_factor`` (1 to 10) each retry.
        backoff_factor: growth of the backoff.
        call_budget_s: upper bound on the time one call may spend over all its attempts, more
            than 0 and at most 5 s: a control loop whose bus call takes longer than that is
            blind, and a stop request waits for it (see :class:`~hil.bus.ServoBus`).
        scan_timeout_s: how long a scan waits for each ping (and a broadcast ping collects),
            at most 1 s.
        late_reply_s: how long past its deadline a reply the bus gave up on may still
            arrive (see the module docstring); a request it could be taken for waits for
            it, up to this long. The default is three times an FTDI adapter's default
            latency timer (16 ms), the usual reason for a reply to reach the host late;
            it must be shorter than ``call_budget_s`` (and at most 1 s).
        echo: the adapter is single-wire half duplex and hears its own requests.
        replies_to_writes: the servos' status return level makes them answer writes
            (Feetech level 1, Dynamixel level 2: the factory settings).
        status_errors: ``"raise"`` a :class:`~hil.errors.ServoStatusError` when a reply
            carries error flags, or only ``"count"`` them in the statistics.

    Within these ranges one call lasts at most ``call_budget_s`` plus one attempt (its
    timeout at the slowest rate: well under a second for a few servos), whatever the wire
    does; a bad value is a :class:`~hil.fields.ConfigFieldError` naming the field.
    """

    baudrate: int = 1_000_000
    bits_per_byte: int = BITS_PER_BYTE_8N1
    return_delay_s: float = 0.0005
    margin_s: float = 0.010
    retries: int = 4
    backoff_s: float = 0.0005
    backoff_factor: float = 2.0
    call_budget_s: float = 0.25
    scan_timeout_s: float = 0.015
    late_reply_s: float = 0.05
    echo: bool = False
    replies_to_writes: bool = True
    status_errors: Literal["raise", "count"] = "raise"

    FIELD_RULES: ClassVar[dict[str, Rule]] = {
        "baudrate": Number(ge=9600, le=12_000_000, integer=True),
        "bits_per_byte": Number(ge=10, le=12, integer=True),
        "return_delay_s": Number(ge=0, le=0.001),
        "margin_s": Number(ge=0, le=0.5),
        "retries": Number(ge=0, le=50, integer=True),
        "backoff_s": Number(ge=0, le=0.1),
        "backoff_factor": Number(ge=1, le=10),
        "call_budget_s": Number(gt=0, le=5),
        "scan_timeout_s": Number(ge=0, le=1),
        "late_reply_s": Number(ge=0, le=1),
        "echo": Flag(),
        "replies_to_writes": Flag(),
        "status_errors": Choice(("raise", "count")),
    }

    def __post_init__(self) -> None:
        check_fields(self, self.FIELD_RULES)
        if self.late_reply_s >= self.call_budget_s:
            raise ConfigFieldError(type(self).__name__, "late_reply_s",
                                   f"a time shorter than call_budget_s ({self.call_budget_s:g})",
                                   self.late_reply_s)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BusConfig:
        """Build from a mapping (a YAML/JSON section); unknown keys are named in the error."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"BusConfig: unknown field(s) {unknown}; allowed: {sorted(known)}")
        return cls(**data)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    # -- timing -------------------------------------------------------------------------
    def byte_time_s(self, n_bytes: int, baudrate: int | None = None) -> float:
        """Seconds ``n_bytes`` take on the wire at ``baudrate`` (default: the configured one)."""
        return n_bytes * self.bits_per_byte / float(baudrate or self.baudrate)

    def reply_timeout_s(self, request_bytes: int, reply_bytes: int, replies: int,
                        baudrate: int | None = None) -> float:
        """Deadline, from the moment a request is written, for all its replies to arrive."""
        echo = request_bytes if self.echo else 0
        wire = self.byte_time_s(request_bytes + echo + reply_bytes, baudrate)
        return wire + replies * self.return_delay_s + self.margin_s

    def backoff_before(self, retry: int) -> float:
        """Wait before retry number ``retry`` (1-based)."""
        return self.backoff_s * self.backoff_factor ** (retry - 1)


@dataclass
class BusStats:
    """Counters of one bus since it was opened (or :meth:`reset`).

    ``transactions``: requests sent (retries included); ``timeouts``: attempts that ended
    with replies missing; ``checksum_errors``/``length_errors``/``malformed``: broken reply
    frames; ``wrong_ids``: replies from servos that were not asked; ``late_frames``:
    intact replies to requests the bus had given up on, recognised and dropped;
    ``mismatched``: intact replies from an asked servo that fit neither the request nor a
    late reply (wrong size or command), dropped; ``drains``: times the bus waited for late
    replies before a request they could have passed for; ``echoes``: own requests heard
    back; ``garbage_bytes``: bytes that could not start a frame; ``retries``: attempts
    after the first; ``status_errors``: replies with error flags; ``failures``: calls that
    raised after exhausting their retries.
    """

    transactions: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    length_errors: int = 0
    malformed: int = 0
    wrong_ids: int = 0
    late_frames: int = 0
    mismatched: int = 0
    drains: int = 0
    echoes: int = 0
    garbage_bytes: int = 0
    retries: int = 0
    status_errors: int = 0
    failures: int = 0

    def reset(self) -> None:
        for f in fields(self):
            setattr(self, f.name, 0)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def errors(self) -> int:
        """Every counted fault (timeouts and broken, foreign, late or mismatched frames)."""
        return (self.timeouts + self.checksum_errors + self.length_errors + self.malformed
                + self.wrong_ids + self.late_frames + self.mismatched)
