"""Binary encoding of :mod:`protocol.messages` with msgpack, strict validation, and replay protection.

Wire layout (version 1 of every message)
=======================================

A payload is exactly one msgpack object, at most :data:`MAX_PAYLOAD_BYTES` bytes, with nothing after it::

    envelope  = [type, version, body]              array of 3
    type      = uint                               1 RangeReport, 2 Ballot, 3 AgentState
    version   = uint                               1 for every type today
    body      = array, positional, layout per type below

    RangeReport v1 body = [node, seq, t, measurements]
        node         str    node id of the reporter (the initiator of every measurement)
        seq          uint   per-sender sequence number
        t            float  report time, seconds
        measurements array of at most MAX_MEASUREMENTS entries [peer, range_m, t]
            peer     str    node id of the responder, != node
            range_m  float  metres, 0 <= range_m <= protocol.types.MAX_RANGE_M
            t        float  measurement time, seconds

    Ballot v1 body = [voter, epoch, suspects]
        voter        str    node id of the voter
        epoch        uint   voting epoch
        suspects     array of at most MAX_NODES entries [node, score], node ids pairwise distinct
            node     str    node id
            score    float  anomaly score

    AgentState v1 body = [node, t, positions, excluded, scores, ballots, members, counters, frame_ms, epoch]
        node         str    node id of the answering agent
        t            float  snapshot time, seconds
        positions    map    node id -> [x, y] floats, metres          (at most MAX_NODES entries)
        excluded     array  node ids, pairwise distinct                 (at most MAX_NODES)
        scores       map    node id -> float                            (at most MAX_NODES entries)
        ballots      map    voter id -> array of distinct node ids      (at most MAX_NODES entries, each
                                                                        array at most MAX_NODES)
        members      array  node ids, pairwise distinct                 (at most MAX_NODES)
        counters     map    name -> uint <= MAX_UINT                    (at most MAX_NAMED_VALUES entries)
        frame_ms     map    name -> float >= 0                          (at most MAX_NAMED_VALUES entries)
        epoch        uint   current voting epoch

Types and values:

- ``str`` is msgpack str (UTF-8); bin, ext and nil are never valid anywhere. Node ids match
  ``[A-Za-z0-9_.-]{1,32}`` (:func:`protocol.types.is_valid_node_id`); counter and statistic names match
  :data:`NAME_PATTERN`. Map keys are always str and never repeat within one map.
- ``uint`` is any msgpack integer format holding a value in ``[0, MAX_UINT]`` (2**63 - 1, so it fits a
  C ``int64_t``/``uint64_t``); booleans are not integers.
- ``float`` is msgpack float 64 as written by :func:`encode`; a decoder also accepts float 32 and any
  integer format in its place. NaN and infinities are rejected everywhere.
- Map entries are written sorted by key; readers must not depend on the order.

Example: a RangeReport from node ``"1"``, seq 7, t 12.5, one measurement to ``"2"`` of 3.25 m at t 12.4
(38 bytes)::

    93                          envelope: array of 3
    01 01                       type 1 (RangeReport), version 1
    94                          body: array of 4
    a1 31                       node "1"
    07                          seq 7
    cb 40 29 00 00 00 00 00 00  t 12.5 (float 64)
    91                          measurements: array of 1
    93 a1 32                    [peer "2",
    cb 40 0a 00 00 00 00 00 00   range_m 3.25,
    cb 40 28 cc cc cc cc cc cd   t 12.4]

A signed swarm wraps these payloads in signed envelopes (``[16, 1, ...]``, an array of 8: see
:mod:`protocol.signing`); :func:`decode` does not read them (``bad_envelope``), the envelope is opened and
its signature checked first and the payload inside is then decoded here.

Every violation of this layout raises :class:`~protocol.errors.ProtocolError` with a
:class:`~protocol.errors.ProtocolErrorReason` and the path of the offending field; :func:`decode` never
raises any other exception, whatever bytes it is given. :func:`encode` validates with the same rules,
so whatever it writes, :func:`decode` reads back equal.
"""

from __future__ import annotations

import math
import numbers
import re
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, NoReturn, TypeVar, overload

import msgpack

from protocol.errors import ProtocolError
from protocol.errors import ProtocolErrorReason as R
from protocol.messages import (
    MESSAGE_TYPES,
    AgentState,
    Ballot,
    Measurement,
    Message,
    RangeReport,
    Suspect,
)
from protocol.types import MAX_RANGE_M, is_valid_node_id

MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest payload :func:`decode` accepts and :func:`encode` produces."""
MAX_NODES = 256
"""Largest number of nodes a swarm message may list (suspects, members, positions, ...)."""
MAX_MEASUREMENTS = MAX_NODES - 1
"""Largest number of measurements in one :class:`RangeReport` (one per other node)."""
MAX_NAMED_VALUES = 256
"""Largest number of entries in :attr:`AgentState.counters` and in :attr:`AgentState.frame_ms`."""
MAX_UINT = 2**63 - 1
"""Largest sequence number, epoch or counter value."""
NAME_PATTERN = re.compile(r"[A-Za-z0-9_.:-]{1,64}")
"""Valid counter and statistic names: 1 to 64 letters, digits, ``_``, ``.``, ``:`` or ``-``."""

SUPPORTED_VERSIONS: dict[int, frozenset[int]] = {
    code: frozenset({cls.VERSION}) for code, cls in MESSAGE_TYPES.items()
}
"""Type code -> the layout versions this decoder reads."""

# Limits handed to msgpack itself. They are deliberately looser than the protocol limits so that a
# slightly-too-long id or list is reported as BAD_NODE_ID/TOO_MANY with its field path, while absurd
# sizes are stopped inside msgpack before any object is built.
# (They are passed to msgpack.unpackb as literal keywords: expanding a dict of them costs more than
# unpacking a small message.)
_UNPACK_MAX_BYTES = 1024
_UNPACK_MAX_ITEMS = 4 * MAX_NODES
_DETAIL_REPR_CHARS = 48
_INF = math.inf

M = TypeVar("M", RangeReport, Ballot, AgentState)


class _Map(list):
    """A decoded msgpack map kept as its list of ``(key, value)`` pairs, so repeated keys stay visible."""

    __slots__ = ()


# ---------------------------------------------------------------------------------------------------
# Public API


def encode(msg: Message) -> bytes:
    """Serialize ``msg`` to its wire form (see the module docstring).

    Raises:
        ProtocolError: a field violates the contract (same rules as :func:`decode`), or the encoded
            message would exceed :data:`MAX_PAYLOAD_BYTES` (reason ``OVERSIZE``).
        TypeError: ``msg`` is not a protocol message.
    """
    cls = type(msg)
    if MESSAGE_TYPES.get(getattr(cls, "TYPE", None)) is not cls:
        raise TypeError(f"not a protocol message: {cls.__name__}")
    checked = _PARSERS[(cls.TYPE, cls.VERSION)](_to_wire(msg, _pairs_map), cls.__name__)
    data = msgpack.packb(
        [cls.TYPE, cls.VERSION, _to_wire(checked, _sorted_map)], use_bin_type=True, use_single_float=False
    )
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ProtocolError(
            R.OVERSIZE, cls.__name__, f"encoded size {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}"
        )
    return data


@overload
def decode(data: bytes | bytearray | memoryview, expected: None = None) -> Message: ...
@overload
def decode(data: bytes | bytearray | memoryview, expected: type[M]) -> M: ...
def decode(data: bytes | bytearray | memoryview, expected: type[Message] | None = None) -> Message:
    """Parse and validate one wire payload.

    Args:
        data: the payload bytes.
        expected: when given, the message must be of this class (otherwise ``UNEXPECTED_TYPE``).

    Returns:
        The decoded message, with every field validated and floats as ``float``.

    Raises:
        ProtocolError: for any violation of the wire contract; no other exception escapes.
    """
    if type(data) is bytes:
        size = len(data)
    elif isinstance(data, bytes | bytearray | memoryview):
        size = len(data) if not isinstance(data, memoryview) else data.nbytes
    else:
        _fail(R.WRONG_TYPE, "payload", f"expected bytes, got {type(data).__name__}")
    if size > MAX_PAYLOAD_BYTES:
        _fail(R.OVERSIZE, "payload", f"{size} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = _unpack(data)
    except Exception as exc:  # msgpack raises many types (ValueError, OutOfData, StackError, ...)
        raise ProtocolError(R.NOT_MSGPACK, "payload", f"{type(exc).__name__}: {exc}") from exc

    if type(obj) is not list or len(obj) != 3:
        _fail(R.BAD_ENVELOPE, "envelope", f"expected [type, version, body], got {_brief(obj)}")
    code, version, body = obj
    if type(code) is not int:
        _fail(R.BAD_ENVELOPE, "envelope.type", f"expected an integer type code, got {_brief(code)}")
    if type(version) is not int:
        _fail(R.BAD_ENVELOPE, "envelope.version", f"expected an integer version, got {_brief(version)}")
    cls = MESSAGE_TYPES.get(code)
    if cls is None:
        _fail(R.UNKNOWN_TYPE, "envelope.type", f"unknown message type code {code}")
    parser = _PARSERS.get((code, version))
    if parser is None:
        supported = sorted(SUPPORTED_VERSIONS[code])
        _fail(
            R.UNSUPPORTED_VERSION,
            "envelope.version",
            f"{cls.__name__} version {version} is not supported (supported: {supported})",
        )
    if expected is not None and cls is not expected:
        _fail(R.UNEXPECTED_TYPE, "envelope.type", f"expected {expected.__name__}, got {cls.__name__}")
    if type(body) is not list:
        _fail(R.BAD_ENVELOPE, "envelope.body", f"expected an array, got {_brief(body)}")
    return parser(body, cls.__name__)


class DecodeMemo:
    """:func:`decode` remembered for recent payloads, for many receivers of the same messages in one process.

    The agents of one process (an in-process swarm) each receive every peer's report and ballot: the same
    bytes, decoded once per agent. A memo shared by them decodes each distinct payload once; the others get
    the same (immutable) message. It changes no outcome: :func:`decode` is a pure function of the bytes,
    and everything that depends on the receiver (the sender bound to the key, sequence numbers, freshness)
    is checked by each receiver after decoding. Payloads that fail to decode are not remembered: the error
    is raised again each time. Only ``bytes`` payloads are remembered (others are decoded every time).

    Every receiver gets a payload within a frame period or two of the first, so the memo needs to hold a
    few rounds of messages, not more: what it holds stays in memory, and a few thousand decoded reports
    made each full garbage collection of a 32-agent process take about 100 ms (a missed frame).

    Args:
        maxsize: distinct payloads remembered (oldest dropped first; >= 1); the default holds 8 rounds of
            reports and ballots of 32 agents.
    """

    def __init__(self, maxsize: int = 512) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize!r}")
        self.maxsize = maxsize
        self._memo: dict[tuple[bytes, type | None], Message] = {}
        self.hits = 0
        """Payloads served from memory."""
        self.misses = 0
        """Payloads decoded."""

    def __call__(self, data: bytes | bytearray | memoryview, expected: type[M] | None = None) -> M:
        """As :func:`decode`."""
        if type(data) is not bytes:
            return decode(data, expected)
        key = (data, expected)
        memo = self._memo
        found = memo.get(key)
        if found is not None:
            self.hits += 1
            return found
        message = decode(data, expected)
        self.misses += 1
        if len(memo) >= self.maxsize:
            del memo[next(iter(memo))]
        memo[key] = message
        return message


class SequenceGuard:
    """Rejects replayed and stale messages per sender, tolerating sender restarts; time is passed in.

    For each sender the guard remembers the last accepted sequence number and when it was accepted.
    A message is accepted when its sequence number is greater than the last accepted one, or when the
    sender has been silent (nothing accepted) for more than ``restart_after_s`` — a restarted sender
    starts again from a low number. Rejected messages do not refresh the sender's time.

    Memory is bounded: senders with nothing accepted for more than ``forget_after_s`` are forgotten, and
    at most ``max_senders`` are remembered (the least recently accepted are forgotten first). A
    forgotten sender's next message is accepted whatever its number.

    Limits: without message authentication this only stops accidental duplicates and replays of old
    traffic within the restart window; it does not stop a sender that forges fresh sequence numbers.
    """

    def __init__(self, restart_after_s: float = 5.0, forget_after_s: float = 300.0, max_senders: int = 1024):
        """Args:
        restart_after_s: silence after which any sequence number is accepted, seconds (> 0).
        forget_after_s: silence after which a sender is forgotten, seconds (>= restart_after_s).
        max_senders: most senders remembered at once (>= 1).
        """
        if not (math.isfinite(restart_after_s) and restart_after_s > 0):
            raise ValueError(f"restart_after_s must be a positive finite number, got {restart_after_s!r}")
        if not (math.isfinite(forget_after_s) and forget_after_s >= restart_after_s):
            raise ValueError(f"forget_after_s must be finite and >= restart_after_s, got {forget_after_s!r}")
        if max_senders < 1:
            raise ValueError(f"max_senders must be >= 1, got {max_senders!r}")
        self.restart_after_s = restart_after_s
        self.forget_after_s = forget_after_s
        self.max_senders = max_senders
        self._last: OrderedDict[str, tuple[int, float]] = OrderedDict()

    def check(self, sender: str, seq: int, now: float) -> None:
        """Accept ``seq`` from ``sender`` at time ``now`` (seconds) or raise.

        Raises:
            ProtocolError: reason ``REPLAYED`` when ``seq`` equals the last accepted number, ``STALE``
                when it is lower, in both cases only while the sender has been heard within
                ``restart_after_s``.
        """
        self._prune(now)
        previous = self._last.get(sender)
        if previous is not None:
            last_seq, last_t = previous
            if seq <= last_seq and now - last_t <= self.restart_after_s:
                if seq == last_seq:
                    _fail(R.REPLAYED, f"{sender}.seq", f"sequence number {seq} already accepted")
                _fail(
                    R.STALE, f"{sender}.seq", f"sequence number {seq} is older than last accepted {last_seq}"
                )
            del self._last[sender]
        self._last[sender] = (seq, now)
        while len(self._last) > self.max_senders:
            self._last.popitem(last=False)

    def forget(self, sender: str) -> None:
        """Drop what is known about ``sender`` (e.g. when its liveliness token goes away)."""
        self._last.pop(sender, None)

    def last(self, sender: str) -> int | None:
        """The last accepted sequence number of ``sender``, or None when it is not remembered."""
        entry = self._last.get(sender)
        return None if entry is None else entry[0]

    def __len__(self) -> int:
        """Number of senders currently remembered."""
        return len(self._last)

    def _prune(self, now: float) -> None:
        cutoff = now - self.forget_after_s
        while self._last:
            sender, (_, t) = next(iter(self._last.items()))
            if t >= cutoff:
                break
            del self._last[sender]


# ---------------------------------------------------------------------------------------------------
# Message -> wire structure


def _pairs_map(value: Any) -> Any:
    return _Map(value.items()) if isinstance(value, dict) else value


def _sorted_map(value: dict) -> dict:
    return dict(sorted(value.items()))


def _seq(value: Any, item: Callable[[Any], Any] = lambda x: x) -> Any:
    return [item(v) for v in value] if isinstance(value, list | tuple) else value


def _to_wire(msg: Message, as_map: Callable[[Any], Any]) -> list:
    """The positional body of ``msg``; wrongly typed values pass through for the parser to reject."""
    if isinstance(msg, RangeReport):

        def measurement(m: Any) -> Any:
            return [m.peer, m.range_m, m.t] if isinstance(m, Measurement) else m

        return [msg.node, msg.seq, msg.t, _seq(msg.measurements, measurement)]
    if isinstance(msg, Ballot):

        def suspect(s: Any) -> Any:
            return [s.node, s.score] if isinstance(s, Suspect) else s

        return [msg.voter, msg.epoch, _seq(msg.suspects, suspect)]
    positions = msg.positions
    if isinstance(positions, dict):
        positions = {k: _seq(v) for k, v in positions.items()}
    ballots = msg.ballots
    if isinstance(ballots, dict):
        ballots = {k: _seq(v) for k, v in ballots.items()}
    return [
        msg.node,
        msg.t,
        as_map(positions),
        _seq(msg.excluded),
        as_map(msg.scores),
        as_map(ballots),
        _seq(msg.members),
        as_map(msg.counters),
        as_map(msg.frame_ms),
        msg.epoch,
    ]


# ---------------------------------------------------------------------------------------------------
# Wire structure -> validated message
#
# Every check first tries a fast path that accepts only what well-formed input decodes to (exact
# ``float``, ``int`` and ``str`` holding valid values); anything else goes to the general check, which
# accepts the same values and more (ints and numpy scalars where floats are expected, ...) and raises
# the error. The parsers inline the fast path for each list entry and build an entry's field path only
# when it needs the general check, so a valid message costs no string formatting.


def _unpack(data: bytes | bytearray | memoryview) -> Any:
    """The msgpack object in ``data``, with maps as :class:`_Map`; raises what msgpack raises."""
    return msgpack.unpackb(
        data,
        raw=False,
        strict_map_key=True,
        object_pairs_hook=_Map,
        max_str_len=_UNPACK_MAX_BYTES,
        max_bin_len=_UNPACK_MAX_BYTES,
        max_ext_len=_UNPACK_MAX_BYTES,
        max_array_len=_UNPACK_MAX_ITEMS,
        max_map_len=_UNPACK_MAX_ITEMS,
    )


def _fail(reason: R, path: str, detail: str) -> NoReturn:
    raise ProtocolError(reason, path, detail)


def _brief(value: Any) -> str:
    """A short description of a wire value for error messages."""
    if isinstance(value, _Map):
        return f"map of {len(value)}"
    if isinstance(value, list):
        return f"array of {len(value)}"
    text = repr(value)
    if len(text) > _DETAIL_REPR_CHARS:
        text = text[: _DETAIL_REPR_CHARS - 3] + "..."
    return f"{type(value).__name__} {text}"


def _record(value: Any, path: str, fields: tuple[str, ...]) -> list:
    if type(value) is list and len(value) == len(fields):
        return value
    if type(value) is not list:
        _fail(
            R.WRONG_TYPE,
            path,
            f"expected an array of {len(fields)} fields {list(fields)}, got {_brief(value)}",
        )
    if len(value) < len(fields):
        missing = fields[len(value) :]
        _fail(R.MISSING_FIELD, f"{path}.{missing[0]}", f"missing field(s) {list(missing)}")
    if len(value) > len(fields):
        _fail(R.EXTRA_FIELD, path, f"{len(value) - len(fields)} field(s) after {list(fields)}")
    return value


def _uint(value: Any, path: str) -> int:
    if type(value) is int and 0 <= value <= MAX_UINT:
        return value
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        _fail(R.WRONG_TYPE, path, f"expected an integer, got {_brief(value)}")
    value = int(value)
    if value < 0:
        _fail(R.OUT_OF_RANGE, path, f"{value} is negative")
    if value > MAX_UINT:
        _fail(R.OUT_OF_RANGE, path, f"{value} exceeds {MAX_UINT}")
    return value


def _float(value: Any, path: str, low: float | None = None, high: float | None = None) -> float:
    if (
        type(value) is float
        and -_INF < value < _INF
        and (low is None or value >= low)
        and (high is None or value <= high)
    ):
        return value
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        _fail(R.WRONG_TYPE, path, f"expected a float, got {_brief(value)}")
    try:
        number = float(value)
    except OverflowError:  # an integer beyond the float range (only a sender's own message can hold one)
        _fail(R.OUT_OF_RANGE, path, f"{_brief(value)} is too large for a float")
    if not math.isfinite(number):
        _fail(R.NOT_FINITE, path, f"{number} is not finite")
    if low is not None and number < low:
        _fail(R.OUT_OF_RANGE, path, f"{number} is below {low}")
    if high is not None and number > high:
        _fail(R.OUT_OF_RANGE, path, f"{number} exceeds {high}")
    return number


def _node_id(value: Any, path: str) -> str:
    if type(value) is str and is_valid_node_id(value):
        return value
    if not isinstance(value, str):
        _fail(R.WRONG_TYPE, path, f"expected a node id string, got {_brief(value)}")
    if not is_valid_node_id(value):
        _fail(R.BAD_NODE_ID, path, f"{_brief(value)} is not a valid node id ([A-Za-z0-9_.-]{{1,32}})")
    return value


def _is_name(value: str) -> bool:
    return NAME_PATTERN.fullmatch(value) is not None


def _name(value: Any, path: str) -> str:
    if not isinstance(value, str):
        _fail(R.WRONG_TYPE, path, f"expected a name string, got {_brief(value)}")
    if NAME_PATTERN.fullmatch(value) is None:
        _fail(R.BAD_NAME, path, f"{_brief(value)} is not a valid name ({NAME_PATTERN.pattern})")
    return value


def _array(value: Any, path: str, max_len: int) -> list:
    if type(value) is list and len(value) <= max_len:
        return value
    if type(value) is not list:
        _fail(R.WRONG_TYPE, path, f"expected an array, got {_brief(value)}")
    if len(value) > max_len:
        _fail(R.TOO_MANY, path, f"{len(value)} entries exceed the limit of {max_len}")
    return value


def _map(
    value: Any, path: str, max_len: int, key: Callable[[Any, str], str], valid: Callable[[str], bool]
) -> list[tuple[str, Any]]:
    """Validated ``(key, value)`` pairs of a wire map; keys are checked with ``key`` and must not repeat.

    ``valid`` tells whether a ``str`` key is one ``key`` accepts (the fast path: no path is built).
    """
    if type(value) is not _Map:
        _fail(R.WRONG_TYPE, path, f"expected a map, got {_brief(value)}")
    if len(value) > max_len:
        _fail(R.TOO_MANY, path, f"{len(value)} entries exceed the limit of {max_len}")
    seen: set[str] = set()
    pairs = []
    for i, (k, v) in enumerate(value):
        if not (type(k) is str and valid(k)):
            k = key(k, f"{path}.keys[{i}]")
        if k in seen:
            _fail(R.DUPLICATE, f"{path}.keys[{i}]", f"key {k!r} repeated")
        seen.add(k)
        pairs.append((k, v))
    return pairs


def _node_set(value: Any, path: str) -> tuple[str, ...]:
    items = _array(value, path, MAX_NODES)
    seen: set[str] = set()
    for i, item in enumerate(items):
        if type(item) is str and item not in seen and is_valid_node_id(item):
            seen.add(item)
            continue
        node = _node_id(item, f"{path}[{i}]")
        if node in seen:
            _fail(R.DUPLICATE, f"{path}[{i}]", f"node {node!r} listed twice")
        seen.add(node)
    return tuple(items)


_REPORT_FIELDS = ("node", "seq", "t", "measurements")
_MEASUREMENT_FIELDS = ("peer", "range_m", "t")
_BALLOT_FIELDS = ("voter", "epoch", "suspects")
_SUSPECT_FIELDS = ("node", "score")
_STATE_FIELDS = (
    "node",
    "t",
    "positions",
    "excluded",
    "scores",
    "ballots",
    "members",
    "counters",
    "frame_ms",
    "epoch",
)


def _parse_range_report_v1(body: Any, path: str) -> RangeReport:
    node_v, seq_v, t_v, ms_v = _record(body, path, _REPORT_FIELDS)
    node = _node_id(node_v, path + ".node")
    seq = _uint(seq_v, path + ".seq")
    t = _float(t_v, path + ".t")
    measurements: list[Measurement] = []
    append = measurements.append
    for m in _array(ms_v, path + ".measurements", MAX_MEASUREMENTS):
        if type(m) is list and len(m) == 3:
            peer, range_m, mt = m
            if (
                type(peer) is str
                and is_valid_node_id(peer)
                and peer != node
                and type(range_m) is float
                and 0.0 <= range_m <= MAX_RANGE_M
                and type(mt) is float
                and -_INF < mt < _INF
            ):
                append(Measurement(peer, range_m, mt))
                continue
        append(_measurement(m, f"{path}.measurements[{len(measurements)}]", node))
    return RangeReport(node=node, seq=seq, t=t, measurements=tuple(measurements))


def _measurement(value: Any, path: str, node: str) -> Measurement:
    """The general check of one measurement of ``node``'s report (see :func:`_parse_range_report_v1`)."""
    peer_v, range_v, t_v = _record(value, path, _MEASUREMENT_FIELDS)
    peer = _node_id(peer_v, f"{path}.peer")
    if peer == node:
        _fail(R.SELF_REFERENCE, f"{path}.peer", f"node {node!r} cannot range itself")
    range_m = _float(range_v, f"{path}.range_m", 0.0, MAX_RANGE_M)
    return Measurement(peer=peer, range_m=range_m, t=_float(t_v, f"{path}.t"))


def _parse_ballot_v1(body: Any, path: str) -> Ballot:
    voter_v, epoch_v, suspects_v = _record(body, path, _BALLOT_FIELDS)
    voter = _node_id(voter_v, path + ".voter")
    epoch = _uint(epoch_v, path + ".epoch")
    suspects: list[Suspect] = []
    append = suspects.append
    seen: set[str] = set()
    for s in _array(suspects_v, path + ".suspects", MAX_NODES):
        if type(s) is list and len(s) == 2:
            node, score = s
            if (
                type(node) is str
                and node not in seen
                and is_valid_node_id(node)
                and type(score) is float
                and -_INF < score < _INF
            ):
                seen.add(node)
                append(Suspect(node, score))
                continue
        append(_suspect(s, f"{path}.suspects[{len(suspects)}]", seen))
    return Ballot(voter=voter, epoch=epoch, suspects=tuple(suspects))


def _suspect(value: Any, path: str, seen: set[str]) -> Suspect:
    """The general check of one suspect of a ballot; ``seen`` holds the nodes named before it (updated)."""
    node_v, score_v = _record(value, path, _SUSPECT_FIELDS)
    node = _node_id(node_v, f"{path}.node")
    if node in seen:
        _fail(R.DUPLICATE, f"{path}.node", f"node {node!r} named twice")
    seen.add(node)
    return Suspect(node=node, score=_float(score_v, f"{path}.score"))


def _parse_agent_state_v1(body: Any, path: str) -> AgentState:
    fields = _record(body, path, _STATE_FIELDS)
    node_v, t_v, positions_v, excluded_v, scores_v, ballots_v, members_v, counters_v, frame_v, epoch_v = (
        fields
    )
    node = _node_id(node_v, path + ".node")
    t = _float(t_v, path + ".t")

    positions: dict[str, tuple[float, float]] = {}
    for k, v in _map(positions_v, path + ".positions", MAX_NODES, _node_id, is_valid_node_id):
        if type(v) is list and len(v) == 2:
            x, y = v
            if type(x) is float and -_INF < x < _INF and type(y) is float and -_INF < y < _INF:
                positions[k] = (x, y)
                continue
        ppath = f"{path}.positions[{k!r}]"
        x_v, y_v = _record(v, ppath, ("x", "y"))
        positions[k] = (_float(x_v, f"{ppath}.x"), _float(y_v, f"{ppath}.y"))

    excluded = _node_set(excluded_v, path + ".excluded")
    scores = {
        k: v if type(v) is float and -_INF < v < _INF else _float(v, f"{path}.scores[{k!r}]")
        for k, v in _map(scores_v, path + ".scores", MAX_NODES, _node_id, is_valid_node_id)
    }
    ballots = {
        k: _node_set(v, f"{path}.ballots[{k!r}]")
        for k, v in _map(ballots_v, path + ".ballots", MAX_NODES, _node_id, is_valid_node_id)
    }
    members = _node_set(members_v, path + ".members")
    counters = {
        k: v if type(v) is int and 0 <= v <= MAX_UINT else _uint(v, f"{path}.counters[{k!r}]")
        for k, v in _map(counters_v, path + ".counters", MAX_NAMED_VALUES, _name, _is_name)
    }
    frame_ms = {
        k: v if type(v) is float and 0.0 <= v < _INF else _float(v, f"{path}.frame_ms[{k!r}]", 0.0)
        for k, v in _map(frame_v, path + ".frame_ms", MAX_NAMED_VALUES, _name, _is_name)
    }
    epoch = _uint(epoch_v, path + ".epoch")
    return AgentState(
        node=node,
        t=t,
        positions=positions,
        excluded=excluded,
        scores=scores,
        ballots=ballots,
        members=members,
        counters=counters,
        frame_ms=frame_ms,
        epoch=epoch,
    )


_PARSERS: dict[tuple[int, int], Callable[[Any, str], Any]] = {
    (RangeReport.TYPE, 1): _parse_range_report_v1,
    (Ballot.TYPE, 1): _parse_ballot_v1,
    (AgentState.TYPE, 1): _parse_agent_state_v1,
}
