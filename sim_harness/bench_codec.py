"""``uwb-swarm bench codec``: microseconds per decode and encode of each wire message.

Messages timed: the RangeReport of one agent in a swarm of N = 8, 16, 32 (``--sizes``; N - 1
measurements), a Ballot naming two suspects and the AgentState of an 8-node swarm. Every message is
checked to decode back equal to itself before it is timed.

Baseline, measured in the same run: msgpack alone. ``unpackb`` is the msgpack step of
:func:`protocol.codec.decode` (same options, no validation, no message objects) and ``packb`` packs the
already-built wire structure, so ``dec/unp`` and ``enc/pack`` say how much validation and the message
classes add on top of the floor. Each of the ``--frames`` rounds (default 30) times :data:`CALLS_PER_ROUND`
calls of each of the four functions of every message in turn, so that load from other processes falls on
all of them alike; the table shows medians over the rounds. Times are the benchmark thread's CPU time
(:func:`time.thread_time`): on a machine busy with other processes, wall time also counts the time the
thread waited for a core, more for longer calls (a round of signature checks spans several of the
scheduler's time slices, a round of decodes of a small message often none).

A second table times signed envelopes (:mod:`protocol.signing`) of the range reports and the ballot:
``seal`` (sign on the sender), ``open`` (every check and the signature on a receiver, as an agent of a
signed swarm does before decoding), ``open+dec`` (that and :func:`protocol.codec.decode` of the message
inside), ``decode`` alone again as the baseline, and what signing adds per message: on the sender
(``seal``), on each receiver (``open``) and both together.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgpack

from agent.cli import CliError
from protocol.codec import MAX_MEASUREMENTS, _unpack, decode, encode
from protocol.keys import Channel, SwarmKeys
from protocol.messages import AgentState, Ballot, Measurement, Message, RangeReport, Suspect
from protocol.signing import Roster, RosterEntry, Sealer, SigningKey, Verifier

ESTIMATION_DEFAULT_SIZES = "4,8,16,32,64"
"""The bench parser's shared ``--sizes`` default (the estimation benchmark's); codec sizes then default
to :data:`CODEC_SIZES`."""
CODEC_SIZES = (8, 16, 32)
"""Swarm sizes whose range reports are timed by default (7, 15 and 31 measurements)."""
CALLS_PER_ROUND = 100
"""Calls of each function timed together in one round (one call is too short to time on its own)."""


@dataclass(frozen=True)
class CodecBenchRow:
    """Timings of one message."""

    message: str
    """What was timed, e.g. ``RangeReport 15 meas``."""
    size_bytes: int
    """Encoded size."""
    decode_us: float
    """Median microseconds per :func:`protocol.codec.decode`."""
    unpack_us: float
    """Median microseconds per msgpack unpack of the same bytes with the decoder's options (the floor)."""
    encode_us: float
    """Median microseconds per :func:`protocol.codec.encode`."""
    pack_us: float
    """Median microseconds per msgpack pack of the wire structure (the floor)."""


def range_report(n: int) -> RangeReport:
    """Node ``"1"``'s report in an ``n``-node swarm: one measurement to each other node."""
    return RangeReport(
        node="1",
        seq=4711,
        t=1234.567,
        measurements=tuple(Measurement(str(p), 2.0 + 0.37 * p, 1234.5 + 0.001 * p) for p in range(2, n + 1)),
    )


def ballot() -> Ballot:
    """A ballot naming two suspects."""
    return Ballot(voter="1", epoch=812, suspects=(Suspect("5", 3.25), Suspect("7", 1.5)))


def agent_state(n: int = 8) -> AgentState:
    """The state of an ``n``-node swarm in which node ``"5"`` is excluded."""
    nodes = tuple(str(i) for i in range(1, n + 1))
    return AgentState(
        node="1",
        t=99.5,
        positions={k: (0.5 * i, 2.0 * i) for i, k in enumerate(nodes)},
        excluded=("5",),
        scores={k: 0.1 * i for i, k in enumerate(nodes)},
        ballots={k: ("5",) for k in nodes if k != "5"},
        members=nodes,
        counters={"rx.ranges": 1200, "rx.ballots": 80, "invalid.stale": 3},
        frame_ms={"median": 1.8, "p99": 4.2, "last": 2.0},
        epoch=17,
    )


def bench_messages(sizes: tuple[int, ...] = CODEC_SIZES) -> list[tuple[str, Message]]:
    """The messages the benchmark times, with their labels."""
    reports = [(f"RangeReport {n - 1} meas", range_report(n)) for n in sizes]
    return [*reports, ("Ballot 2 suspects", ballot()), ("AgentState 8 nodes", agent_state())]


def _round_us(fn: Callable[[], object], calls: int) -> float:
    start = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - start) / calls * 1e6


def _functions(msg: Message, data: bytes) -> tuple[Callable[[], object], ...]:
    """Decode, its msgpack floor, encode, its msgpack floor."""
    cls = type(msg)
    wire = msgpack.unpackb(data)
    return (
        lambda: decode(data, cls),
        lambda: _unpack(data),
        lambda: encode(msg),
        lambda: msgpack.packb(wire, use_bin_type=True, use_single_float=False),
    )


def measure(
    messages: list[tuple[str, Message]], rounds: int, calls: int = CALLS_PER_ROUND
) -> list[CodecBenchRow]:
    """Time decode, unpack, encode and pack of every message over ``rounds`` rounds of ``calls`` calls.

    A round times every function of every message once, so that load from other processes during the
    run falls on all of them alike.

    Raises:
        AssertionError: a message does not decode back equal to itself (its timings would mean nothing).
    """
    cases = []
    for label, msg in messages:
        data = encode(msg)
        if decode(data, type(msg)) != msg:
            raise AssertionError(f"{label}: decode(encode(msg)) != msg")
        functions = _functions(msg, data)
        cases.append((label, len(data), functions, [[] for _ in functions]))
    for _ in range(max(rounds, 1)):
        for _, _, functions, times in cases:
            for fn, out in zip(functions, times, strict=True):
                out.append(_round_us(fn, calls))
    return [
        CodecBenchRow(label, size, *(statistics.median(t) for t in times)) for label, size, _, times in cases
    ]


@dataclass(frozen=True)
class SignedBenchRow:
    """Timings of one message in a signed envelope."""

    message: str
    """What was timed."""
    size_bytes: int
    """Size of the signed envelope."""
    overhead_bytes: int
    """Bytes the envelope adds to the message."""
    seal_us: float
    """Median microseconds per :meth:`protocol.signing.Sealer.seal` (encoding not included)."""
    open_us: float
    """Median microseconds per :meth:`protocol.signing.Verifier.open` (every check and the signature)."""
    open_decode_us: float
    """Median microseconds per open and decode of the message inside."""
    decode_us: float
    """Median microseconds per decode of the unsigned message (the baseline)."""


def measure_signed(
    messages: list[tuple[str, Message]], rounds: int, calls: int = CALLS_PER_ROUND
) -> list[SignedBenchRow]:
    """Time seal, open, open + decode and decode alone of the range reports and ballots in ``messages``.

    Each open gets an envelope with a new sequence number (a receiver refuses replays), all sealed before
    the timing starts.

    Raises:
        AssertionError: an envelope does not open to its message.
    """
    keys = SwarmKeys("bench")
    key = SigningKey.from_seed(bytes(range(32)))
    roster = Roster.of([RosterEntry("1", (key.public_raw,))])
    cases = []
    for label, msg in messages:
        if not isinstance(msg, RangeReport | Ballot):
            continue
        channel = Channel.RANGES if isinstance(msg, RangeReport) else Channel.BALLOT
        key_expr = keys.key("1", channel)
        inner = encode(msg)
        sealer = Sealer("1", "bench", key, boot=1_700_000_000_000_000)
        envelopes = iter([sealer.seal(inner, key_expr) for _ in range((2 * max(rounds, 1) + 1) * calls)])
        verifier = Verifier("bench", roster)
        first = next(envelopes)
        if decode(verifier.open(first, key_expr, "1", channel, 0.0), type(msg)) != msg:
            raise AssertionError(f"{label}: the signed envelope does not open to its message")
        cls = type(msg)
        functions = (
            lambda inner=inner, s=sealer, k=key_expr: s.seal(inner, k),
            lambda v=verifier, e=envelopes, k=key_expr, c=channel: v.open(next(e), k, "1", c, 0.0),
            lambda v=verifier, e=envelopes, k=key_expr, c=channel, cls=cls: decode(
                v.open(next(e), k, "1", c, 0.0), cls
            ),
            lambda inner=inner, cls=cls: decode(inner, cls),
        )
        cases.append((label, len(first), len(first) - len(inner), functions, [[] for _ in functions]))
    for _ in range(max(rounds, 1)):
        for *_, functions, times in cases:
            for fn, out in zip(functions, times, strict=True):
                out.append(_round_us(fn, calls))
    return [
        SignedBenchRow(label, size, extra, *(statistics.median(t) for t in times))
        for label, size, extra, _, times in cases
    ]


def format_signed_rows(rows: list[SignedBenchRow]) -> str:
    """The signed-envelope table."""
    head = (
        f"{'signed message':<22} {'bytes':>5} {'+bytes':>6} {'seal us':>7} {'open us':>7} "
        f"{'open+dec us':>11} {'decode us':>9} {'x decode':>8} "
        f"{'added: sender':>13} {'receiver':>8} {'both':>6}"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"{r.message:<22} {r.size_bytes:>5} {r.overhead_bytes:>6} {r.seal_us:>7.1f} {r.open_us:>7.1f} "
            f"{r.open_decode_us:>11.1f} {r.decode_us:>9.1f} {r.open_decode_us / r.decode_us:>8.1f} "
            f"{r.seal_us:>13.1f} {r.open_decode_us - r.decode_us:>8.1f} "
            f"{r.seal_us + r.open_decode_us - r.decode_us:>6.1f}"
        )
    return "\n".join(lines)


def format_rows(rows: list[CodecBenchRow]) -> str:
    """The benchmark table."""
    head = (
        f"{'message':<22} {'bytes':>5} {'decode us':>9} {'unpackb us':>10} {'dec/unp':>7} "
        f"{'encode us':>9} {'packb us':>8} {'enc/pack':>8}"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"{r.message:<22} {r.size_bytes:>5} {r.decode_us:>9.1f} {r.unpack_us:>10.1f} "
            f"{r.decode_us / r.unpack_us:>7.1f} {r.encode_us:>9.1f} {r.pack_us:>8.1f} "
            f"{r.encode_us / r.pack_us:>8.1f}"
        )
    return "\n".join(lines)


def _sizes(args: argparse.Namespace) -> tuple[int, ...]:
    raw = getattr(args, "sizes", None)
    if not raw or raw == ESTIMATION_DEFAULT_SIZES:
        return CODEC_SIZES
    try:
        sizes = tuple(int(x) for x in str(raw).split(",") if x.strip())
    except ValueError:
        sizes = ()
    if not sizes or any(not 1 <= n <= MAX_MEASUREMENTS + 1 for n in sizes):
        raise CliError(f"--sizes for codec: node counts from 1 to {MAX_MEASUREMENTS + 1}, got {raw!r}")
    return sizes


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    sizes = _sizes(args)
    rounds = max(int(getattr(args, "frames", 30)), 1)
    print(
        f"codec benchmark: median over {rounds} rounds of {CALLS_PER_ROUND} calls, microseconds per call; "
        "unpackb/packb: msgpack alone (the floor)"
    )
    print(format_rows(measure(bench_messages(sizes), rounds)))
    print()
    print(
        "signed envelopes (Ed25519, cryptography): seal on the sender, open (checks and signature) on each "
        "receiver; added = what signing costs per message, microseconds"
    )
    print(format_signed_rows(measure_signed(bench_messages(sizes), rounds)))
    return 0
