"""Wire contract: messages, codec (round trips, every rejection reason, fuzzing), freshness, key scheme."""

from __future__ import annotations

import dataclasses
import math
import string
import struct
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from protocol import types as protocol_types
from protocol.codec import (
    MAX_MEASUREMENTS,
    MAX_NODES,
    MAX_PAYLOAD_BYTES,
    MAX_UINT,
    DecodeMemo,
    SequenceGuard,
    _measurement,
    _suspect,
    decode,
    encode,
)
from protocol.errors import KeySchemeError, ProtocolError, ProtocolErrorReason
from protocol.keys import Channel, ParsedKey, SwarmKeys
from protocol.messages import MESSAGE_TYPES, AgentState, Ballot, Measurement, RangeReport, Suspect
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id

R = ProtocolErrorReason

# ---------------------------------------------------------------------------------------------------
# Strategies

ID_CHARS = string.ascii_letters + string.digits + "_.-"
node_ids = st.text(ID_CHARS, min_size=1, max_size=32)
names = st.text(ID_CHARS + ":", min_size=1, max_size=64)
finite = st.floats(allow_nan=False, allow_infinity=False)
uints = st.integers(0, MAX_UINT)
ranges = st.floats(0.0, MAX_RANGE_M)


@st.composite
def range_reports(draw: st.DrawFn, max_measurements: int = 12) -> RangeReport:
    node = draw(node_ids)
    peers = st.lists(node_ids.filter(lambda p: p != node), max_size=max_measurements)
    measurements = tuple(Measurement(peer=p, range_m=draw(ranges), t=draw(finite)) for p in draw(peers))
    return RangeReport(node=node, seq=draw(uints), t=draw(finite), measurements=measurements)


@st.composite
def ballots(draw: st.DrawFn) -> Ballot:
    suspects = draw(st.lists(node_ids, unique=True, max_size=10))
    return Ballot(
        voter=draw(node_ids),
        epoch=draw(uints),
        suspects=tuple(Suspect(node=n, score=draw(finite)) for n in suspects),
    )


@st.composite
def agent_states(draw: st.DrawFn) -> AgentState:
    node_sets = st.lists(node_ids, unique=True, max_size=6).map(tuple)
    return AgentState(
        node=draw(node_ids),
        t=draw(finite),
        positions=draw(st.dictionaries(node_ids, st.tuples(finite, finite), max_size=6)),
        excluded=draw(node_sets),
        scores=draw(st.dictionaries(node_ids, finite, max_size=6)),
        ballots=draw(st.dictionaries(node_ids, node_sets, max_size=4)),
        members=draw(node_sets),
        counters=draw(st.dictionaries(names, uints, max_size=6)),
        frame_ms=draw(st.dictionaries(names, st.floats(0.0, 1e6), max_size=4)),
        epoch=draw(uints),
    )


messages = st.one_of(range_reports(), ballots(), agent_states())


def report8(seq: int = 41) -> RangeReport:
    """An 8-node swarm's report from node "1": one measurement to each of the 7 others."""
    return RangeReport(
        node="1",
        seq=seq,
        t=1234.567,
        measurements=tuple(Measurement(str(p), 2.0 + 0.37 * p, 1234.5 + 0.01 * p) for p in range(2, 9)),
    )


def state8() -> AgentState:
    nodes = tuple(str(i) for i in range(1, 9))
    return AgentState(
        node="1",
        t=99.5,
        positions={n: (float(i), 2.0 * i) for i, n in enumerate(nodes)},
        excluded=("5",),
        scores={n: 0.1 * i for i, n in enumerate(nodes)},
        ballots={n: ("5",) for n in nodes if n != "5"},
        members=nodes,
        counters={"rx.ranges": 1200, "rejected.stale": 3},
        frame_ms={"median": 1.8, "p99": 4.2, "last": 2.0},
        epoch=17,
    )


def wire(code: int, version: int, body: Any) -> bytes:
    return msgpack.packb([code, version, body], use_bin_type=True)


GOOD_REPORT_BODY = ["1", 5, 10.0, [["2", 3.5, 9.9], ["3", 4.5, 9.95]]]
GOOD_BALLOT_BODY = ["1", 3, [["4", 2.5]]]
GOOD_STATE_BODY = ["1", 1.0, {"1": [0.0, 0.0]}, [], {}, {}, ["1", "2"], {}, {}, 0]


def report_body(**changes: Any) -> list:
    body = [*GOOD_REPORT_BODY[:3], [list(m) for m in GOOD_REPORT_BODY[3]]]
    for key, value in changes.items():
        if key.startswith("m1_"):
            body[3][1][("peer", "range_m", "t").index(key[3:])] = value
        else:
            body[("node", "seq", "t", "measurements").index(key)] = value
    return body


def state_body(**changes: Any) -> list:
    fields = (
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
    body = list(GOOD_STATE_BODY)
    for key, value in changes.items():
        body[fields.index(key)] = value
    return body


def map_with_repeated_key() -> bytes:
    # [3, 1, [..., scores={"2": 1.0, "2": 2.0}, ...]] built by hand: msgpack.packb cannot repeat a key.
    scores = b"\x82" + msgpack.packb("2") + msgpack.packb(1.0) + msgpack.packb("2") + msgpack.packb(2.0)
    parts = [msgpack.packb(v) for v in GOOD_STATE_BODY]
    parts[4] = scores
    return b"\x93\x03\x01" + b"\x9a" + b"".join(parts)


def assert_only_protocol_errors(data: bytes) -> None:
    try:
        msg = decode(data)
    except ProtocolError as exc:
        assert isinstance(exc.reason, ProtocolErrorReason)
        assert exc.path
        assert str(exc).startswith(exc.reason.value)
    else:
        assert type(msg) in MESSAGE_TYPES.values()
        assert decode(encode(msg)) == msg


# ---------------------------------------------------------------------------------------------------
# Messages


def test_message_classes_should_have_distinct_type_codes_and_version_one() -> None:
    assert {cls.TYPE for cls in (RangeReport, Ballot, AgentState)} == {1, 2, 3}
    assert all(cls.VERSION == 1 for cls in MESSAGE_TYPES.values())
    assert MESSAGE_TYPES[RangeReport.TYPE] is RangeReport


def test_range_report_should_convert_to_shared_range_measurements() -> None:
    converted = report8().to_range_measurements()
    assert converted[0] == RangeMeasurement(t=1234.52, src="1", dst="2", range_m=2.0 + 0.74)
    assert [m.dst for m in converted] == [str(p) for p in range(2, 9)]
    assert all(m.src == "1" for m in converted)


def test_ballot_names_should_list_suspected_nodes() -> None:
    assert Ballot("1", 0, (Suspect("3", 1.0), Suspect("4", 0.5))).names == frozenset({"3", "4"})
    assert Ballot("1", 0, ()).names == frozenset()


# ---------------------------------------------------------------------------------------------------
# Round trips and sizes


@pytest.mark.slow
@given(messages)
@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow])
def test_decode_should_invert_encode_for_every_valid_message(msg: Any) -> None:
    data = encode(msg)
    assert len(data) <= MAX_PAYLOAD_BYTES
    assert decode(data) == msg
    assert decode(data, type(msg)) == msg
    assert encode(decode(data)) == data


def test_encode_should_be_deterministic_whatever_the_dict_order() -> None:
    a = state8()
    b = dataclasses.replace(a, scores=dict(reversed(a.scores.items())))
    assert list(a.scores) != list(b.scores)
    assert encode(a) == encode(b)


def test_encode_should_write_floats_as_float64_even_when_given_ints_or_numpy_values() -> None:
    msg = RangeReport("1", 0, 3, (Measurement("2", np.float64(2.5), np.float32(1.0)),))
    data = encode(msg)
    decoded = decode(data, RangeReport)
    assert type(decoded.t) is float and decoded.t == 3.0
    assert type(decoded.measurements[0].t) is float
    raw = msgpack.unpackb(data)
    assert type(raw[2][2]) is float and type(raw[2][3][0][1]) is float
    assert data.count(b"\xcb") == 3  # three float64 markers, no float32 or ints


def test_decode_should_accept_bytes_like_payloads() -> None:
    data = encode(report8())
    assert decode(bytearray(data)) == decode(memoryview(data)) == report8()


def test_decode_should_accept_ints_and_float32_where_floats_are_expected() -> None:
    body = report_body(t=10, m1_range_m=4)
    assert decode(wire(1, 1, body), RangeReport).t == 10.0
    float32 = b"\xca" + struct.pack(">f", 2.5)
    data = b"\x93\x01\x01\x94\xa11\x05" + float32 + b"\x90"
    assert decode(data) == RangeReport("1", 5, 2.5, ())


def test_eight_node_range_report_should_be_small(record_property: Any) -> None:
    size = len(encode(report8()))
    record_property("range_report_8_nodes_bytes", size)
    print(f"8-node RangeReport: {size} bytes; 8-node AgentState: {len(encode(state8()))} bytes")
    # envelope 3 + body 1 + node 2 + seq 1 + t 9 + array 1 + 7 * (1 + 2 + 9 + 9)
    assert size == 164


def test_largest_range_report_should_fit_the_payload_limit() -> None:
    node = "n" * 32
    measurements = tuple(Measurement(f"{i:032d}", MAX_RANGE_M, 1e9) for i in range(MAX_MEASUREMENTS))
    data = encode(RangeReport(node, MAX_UINT, 1e9, measurements))
    assert len(data) < MAX_PAYLOAD_BYTES
    assert len(decode(data, RangeReport).measurements) == MAX_MEASUREMENTS


# ---------------------------------------------------------------------------------------------------
# Rejections: every reason, with the field path

REJECTIONS: list[tuple[str, Any, ProtocolErrorReason, str]] = [
    ("oversize", b"\x90" * (MAX_PAYLOAD_BYTES + 1), R.OVERSIZE, "payload"),
    ("never-used byte", b"\xc1", R.NOT_MSGPACK, "payload"),
    ("empty", b"", R.NOT_MSGPACK, "payload"),
    ("truncated", encode(report8())[:-1], R.NOT_MSGPACK, "payload"),
    ("trailing bytes", encode(report8()) + b"\x00", R.NOT_MSGPACK, "payload"),
    ("invalid utf-8", b"\x93\x01\x01\x94\xa1\xff\x05\x00\x90", R.NOT_MSGPACK, "payload"),
    ("deep nesting", b"\x91" * 5000 + b"\x90", R.NOT_MSGPACK, "payload"),
    ("integer map key", b"\x81\x01\x02", R.NOT_MSGPACK, "payload"),
    ("not a payload", "text", R.WRONG_TYPE, "payload"),
    ("envelope not array", msgpack.packb({"type": 1}), R.BAD_ENVELOPE, "envelope"),
    ("envelope of 2", msgpack.packb([1, 1]), R.BAD_ENVELOPE, "envelope"),
    ("envelope of 4", msgpack.packb([1, 1, GOOD_REPORT_BODY, 0]), R.BAD_ENVELOPE, "envelope"),
    ("type code str", wire("1", 1, GOOD_REPORT_BODY), R.BAD_ENVELOPE, "envelope.type"),
    ("type code bool", wire(True, 1, GOOD_REPORT_BODY), R.BAD_ENVELOPE, "envelope.type"),
    ("version float", wire(1, 1.0, GOOD_REPORT_BODY), R.BAD_ENVELOPE, "envelope.version"),
    ("body map", wire(1, 1, {"node": "1"}), R.BAD_ENVELOPE, "envelope.body"),
    ("unknown type", wire(99, 1, GOOD_REPORT_BODY), R.UNKNOWN_TYPE, "envelope.type"),
    ("negative type", wire(-1, 1, GOOD_REPORT_BODY), R.UNKNOWN_TYPE, "envelope.type"),
    ("version 2", wire(1, 2, GOOD_REPORT_BODY), R.UNSUPPORTED_VERSION, "envelope.version"),
    ("version 0", wire(2, 0, GOOD_BALLOT_BODY), R.UNSUPPORTED_VERSION, "envelope.version"),
    ("missing field", wire(1, 1, GOOD_REPORT_BODY[:3]), R.MISSING_FIELD, "RangeReport.measurements"),
    (
        "missing sub-field",
        wire(1, 1, report_body(measurements=[["2", 3.0]])),
        R.MISSING_FIELD,
        "RangeReport.measurements[0].t",
    ),
    ("missing state field", wire(3, 1, GOOD_STATE_BODY[:-1]), R.MISSING_FIELD, "AgentState.epoch"),
    ("extra field", wire(1, 1, [*GOOD_REPORT_BODY, 0]), R.EXTRA_FIELD, "RangeReport"),
    ("extra sub-field", wire(2, 1, ["1", 3, [["4", 2.5, 1]]]), R.EXTRA_FIELD, "Ballot.suspects[0]"),
    (
        "extra coordinate",
        wire(3, 1, state_body(positions={"1": [0.0, 0.0, 1.0]})),
        R.EXTRA_FIELD,
        "AgentState.positions['1']",
    ),
    ("seq bool", wire(1, 1, report_body(seq=True)), R.WRONG_TYPE, "RangeReport.seq"),
    ("seq float", wire(1, 1, report_body(seq=5.0)), R.WRONG_TYPE, "RangeReport.seq"),
    ("t bool", wire(1, 1, report_body(t=False)), R.WRONG_TYPE, "RangeReport.t"),
    ("t str", wire(1, 1, report_body(t="10")), R.WRONG_TYPE, "RangeReport.t"),
    (
        "range nil",
        wire(1, 1, report_body(m1_range_m=None)),
        R.WRONG_TYPE,
        "RangeReport.measurements[1].range_m",
    ),
    ("node bin", wire(1, 1, report_body(node=b"1")), R.WRONG_TYPE, "RangeReport.node"),
    ("measurements map", wire(1, 1, report_body(measurements={})), R.WRONG_TYPE, "RangeReport.measurements"),
    (
        "measurement not array",
        wire(1, 1, report_body(measurements=[5])),
        R.WRONG_TYPE,
        "RangeReport.measurements[0]",
    ),
    ("positions array", wire(3, 1, state_body(positions=[])), R.WRONG_TYPE, "AgentState.positions"),
    ("bin map key", wire(3, 1, state_body(scores={b"1": 1.0})), R.WRONG_TYPE, "AgentState.scores.keys[0]"),
    ("ext value", wire(1, 1, report_body(t=msgpack.ExtType(5, b"x"))), R.WRONG_TYPE, "RangeReport.t"),
    (
        "counter float",
        wire(3, 1, state_body(counters={"rx": 1.5})),
        R.WRONG_TYPE,
        "AgentState.counters['rx']",
    ),
    ("t nan", wire(1, 1, report_body(t=math.nan)), R.NOT_FINITE, "RangeReport.t"),
    (
        "range inf",
        wire(1, 1, report_body(m1_range_m=math.inf)),
        R.NOT_FINITE,
        "RangeReport.measurements[1].range_m",
    ),
    (
        "measurement t -inf",
        wire(1, 1, report_body(m1_t=-math.inf)),
        R.NOT_FINITE,
        "RangeReport.measurements[1].t",
    ),
    ("score nan", wire(2, 1, ["1", 3, [["4", math.nan]]]), R.NOT_FINITE, "Ballot.suspects[0].score"),
    (
        "position nan",
        wire(3, 1, state_body(positions={"1": [0.0, math.nan]})),
        R.NOT_FINITE,
        "AgentState.positions['1'].y",
    ),
    (
        "negative range",
        wire(1, 1, report_body(m1_range_m=-0.01)),
        R.OUT_OF_RANGE,
        "RangeReport.measurements[1].range_m",
    ),
    (
        "absurd range",
        wire(1, 1, report_body(m1_range_m=MAX_RANGE_M + 0.5)),
        R.OUT_OF_RANGE,
        "RangeReport.measurements[1].range_m",
    ),
    ("negative seq", wire(1, 1, report_body(seq=-1)), R.OUT_OF_RANGE, "RangeReport.seq"),
    ("huge seq", wire(1, 1, report_body(seq=2**64 - 1)), R.OUT_OF_RANGE, "RangeReport.seq"),
    ("negative epoch", wire(2, 1, ["1", -3, []]), R.OUT_OF_RANGE, "Ballot.epoch"),
    ("negative state epoch", wire(3, 1, state_body(epoch=-1)), R.OUT_OF_RANGE, "AgentState.epoch"),
    (
        "negative counter",
        wire(3, 1, state_body(counters={"rx": -1})),
        R.OUT_OF_RANGE,
        "AgentState.counters['rx']",
    ),
    (
        "negative frame time",
        wire(3, 1, state_body(frame_ms={"last": -0.1})),
        R.OUT_OF_RANGE,
        "AgentState.frame_ms['last']",
    ),
    ("empty node", wire(1, 1, report_body(node="")), R.BAD_NODE_ID, "RangeReport.node"),
    ("slash in node", wire(1, 1, report_body(node="a/b")), R.BAD_NODE_ID, "RangeReport.node"),
    ("long node", wire(1, 1, report_body(node="x" * 33)), R.BAD_NODE_ID, "RangeReport.node"),
    (
        "wildcard peer",
        wire(1, 1, report_body(m1_peer="*")),
        R.BAD_NODE_ID,
        "RangeReport.measurements[1].peer",
    ),
    ("bad voter", wire(2, 1, ["a b", 3, []]), R.BAD_NODE_ID, "Ballot.voter"),
    ("bad member", wire(3, 1, state_body(members=["1", "$x"])), R.BAD_NODE_ID, "AgentState.members[1]"),
    (
        "bad position key",
        wire(3, 1, state_body(positions={"": [0.0, 0.0]})),
        R.BAD_NODE_ID,
        "AgentState.positions.keys[0]",
    ),
    (
        "bad counter name",
        wire(3, 1, state_body(counters={"rx ranges": 1})),
        R.BAD_NAME,
        "AgentState.counters.keys[0]",
    ),
    (
        "peer is node",
        wire(1, 1, report_body(m1_peer="1")),
        R.SELF_REFERENCE,
        "RangeReport.measurements[1].peer",
    ),
    (
        "too many measurements",
        wire(1, 1, report_body(measurements=[["2", 1.0, 0.0]] * (MAX_MEASUREMENTS + 1))),
        R.TOO_MANY,
        "RangeReport.measurements",
    ),
    (
        "too many suspects",
        wire(2, 1, ["1", 0, [[str(i), 1.0] for i in range(MAX_NODES + 1)]]),
        R.TOO_MANY,
        "Ballot.suspects",
    ),
    (
        "too many members",
        wire(3, 1, state_body(members=[str(i) for i in range(MAX_NODES + 1)])),
        R.TOO_MANY,
        "AgentState.members",
    ),
    ("suspect twice", wire(2, 1, ["1", 0, [["4", 1.0], ["4", 2.0]]]), R.DUPLICATE, "Ballot.suspects[1].node"),
    ("excluded twice", wire(3, 1, state_body(excluded=["2", "2"])), R.DUPLICATE, "AgentState.excluded[1]"),
    ("repeated map key", map_with_repeated_key(), R.DUPLICATE, "AgentState.scores.keys[1]"),
]


@pytest.mark.parametrize(
    ("data", "reason", "path"), [c[1:] for c in REJECTIONS], ids=[c[0] for c in REJECTIONS]
)
def test_decode_should_reject_bad_payloads_with_reason_and_path(
    data: Any, reason: ProtocolErrorReason, path: str
) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(data)
    assert info.value.reason is reason, str(info.value)
    assert info.value.path == path, str(info.value)
    assert isinstance(info.value, ValueError)


def test_good_bodies_used_by_rejection_cases_should_decode() -> None:
    assert decode(wire(1, 1, GOOD_REPORT_BODY)).measurements[1] == Measurement("3", 4.5, 9.95)
    assert decode(wire(2, 1, GOOD_BALLOT_BODY)) == Ballot("1", 3, (Suspect("4", 2.5),))
    assert decode(wire(3, 1, GOOD_STATE_BODY)).members == ("1", "2")


def test_decode_should_reject_a_valid_message_of_an_unexpected_type() -> None:
    with pytest.raises(ProtocolError) as info:
        decode(encode(Ballot("1", 0, ())), RangeReport)
    assert info.value.reason is R.UNEXPECTED_TYPE
    assert "expected RangeReport, got Ballot" in str(info.value)


def test_error_message_should_name_reason_field_and_value() -> None:
    with pytest.raises(ProtocolError) as info:
        decode(wire(1, 1, report_body(m1_range_m=-0.5)))
    assert str(info.value) == "out_of_range: RangeReport.measurements[1].range_m: -0.5 is below 0.0"


def test_every_rejection_reason_should_be_exercised() -> None:
    covered = {c[2] for c in REJECTIONS} | {R.UNEXPECTED_TYPE, R.STALE, R.REPLAYED}  # tested below/above
    signing = {  # tested in test_signing.py
        R.UNSIGNED,
        R.UNKNOWN_SIGNER,
        R.SIGNER_MISMATCH,
        R.NOT_PERMITTED,
        R.UNKNOWN_KEY,
        R.BAD_SIGNATURE,
        R.STALE_BOOT,
        R.STALE_EPOCH,
        R.RATE_LIMITED,
    }
    assert covered | signing == set(ProtocolErrorReason)


def test_encode_should_reject_invalid_messages_with_the_decoding_rules() -> None:
    cases = [
        (RangeReport("1", 0, 0.0, (Measurement("2", -1.0, 0.0),)), R.OUT_OF_RANGE),
        (RangeReport("1", 0, math.nan, ()), R.NOT_FINITE),
        (RangeReport("1", 0, 10**400, ()), R.OUT_OF_RANGE),
        (RangeReport("1", True, 0.0, ()), R.WRONG_TYPE),
        (RangeReport("1", 0, 0.0, (Measurement("1", 1.0, 0.0),)), R.SELF_REFERENCE),
        (RangeReport("1", 0, 0.0, ("not a measurement",)), R.WRONG_TYPE),
        (Ballot("bad id", 0, ()), R.BAD_NODE_ID),
        (Ballot("1", 0, (Suspect("2", 1.0), Suspect("2", 1.0))), R.DUPLICATE),
        (AgentState("1", 0.0, {}, (), {}, {}, (), {"bad name": 1}, {}, 0), R.BAD_NAME),
        (AgentState("1", 0.0, {1: (0.0, 0.0)}, (), {}, {}, (), {}, {}, 0), R.WRONG_TYPE),
        (AgentState("1", 0.0, [], (), {}, {}, (), {}, {}, 0), R.WRONG_TYPE),
    ]
    for msg, reason in cases:
        with pytest.raises(ProtocolError) as info:
            encode(msg)
        assert info.value.reason is reason, (msg, str(info.value))


def test_encode_should_reject_messages_over_the_payload_limit() -> None:
    voters = [f"{i:032d}" for i in range(MAX_NODES)]
    huge = AgentState("1", 0.0, {}, (), {}, {v: tuple(voters) for v in voters}, (), {}, {}, 0)
    with pytest.raises(ProtocolError) as info:
        encode(huge)
    assert info.value.reason is R.OVERSIZE


def test_encode_should_refuse_objects_that_are_not_messages() -> None:
    with pytest.raises(TypeError):
        encode(Measurement("2", 1.0, 0.0))  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------------
# Edges of the value rules: what decode accepts, the exact values and types it returns, and the exact
# message of each rejection (decode checks well-formed values on a fast path and everything else with a
# general check; these pin down that both give the same answers)

ACCEPTED_REPORTS: list[tuple[str, list, Any]] = [
    ("int t", report_body(t=10), lambda r: r.t, 10.0),
    ("largest wire int t", report_body(t=2**64 - 1), lambda r: r.t, float(2**64 - 1)),
    ("most negative wire int t", report_body(t=-(2**63)), lambda r: r.t, float(-(2**63))),
    ("negative t", report_body(t=-5.5), lambda r: r.t, -5.5),
    ("zero range", report_body(m1_range_m=0.0), lambda r: r.measurements[1].range_m, 0.0),
    (
        "negative zero range",
        report_body(m1_range_m=-0.0),
        lambda r: math.copysign(1, r.measurements[1].range_m),
        -1.0,
    ),
    ("int zero range", report_body(m1_range_m=0), lambda r: r.measurements[1].range_m, 0.0),
    ("largest range", report_body(m1_range_m=MAX_RANGE_M), lambda r: r.measurements[1].range_m, MAX_RANGE_M),
    ("int largest range", report_body(m1_range_m=1000), lambda r: r.measurements[1].range_m, 1000.0),
    ("largest seq", report_body(seq=MAX_UINT), lambda r: r.seq, MAX_UINT),
    ("zero seq", report_body(seq=0), lambda r: r.seq, 0),
    ("longest ids", report_body(node="n" * 32, m1_peer="p" * 32), lambda r: r.measurements[1].peer, "p" * 32),
    (
        "repeated peer",
        report_body(measurements=[["2", 1.0, 1.0], ["2", 2.0, 2.0]]),
        lambda r: [(m.peer, m.range_m) for m in r.measurements],
        [("2", 1.0), ("2", 2.0)],
    ),
    ("no measurements", report_body(measurements=[]), lambda r: r.measurements, ()),
]


@pytest.mark.parametrize(
    ("body", "get", "expected"), [c[1:] for c in ACCEPTED_REPORTS], ids=[c[0] for c in ACCEPTED_REPORTS]
)
def test_decode_should_accept_edge_values_and_return_floats_where_floats_are_expected(
    body: list, get: Any, expected: Any
) -> None:
    report = decode(wire(1, 1, body), RangeReport)
    assert get(report) == expected
    assert type(report.t) is float and type(report.seq) is int
    assert all(type(m.range_m) is float and type(m.t) is float for m in report.measurements)
    assert decode(encode(report)) == report


def test_decode_should_return_floats_for_ints_in_every_float_field_of_every_message() -> None:
    ballot = decode(wire(2, 1, ["1", 3, [["4", 2]]]), Ballot)
    assert ballot.suspects[0].score == 2.0 and type(ballot.suspects[0].score) is float
    positions = {"1": [0, -3.5], "2": [1.5, 2], "3": [4, 5]}
    body = state_body(t=1, positions=positions, scores={"2": 5}, frame_ms={"last": 0})
    state = decode(wire(3, 1, body), AgentState)
    assert state.positions == {"1": (0.0, -3.5), "2": (1.5, 2.0), "3": (4.0, 5.0)}
    assert state.scores == {"2": 5.0}
    xy = [v for p in state.positions.values() for v in p]
    floats = [state.t, *xy, *state.scores.values(), *state.frame_ms.values()]
    assert all(type(v) is float for v in floats)


EXACT_REJECTIONS: list[tuple[str, bytes, str]] = [
    (
        "int range below zero",
        wire(1, 1, report_body(m1_range_m=-1)),
        "out_of_range: RangeReport.measurements[1].range_m: -1.0 is below 0.0",
    ),
    (
        "int range above the limit",
        wire(1, 1, report_body(m1_range_m=1001)),
        "out_of_range: RangeReport.measurements[1].range_m: 1001.0 exceeds 1000.0",
    ),
    (
        "smallest float above the limit",
        wire(1, 1, report_body(m1_range_m=math.nextafter(MAX_RANGE_M, math.inf))),
        "out_of_range: RangeReport.measurements[1].range_m: 1000.0000000000001 exceeds 1000.0",
    ),
    (
        "bool range",
        wire(1, 1, report_body(m1_range_m=True)),
        "wrong_type: RangeReport.measurements[1].range_m: expected a float, got bool True",
    ),
    (
        "nan range",
        wire(1, 1, report_body(m1_range_m=math.nan)),
        "not_finite: RangeReport.measurements[1].range_m: nan is not finite",
    ),
    (
        "float32 nan t",
        b"\x93\x01\x01\x94\xa11\x05\xca" + struct.pack(">f", math.nan) + b"\x90",
        "not_finite: RangeReport.t: nan is not finite",
    ),
    (
        "seq just above the limit",
        wire(1, 1, report_body(seq=MAX_UINT + 1)),
        f"out_of_range: RangeReport.seq: {MAX_UINT + 1} exceeds {MAX_UINT}",
    ),
    (
        "nil t",
        wire(1, 1, report_body(t=None)),
        "wrong_type: RangeReport.t: expected a float, got NoneType None",
    ),
    (
        "self reference first",
        wire(1, 1, report_body(measurements=[["1", 1.0, 1.0]])),
        "self_reference: RangeReport.measurements[0].peer: node '1' cannot range itself",
    ),
    (
        "newline in peer",
        wire(1, 1, report_body(m1_peer="2\n")),
        "bad_node_id: RangeReport.measurements[1].peer: str '2\\n' is not a valid node id "
        "([A-Za-z0-9_.-]{1,32})",
    ),
    (
        "non-ASCII digit in peer",
        wire(1, 1, report_body(m1_peer="\u0663")),
        "bad_node_id: RangeReport.measurements[1].peer: str '\u0663' is not a valid node id "
        "([A-Za-z0-9_.-]{1,32})",
    ),
    (
        "peer too long",
        wire(1, 1, report_body(m1_peer="p" * 33)),
        f"bad_node_id: RangeReport.measurements[1].peer: str '{'p' * 33}' is not a valid node id "
        "([A-Za-z0-9_.-]{1,32})",
    ),
    (
        "peer checked before range",
        wire(1, 1, report_body(m1_peer="*", m1_range_m=-1.0)),
        "bad_node_id: RangeReport.measurements[1].peer: str '*' is not a valid node id "
        "([A-Za-z0-9_.-]{1,32})",
    ),
    (
        "range checked before time",
        wire(1, 1, report_body(m1_range_m=-1.0, m1_t=math.nan)),
        "out_of_range: RangeReport.measurements[1].range_m: -1.0 is below 0.0",
    ),
    (
        "index counts measurements that needed the general check",
        wire(1, 1, report_body(measurements=[["2", 4, 1.0], ["3", 1.0, 1], ["4", math.inf, 1.0]])),
        "not_finite: RangeReport.measurements[2].range_m: inf is not finite",
    ),
    (
        "measurement of two fields",
        wire(1, 1, report_body(measurements=[["2", 1.0, 1.0], ["3", 1.0]])),
        "missing_field: RangeReport.measurements[1].t: missing field(s) ['t']",
    ),
    (
        "duplicate after an int score",
        wire(2, 1, ["1", 0, [["4", 1], ["4", 2.0]]]),
        "duplicate: Ballot.suspects[1].node: node '4' named twice",
    ),
    (
        "infinite score",
        wire(2, 1, ["1", 0, [["4", 1.0], ["5", -math.inf]]]),
        "not_finite: Ballot.suspects[1].score: -inf is not finite",
    ),
    (
        "member listed twice",
        wire(3, 1, state_body(members=["1", "2", "1"])),
        "duplicate: AgentState.members[2]: node '1' listed twice",
    ),
    (
        "infinite frame time",
        wire(3, 1, state_body(frame_ms={"last": math.inf})),
        "not_finite: AgentState.frame_ms['last']: inf is not finite",
    ),
    (
        "bool counter",
        wire(3, 1, state_body(counters={"rx": True})),
        "wrong_type: AgentState.counters['rx']: expected an integer, got bool True",
    ),
    (
        "nan position after an int",
        wire(3, 1, state_body(positions={"1": [0, math.nan]})),
        "not_finite: AgentState.positions['1'].y: nan is not finite",
    ),
]


@pytest.mark.parametrize(
    ("data", "message"), [c[1:] for c in EXACT_REJECTIONS], ids=[c[0] for c in EXACT_REJECTIONS]
)
def test_decode_should_reject_edge_values_with_the_exact_message(data: bytes, message: str) -> None:
    with pytest.raises(ProtocolError) as info:
        decode(data)
    assert str(info.value) == message


def test_an_invalid_node_id_should_stay_invalid_however_often_it_is_seen() -> None:
    for _ in range(3):
        assert decode(wire(1, 1, report_body(m1_peer="ok-1")), RangeReport).measurements[1].peer == "ok-1"
        with pytest.raises(ProtocolError) as info:
            decode(wire(1, 1, report_body(m1_peer="ok 1")))
        assert info.value.reason is R.BAD_NODE_ID


def test_node_id_check_should_stay_right_and_bounded_over_many_distinct_ids() -> None:
    limit = protocol_types._MATCHED_NODE_IDS_MAX
    ids = [f"id-{i}" for i in range(3 * limit)]
    assert all(is_valid_node_id(i) for i in ids)
    assert len(protocol_types._MATCHED_NODE_IDS) <= limit
    assert all(is_valid_node_id(i) for i in ids[:10])  # forgotten ids are matched again
    for bad in ["", "a b", "x" * 33, "a/b", "\u0663", "2\n", None, 3, b"ab"]:
        assert not is_valid_node_id(bad) and not is_valid_node_id(bad)


def test_node_ids_of_a_str_subclass_should_be_checked_by_their_text() -> None:
    class Label(str):
        pass

    assert is_valid_node_id(Label("n-1")) and not is_valid_node_id(Label("n 1"))
    data = encode(RangeReport(Label("1"), 0, 0.0, (Measurement(Label("2"), 1.0, 0.0),)))
    assert data == encode(RangeReport("1", 0, 0.0, (Measurement("2", 1.0, 0.0),)))


def test_encode_should_take_numpy_scalars_by_value_and_refuse_numpy_bools_and_nan() -> None:
    plain = RangeReport("1", 5, 1.0, (Measurement("2", 2.5, 3.0),))
    numpy = RangeReport("1", np.int64(5), np.float64(1.0), (Measurement("2", np.float32(2.5), np.int32(3)),))
    assert encode(numpy) == encode(plain)
    for bad, reason in [
        (RangeReport("1", np.bool_(True), 1.0, ()), R.WRONG_TYPE),
        (RangeReport("1", 5, np.bool_(False), ()), R.WRONG_TYPE),
        (RangeReport("1", np.uint64(2**64 - 1), 1.0, ()), R.OUT_OF_RANGE),
        (RangeReport("1", 5, np.float64(math.nan), ()), R.NOT_FINITE),
        (RangeReport("1", 5, 1.0, (Measurement("2", np.float32(-1.0), 0.0),)), R.OUT_OF_RANGE),
    ]:
        with pytest.raises(ProtocolError) as info:
            encode(bad)
        assert info.value.reason is reason


numbers_and_nil = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.integers(-3, 1001),
    st.floats(),
    st.floats(-1.0, MAX_RANGE_M + 1.0),
    st.sampled_from([0.0, -0.0, MAX_RANGE_M, math.nextafter(MAX_RANGE_M, math.inf), math.nan, -math.inf]),
)
field_values = st.one_of(
    numbers_and_nil,
    node_ids,
    st.sampled_from(["1", "2", "4", "", "a b", "x" * 33, "2\n", "\u0663"]),
    st.binary(max_size=3),
    st.lists(numbers_and_nil, max_size=2),
)


def _outcome(fn: Any) -> tuple:
    try:
        value = fn()
    except ProtocolError as exc:
        return ("rejected", exc.reason, exc.path, exc.detail)
    return ("accepted", repr(value))  # repr tells 1 from 1.0 and -0.0 from 0.0


@given(
    st.one_of(
        st.lists(field_values, min_size=3, max_size=3), st.lists(field_values, max_size=4), field_values
    )
)
@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
def test_decode_of_a_measurement_should_agree_with_the_general_check(m: Any) -> None:
    data = wire(1, 1, report_body(measurements=[["2", 1.0, 1.0], m]))
    expected = _outcome(lambda: _measurement(m, "RangeReport.measurements[1]", "1"))
    assert _outcome(lambda: decode(data, RangeReport).measurements[1]) == expected


@given(
    st.one_of(
        st.lists(field_values, min_size=2, max_size=2), st.lists(field_values, max_size=3), field_values
    )
)
@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow])
def test_decode_of_a_suspect_should_agree_with_the_general_check(s: Any) -> None:
    data = wire(2, 1, ["1", 3, [["4", 2.5], s]])
    expected = _outcome(lambda: _suspect(s, "Ballot.suspects[1]", {"4"}))
    assert _outcome(lambda: decode(data, Ballot).suspects[1]) == expected


# ---------------------------------------------------------------------------------------------------
# Fuzzing: nothing but ProtocolError ever escapes decode

msgpack_leaves = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.floats(),
    st.floats(width=32).map(lambda f: f),
    st.text(max_size=40),
    st.binary(max_size=20),
    node_ids,
    st.integers(0, 5),
)
msgpack_objects = st.recursive(
    msgpack_leaves,
    lambda children: st.one_of(
        st.lists(children, max_size=12),
        st.dictionaries(st.one_of(st.text(max_size=10), node_ids), children, max_size=6),
    ),
    max_leaves=60,
)


def _packable(obj: Any) -> bytes:
    try:
        return msgpack.packb(obj, use_bin_type=True)
    except (UnicodeEncodeError, OverflowError, ValueError):  # lone surrogates in hypothesis text
        assume(False)
        raise


@given(st.binary(max_size=600))
@settings(max_examples=400)
def test_decode_should_raise_only_protocol_errors_for_arbitrary_bytes(data: bytes) -> None:
    assert_only_protocol_errors(data)


@pytest.mark.slow
@given(msgpack_objects)
@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
def test_decode_should_raise_only_protocol_errors_for_arbitrary_msgpack(obj: Any) -> None:
    assert_only_protocol_errors(_packable(obj))


@pytest.mark.slow
@given(st.sampled_from(sorted(MESSAGE_TYPES)), st.integers(0, 2), msgpack_objects)
@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
def test_decode_should_raise_only_protocol_errors_for_garbage_bodies_in_valid_envelopes(
    code: int, version: int, body: Any
) -> None:
    assert_only_protocol_errors(_packable([code, version, body]))


def _leaf_paths(obj: Any, path: tuple = ()) -> list[tuple]:
    if isinstance(obj, list):
        return [p for i, v in enumerate(obj) for p in _leaf_paths(v, (*path, i))] or [path]
    if isinstance(obj, dict):
        return [p for k, v in obj.items() for p in _leaf_paths(v, (*path, k))] or [path]
    return [path]


def _replace(obj: Any, path: tuple, value: Any) -> Any:
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(obj, list):
        return [_replace(v, rest, value) if i == head else v for i, v in enumerate(obj)]
    return {k: _replace(v, rest, value) if k == head else v for k, v in obj.items()}


@pytest.mark.slow
@given(messages, st.data())
@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
def test_decode_should_raise_only_protocol_errors_for_valid_messages_with_one_field_replaced(
    msg: Any, data: st.DataObject
) -> None:
    structure = msgpack.unpackb(encode(msg), strict_map_key=False)
    path = data.draw(st.sampled_from(_leaf_paths(structure)))
    replacement = data.draw(msgpack_objects)
    assert_only_protocol_errors(_packable(_replace(structure, path, replacement)))


@pytest.mark.slow
@given(messages, st.data())
@settings(max_examples=100, suppress_health_check=[HealthCheck.too_slow])
def test_decode_should_reject_every_truncation_of_a_valid_encoding(msg: Any, data: st.DataObject) -> None:
    encoded = encode(msg)
    cut = data.draw(st.integers(0, len(encoded) - 1))
    with pytest.raises(ProtocolError) as info:
        decode(encoded[:cut])
    assert info.value.reason is R.NOT_MSGPACK


def test_decode_should_reject_all_prefixes_of_an_eight_node_report() -> None:
    encoded = encode(report8())
    for cut in range(len(encoded)):
        with pytest.raises(ProtocolError):
            decode(encoded[:cut])


@pytest.mark.slow
@given(messages, st.data())
@settings(max_examples=300, suppress_health_check=[HealthCheck.too_slow])
def test_decode_should_raise_only_protocol_errors_for_bit_flipped_encodings(
    msg: Any, data: st.DataObject
) -> None:
    encoded = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 3))):
        bit = data.draw(st.integers(0, 8 * len(encoded) - 1))
        encoded[bit // 8] ^= 1 << (bit % 8)
    assert_only_protocol_errors(bytes(encoded))


def test_every_single_bit_flip_of_an_eight_node_report_should_give_a_message_or_protocol_error() -> None:
    encoded = encode(report8())
    outcomes = {"message": 0, "rejected": 0}
    for bit in range(8 * len(encoded)):
        flipped = bytearray(encoded)
        flipped[bit // 8] ^= 1 << (bit % 8)
        try:
            decode(bytes(flipped))
            outcomes["message"] += 1
        except ProtocolError:
            outcomes["rejected"] += 1
    assert outcomes["rejected"] > 0 and outcomes["message"] > 0  # e.g. flipped float mantissas still decode
    assert sum(outcomes.values()) == 8 * len(encoded)


# ---------------------------------------------------------------------------------------------------
# Freshness


def test_sequence_guard_should_accept_increasing_and_reject_replayed_and_stale_numbers() -> None:
    guard = SequenceGuard(restart_after_s=5.0)
    guard.check("1", 10, now=0.0)
    guard.check("1", 12, now=0.1)
    with pytest.raises(ProtocolError) as replayed:
        guard.check("1", 12, now=0.2)
    assert replayed.value.reason is R.REPLAYED
    with pytest.raises(ProtocolError) as stale:
        guard.check("1", 11, now=0.3)
    assert stale.value.reason is R.STALE
    assert "11" in str(stale.value) and "12" in str(stale.value)
    assert guard.last("1") == 12


def test_sequence_guard_should_track_senders_independently() -> None:
    guard = SequenceGuard()
    guard.check("1", 5, now=0.0)
    guard.check("2", 1, now=0.0)
    guard.check("2", 2, now=0.1)
    with pytest.raises(ProtocolError):
        guard.check("1", 5, now=0.2)
    assert (guard.last("1"), guard.last("2"), guard.last("3")) == (5, 2, None)


def test_sequence_guard_should_accept_a_restart_only_after_silence() -> None:
    guard = SequenceGuard(restart_after_s=5.0)
    guard.check("1", 900, now=100.0)
    with pytest.raises(ProtocolError):
        guard.check("1", 0, now=104.0)
    with pytest.raises(ProtocolError):
        guard.check("1", 1, now=105.0)  # exactly restart_after_s is not more than it
    guard.check("1", 2, now=105.01)  # rejected attempts did not refresh the sender's time
    assert guard.last("1") == 2
    with pytest.raises(ProtocolError):
        guard.check("1", 1, now=105.02)


def test_sequence_guard_should_forget_silent_senders_and_bound_memory() -> None:
    guard = SequenceGuard(restart_after_s=1.0, forget_after_s=10.0, max_senders=3)
    for i in range(3):
        guard.check(str(i), 7, now=float(i))
    assert len(guard) == 3
    guard.check("0", 8, now=3.0)  # "0" becomes the most recently heard
    guard.check("new", 1, now=3.5)  # evicts the least recently heard, "1"
    assert len(guard) == 3 and guard.last("1") is None and guard.last("0") == 8
    guard.check("new", 2, now=14.0)  # everything older than 4.0 is forgotten
    assert len(guard) == 1 and guard.last("0") is None


def test_sequence_guard_forget_should_let_a_sender_start_over() -> None:
    guard = SequenceGuard(restart_after_s=60.0)
    guard.check("1", 50, now=0.0)
    guard.forget("1")
    guard.forget("never-seen")
    guard.check("1", 0, now=0.1)
    assert guard.last("1") == 0


@pytest.mark.parametrize(
    "kwargs",
    [{"restart_after_s": 0.0}, {"restart_after_s": math.nan}, {"forget_after_s": 1.0}, {"max_senders": 0}],
)
def test_sequence_guard_should_reject_bad_parameters(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        SequenceGuard(**kwargs)


@given(st.lists(st.tuples(st.sampled_from("abc"), st.integers(0, 20), st.floats(0, 2)), max_size=60))
@settings(max_examples=150)
def test_sequence_guard_should_never_accept_a_non_increasing_number_within_the_restart_window(
    events: list[tuple[str, int, float]],
) -> None:
    guard = SequenceGuard(restart_after_s=3.0, forget_after_s=30.0)
    accepted: dict[str, tuple[int, float]] = {}
    now = 0.0
    for sender, seq, dt in events:
        now += dt
        try:
            guard.check(sender, seq, now)
        except ProtocolError as exc:
            last_seq, last_t = accepted[sender]
            assert seq <= last_seq and now - last_t <= 3.0
            assert exc.reason is (R.REPLAYED if seq == last_seq else R.STALE)
        else:
            if sender in accepted:
                last_seq, last_t = accepted[sender]
                assert seq > last_seq or now - last_t > 3.0
            accepted[sender] = (seq, now)


# ---------------------------------------------------------------------------------------------------
# Key scheme


def test_swarm_keys_should_build_the_documented_keys_and_patterns() -> None:
    keys = SwarmKeys("lab")
    assert keys.ranges("3") == "uwb/lab/3/ranges"
    assert keys.ballot("3") == "uwb/lab/3/ballot"
    assert keys.state("3") == "uwb/lab/3/state"
    assert keys.alive("3") == "uwb/lab/3/alive"
    assert keys.poses("3") == "uwb/lab/3/poses"
    assert keys.all_ranges() == "uwb/lab/*/ranges"
    assert keys.all_ballots() == "uwb/lab/*/ballot"
    assert keys.all_states() == "uwb/lab/*/state"
    assert keys.all_alive() == "uwb/lab/*/alive"
    assert keys.all_poses() == "uwb/lab/*/poses"
    assert keys.everything() == "uwb/lab/**"
    assert SwarmKeys("s1", prefix="test/abc123/uwb").ranges("n-1") == "test/abc123/uwb/s1/n-1/ranges"


prefixes = st.lists(st.from_regex(r"[A-Za-z0-9_.-]{1,12}", fullmatch=True), min_size=1, max_size=4).map(
    "/".join
)


@pytest.mark.slow
@given(node_ids, node_ids, prefixes, st.sampled_from(list(Channel)))
@settings(max_examples=150)
def test_swarm_keys_should_parse_back_what_they_build_and_be_valid_zenoh_keys(
    swarm: str, node: str, prefix: str, channel: Channel
) -> None:
    keys = SwarmKeys(swarm, prefix)
    key = keys.key(node, channel)
    assert keys.parse(key) == ParsedKey(node, channel)
    assert keys.node_of(key) == node
    concrete = zenoh.KeyExpr(key)
    assert zenoh.KeyExpr(keys.pattern(channel)).includes(concrete)
    assert zenoh.KeyExpr(keys.everything()).includes(concrete)
    other = next(c for c in Channel if c is not channel)
    assert not zenoh.KeyExpr(keys.pattern(other)).intersects(concrete)


@pytest.mark.parametrize(
    "key",
    [
        "uwb/other/3/ranges",  # another swarm
        "test/uwb/lab/3/ranges",  # another prefix
        "uwb/lab/3/ranges/extra",
        "uwb/lab/ranges",
        "uwb/lab/3/unknown",
        "uwb/lab/*/ranges",
        "uwb/lab/**",
        "uwb/lab/a$b/ranges",
        "uwb/lab//ranges",
        "uwb/lab/3/",
        "uwb/lab",
        "",
        None,
        42,
    ],
)
def test_node_of_should_return_none_for_keys_outside_the_scheme(key: Any) -> None:
    assert SwarmKeys("lab").node_of(key) is None
    assert SwarmKeys("lab").parse(key) is None


@pytest.mark.parametrize("swarm", ["", "a/b", "*", "**", "$x", "a b", "x" * 33, "é", None])
def test_swarm_keys_should_reject_bad_swarm_names(swarm: Any) -> None:
    with pytest.raises(KeySchemeError, match="swarm name"):
        SwarmKeys(swarm)


@pytest.mark.parametrize(
    "prefix", ["", "/uwb", "uwb/", "a//b", "u*", "**", "a$b", "a?b", "@uwb", "x" * 65, 5]
)
def test_swarm_keys_should_reject_bad_prefixes(prefix: Any) -> None:
    with pytest.raises(KeySchemeError, match="prefix"):
        SwarmKeys("lab", prefix)


@pytest.mark.parametrize("node", ["", "*", "a/b", "$*", "x" * 33])
def test_swarm_keys_should_reject_bad_node_ids(node: str) -> None:
    keys = SwarmKeys("lab")
    with pytest.raises(KeySchemeError, match="node id"):
        keys.ranges(node)
    with pytest.raises(ValueError):
        keys.key(node, Channel.ALIVE)


def test_decode_memo_should_decode_each_payload_once_and_raise_every_time_for_bad_ones():
    memo = DecodeMemo(maxsize=2)
    report = RangeReport("1", 3, 1.5, (Measurement("2", 4.25, 1.4),))
    payload = encode(report)
    first = memo(payload, RangeReport)
    assert first == report and memo(bytes(payload), RangeReport) is first  # equal bytes, one decode
    assert (memo.hits, memo.misses) == (1, 1)
    with pytest.raises(ProtocolError) as wrong:  # the expected type is part of what is remembered
        memo(payload, Ballot)
    assert wrong.value.reason is ProtocolErrorReason.UNEXPECTED_TYPE
    for _ in range(2):
        with pytest.raises(ProtocolError) as bad:
            memo(b"\xc1", RangeReport)
        assert bad.value.reason is ProtocolErrorReason.NOT_MSGPACK
    assert memo(bytearray(payload), RangeReport) == report  # not remembered, decoded as it is
    others = [encode(RangeReport("1", seq, 1.5, ())) for seq in (4, 5)]
    for other in others:
        memo(other, RangeReport)
    assert memo(payload, RangeReport) is not first  # dropped (oldest first) and decoded again
    assert memo.misses == 4
    with pytest.raises(ValueError, match="maxsize"):
        DecodeMemo(0)
