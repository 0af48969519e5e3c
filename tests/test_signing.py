"""Signed envelopes, rosters, key files and the signed agent core (no Zenoh: bytes and time passed in)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import time

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.cli import main
from agent.core import AgentConfig, AgentConfigError, AgentCore
from agent.estimation import EstimatorConfig
from agent.roster import (
    SecurityFileError,
    SecurityFiles,
    key_paths,
    load_roster,
    load_signing_key,
    parse_roster,
    roster_toml,
    write_key_pair,
)
from agent.tracker import FrameConfig
from protocol.codec import MAX_PAYLOAD_BYTES, encode
from protocol.errors import ProtocolError
from protocol.errors import ProtocolErrorReason as R
from protocol.keys import Channel, SwarmKeys
from protocol.messages import Ballot, Measurement, RangeReport, Suspect
from protocol.signing import (
    SIGNED_TYPE,
    Role,
    Roster,
    RosterEntry,
    Sealer,
    SigningKey,
    Verifier,
    VerifyMemo,
    is_signed,
    key_id,
    parse_envelope,
    parse_public_key,
    screen,
)
from protocol.types import RangeMeasurement

SWARM = "lab"
KEYS = SwarmKeys(SWARM, "test/signing/uwb")
IDS = tuple(str(i) for i in range(1, 9))
CONFIG = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=0.07)))


def node_key(node: str, generation: int = 0) -> SigningKey:
    """A deterministic key per node (and key generation, for rotation)."""
    return SigningKey.from_seed(hashlib.sha256(f"{node}/{generation}".encode()).digest())


def roster_of(ids=IDS, roles: dict[str, frozenset[Role]] | None = None, generations=(0,)) -> Roster:
    roles = roles or {}
    return Roster.of(
        (
            RosterEntry(
                n, tuple(node_key(n, g).public_raw for g in generations), roles.get(n, frozenset(Role))
            )
            for n in ids
        ),
        SWARM,
    )


def sealer(node: str, boot: int = 1_000, generation: int = 0) -> Sealer:
    return Sealer(node, SWARM, node_key(node, generation), boot)


def ballot(voter: str, epoch: int, *names: str) -> bytes:
    return encode(Ballot(voter, epoch, tuple(Suspect(n, 5.0) for n in names)))


def report(node: str, seq: int, t: float, peer: str = "3") -> bytes:
    return encode(RangeReport(node, seq, t, (Measurement(peer, 2.0, t),)))


def rejected(verifier: Verifier, data: bytes, key: str, node: str, channel: Channel, now: float = 0.0) -> R:
    with pytest.raises(ProtocolError) as info:
        verifier.open(data, key, node, channel, now)
    return info.value.reason


# ------------------------------------------------------------------------------------------- envelopes


def test_an_envelope_should_open_to_its_message_on_its_key_and_nowhere_else():
    inner = ballot("2", 7, "5")
    data = sealer("2").seal(inner, KEYS.ballot("2"))
    assert is_signed(data) and not is_signed(inner)
    env = parse_envelope(data)
    assert (env.signer, env.kid, env.boot, env.seq, env.inner) == ("2", node_key("2").kid, 1_000, 1, inner)
    assert (
        data[1] == SIGNED_TYPE and len(data) == len(inner) + 87
    )  # 3 + signer 2 + kid 10 + boot 3 + seq 1 + bin 2 + 66
    verifier = Verifier(SWARM, roster_of())
    assert verifier.open(data, KEYS.ballot("2"), "2", Channel.BALLOT, 0.0) == inner
    assert screen(data) is None and screen(inner) is R.UNSIGNED and screen(b"\x00") is R.BAD_ENVELOPE
    # the signature covers the key and the swarm name: moved anywhere else it does not hold
    assert (
        rejected(Verifier(SWARM, roster_of()), data, KEYS.ranges("2"), "2", Channel.RANGES) is R.BAD_SIGNATURE
    )
    other = SwarmKeys(SWARM, "test/other/uwb").ballot("2")
    assert rejected(Verifier(SWARM, roster_of()), data, other, "2", Channel.BALLOT) is R.BAD_SIGNATURE
    assert (
        rejected(Verifier("lab2", roster_of()), data, KEYS.ballot("2"), "2", Channel.BALLOT)
        is R.BAD_SIGNATURE
    )


def test_every_check_should_reject_with_its_own_reason_before_the_signature_is_tried():
    roster = roster_of(roles={"7": frozenset({Role.RANGER})})
    key = KEYS.ballot("2")
    good = sealer("2").seal(ballot("2", 1), key)
    flipped = bytearray(good)
    flipped[-67] ^= 0x01  # the last byte of the message inside
    outsider = Sealer("9", SWARM, node_key("9"), 1).seal(ballot("9", 1), KEYS.ballot("9"))
    impostor = Sealer("2", SWARM, node_key("9"), 1).seal(ballot("2", 1), key)  # its own key, 2's name
    forged_kid = bytearray(impostor)
    forged_kid[7:15] = node_key("2").kid  # names 2's key id, signed with its own key
    cases = [
        (b"\xc1 not msgpack at all", key, "2", Channel.BALLOT, R.BAD_ENVELOPE),
        (ballot("2", 1), key, "2", Channel.BALLOT, R.UNSIGNED),
        (b"\x00" * (MAX_PAYLOAD_BYTES + 1), key, "2", Channel.BALLOT, R.OVERSIZE),
        (good[:-1], key, "2", Channel.BALLOT, R.BAD_ENVELOPE),
        (good[:40] + good[-66:], key, "2", Channel.BALLOT, R.BAD_ENVELOPE),
        (outsider, KEYS.ballot("9"), "9", Channel.BALLOT, R.UNKNOWN_SIGNER),
        (sealer("3").seal(ballot("3", 1), key), key, "2", Channel.BALLOT, R.SIGNER_MISMATCH),
        (
            sealer("7").seal(ballot("7", 1), KEYS.ballot("7")),
            KEYS.ballot("7"),
            "7",
            Channel.BALLOT,
            R.NOT_PERMITTED,
        ),
        (impostor, key, "2", Channel.BALLOT, R.UNKNOWN_KEY),
        (bytes(forged_kid), key, "2", Channel.BALLOT, R.BAD_SIGNATURE),
        (bytes(flipped), key, "2", Channel.BALLOT, R.BAD_SIGNATURE),
    ]
    for data, k, node, channel, reason in cases:
        verifier = Verifier(SWARM, roster)
        assert rejected(verifier, data, k, node, channel) is reason, reason
        assert verifier.last(k) is None  # nothing that failed moved the replay state
    # a ranger may publish ranges
    ranges = sealer("7").seal(report("7", 1, 0.0), KEYS.ranges("7"))
    assert Verifier(SWARM, roster).open(ranges, KEYS.ranges("7"), "7", Channel.RANGES, 0.0)


def test_replays_should_be_refused_and_a_restart_with_a_newer_boot_accepted():
    key = KEYS.ranges("2")
    verifier = Verifier(SWARM, roster_of(), forget_after_s=60.0)
    first = sealer("2", boot=1_000)
    sent = [first.seal(report("2", k, 0.1 * k), key) for k in range(1, 4)]
    assert verifier.open(sent[0], key, "2", Channel.RANGES, 0.0)
    assert verifier.open(sent[2], key, "2", Channel.RANGES, 0.1)  # a lost envelope in between is fine
    assert rejected(verifier, sent[2], key, "2", Channel.RANGES, 0.2) is R.REPLAYED
    assert rejected(verifier, sent[1], key, "2", Channel.RANGES, 0.2) is R.STALE
    # a forged envelope with a fresh sequence number does not move the state
    forged = bytearray(first.seal(report("2", 9, 0.9), key))
    forged[-1] ^= 0xFF
    assert rejected(verifier, bytes(forged), key, "2", Channel.RANGES, 0.3) is R.BAD_SIGNATURE
    assert verifier.last(key) == (1_000, 3)
    # the signer restarts: a newer boot, its sequence numbers start again at 1
    restarted = sealer("2", boot=2_000)
    again = restarted.seal(report("2", 1, 1.0), key)
    assert verifier.open(again, key, "2", Channel.RANGES, 1.0)
    assert verifier.reboots == 1 and verifier.last(key) == (2_000, 1)
    # what the earlier run sent is now a replay, even with sequence numbers never seen
    later_old = first.seal(report("2", 10, 1.1), key)
    assert rejected(verifier, later_old, key, "2", Channel.RANGES, 1.1) is R.STALE_BOOT
    # ballots keep their own sequence numbers: a ballot does not make the next report stale
    assert verifier.open(
        restarted.seal(ballot("2", 5), KEYS.ballot("2")), KEYS.ballot("2"), "2", Channel.BALLOT, 1.2
    )
    assert verifier.open(restarted.seal(report("2", 2, 1.3), key), key, "2", Channel.RANGES, 1.3)
    # a signer silent for forget_after_s is forgotten (a clock that stepped back across a restart)
    assert verifier.open(later_old, key, "2", Channel.RANGES, 62.0)


def test_forged_signatures_should_spend_a_budget_per_key_after_which_the_key_is_dropped_unchecked():
    key = KEYS.ballot("2")
    verifier = Verifier(SWARM, roster_of(), failure_budget=5.0)
    forger = Sealer("2", SWARM, node_key("2"), 100)
    honest = sealer("2", boot=10)

    def forged() -> bytes:
        data = bytearray(forger.seal(ballot("2", 1), key))
        data[-1] ^= 0xFF
        return bytes(data)

    reasons = [rejected(verifier, forged(), key, "2", Channel.BALLOT, 1.0) for _ in range(8)]
    assert reasons == [R.BAD_SIGNATURE] * 5 + [R.RATE_LIMITED] * 3
    # other keys are not affected; this one gets a token back every 1 / budget seconds
    other = sealer("3").seal(ballot("3", 1), KEYS.ballot("3"))
    assert verifier.open(other, KEYS.ballot("3"), "3", Channel.BALLOT, 1.0)
    assert (
        rejected(verifier, honest.seal(ballot("2", 2), key), key, "2", Channel.BALLOT, 1.1) is R.RATE_LIMITED
    )
    assert verifier.open(honest.seal(ballot("2", 3), key), key, "2", Channel.BALLOT, 1.5)
    assert verifier.open(
        honest.seal(ballot("2", 4), key), key, "2", Channel.BALLOT, 1.5
    )  # good ones are free
    assert rejected(verifier, forged(), key, "2", Channel.BALLOT, 1.5) is R.BAD_SIGNATURE


def test_a_shared_memo_should_verify_each_envelope_once_and_every_receiver_keep_its_own_replay_state():
    memo = VerifyMemo(maxsize=4)
    receivers = [Verifier(SWARM, roster_of(), memo=memo) for _ in range(3)]
    key = KEYS.ballot("2")
    data = sealer("2").seal(ballot("2", 1), key)
    for v in receivers:
        assert v.open(data, key, "2", Channel.BALLOT, 0.0)
    assert (memo.misses, memo.hits) == (1, 2)
    assert rejected(receivers[0], data, key, "2", Channel.BALLOT) is R.REPLAYED
    # the memo holds only what verified, and is bound to the public key in force
    rotated = Verifier(SWARM, roster_of(generations=(1,)), memo=memo)
    assert rejected(rotated, data, key, "2", Channel.BALLOT) is R.UNKNOWN_KEY


@given(st.binary(max_size=300))
def test_random_bytes_should_only_ever_raise_protocol_errors(data):
    verifier = Verifier(SWARM, roster_of())
    for payload in (
        data,
        bytes((0x98, 0x10, 0x01)) + data,
        bytes((0x98, 0x10, 0x01)) + data + b"\xc4\x40" + data[:64],
    ):
        with contextlib.suppress(ProtocolError):
            verifier.open(payload, KEYS.ballot("2"), "2", Channel.BALLOT, 0.0)
        # the receiving thread's screen never drops what the full check would take, and names its reason
        reason = screen(payload)
        if reason is not None:
            with pytest.raises(ProtocolError) as info:
                parse_envelope(payload)
            assert info.value.reason is reason


def test_a_well_formed_envelope_with_wrong_field_types_should_be_a_bad_envelope():
    def env(*fields) -> bytes:
        return msgpack.packb([SIGNED_TYPE, 1, *fields, b"\x00" * 64], use_bin_type=True)

    kid = node_key("2").kid
    for fields in (
        ("bad id!", kid, 1, 1, b"x"),
        ("2", b"short", 1, 1, b"x"),
        ("2", kid, -1, 1, b"x"),
        ("2", kid, 1, True, b"x"),
        ("2", kid, 1, 1, "not bytes"),
    ):
        assert rejected(
            Verifier(SWARM, roster_of()), env(*fields), KEYS.ballot("2"), "2", Channel.BALLOT
        ) is (R.BAD_ENVELOPE), fields


# ------------------------------------------------------------------------------------- the signed core


def signed_core(node: str = "1", roster: Roster | None = None, now: float = 0.0) -> AgentCore:
    roster = roster if roster is not None else roster_of()
    return AgentCore(
        node,
        CONFIG,
        now,
        keys=KEYS,
        sealer=sealer(node),
        verifier=Verifier(SWARM, roster),
    )


def test_a_signed_core_should_sign_what_it_sends_and_take_only_members_signed_messages():
    a, b = signed_core("1"), signed_core("2")
    published = a.on_own_measurements([RangeMeasurement(0.0, "1", "3", 2.5)], 0.0)
    assert published is not None and is_signed(published.payload)
    assert b.on_range_report(published.payload, KEYS.ranges("1"), 0.01) is not None
    assert b.counters["rx.verified"] == 1
    # unsigned, from an outsider, under another member's key: each counted by its reason and dropped
    assert b.on_range_report(report("1", 50, 0.0), KEYS.ranges("1"), 0.02) is None
    outsider = Sealer("9", SWARM, node_key("9"), 1)
    assert b.on_ballot(outsider.seal(ballot("9", 1, "3"), KEYS.ballot("9")), KEYS.ballot("9"), 0.03) is None
    member3 = sealer("3")
    assert b.on_ballot(member3.seal(ballot("4", 1, "3"), KEYS.ballot("4")), KEYS.ballot("4"), 0.04) is None
    assert b.on_range_report(published.payload, KEYS.ranges("1"), 0.05) is None
    c = b.counters
    assert (c["invalid.unsigned"], c["invalid.unknown_signer"], c["invalid.signer_mismatch"]) == (1, 1, 1)
    assert c["invalid.replayed"] == 1 and b.tally.ballots(1) == {}
    # a member's ballot: the message inside must name the signer too
    assert b.on_ballot(member3.seal(ballot("4", 1, "5"), KEYS.ballot("3")), KEYS.ballot("3"), 0.06) is None
    assert b.counters["invalid.key_mismatch"] == 1


def test_a_signed_core_should_refuse_ballots_too_old_to_count_and_keep_voters_to_the_roster():
    core = signed_core("1", roster_of(IDS[:6], roles={"6": frozenset({Role.RANGER})}))
    for node in (*IDS, "x"):
        core.on_member_joined(node, 0.0)
    assert core.members == frozenset(IDS[:6])
    assert core.counters["invalid.not_in_roster"] == 3
    assert core._voters() == set(IDS[:5])
    for k in range(1, 40):  # run frames so that the open epoch moves on
        core.tick(k * 0.1 + 0.02)
    old = core.tally.open_epoch - CONFIG.voting.stand_epochs - 1
    two = sealer("2")
    assert core.on_ballot(two.seal(ballot("2", old, "3"), KEYS.ballot("2")), KEYS.ballot("2"), 4.0) is None
    assert core.counters["invalid.stale_epoch"] == 1
    assert core.on_ballot(two.seal(ballot("2", old + 1, "3"), KEYS.ballot("2")), KEYS.ballot("2"), 4.0)


def test_a_reloaded_roster_should_admit_new_members_and_a_rotated_key_replace_the_old_one():
    core = signed_core("1", roster_of(IDS[:4]))
    for node in IDS:
        core.on_member_joined(node, 0.0)
    assert core.members == frozenset(IDS[:4])
    core.set_roster(roster_of(IDS))
    assert core.members == frozenset(IDS) and core.counters["roster.reloaded"] == 1
    # rotation: node 2 gets a second key; both verify while the roster lists both
    core.set_roster(roster_of(IDS, generations=(0, 1)))
    two = sealer("2")
    assert core.on_ballot(two.seal(ballot("2", 1), KEYS.ballot("2")), KEYS.ballot("2"), 0.0)
    two.rekey(node_key("2", 1))
    assert core.on_ballot(two.seal(ballot("2", 2), KEYS.ballot("2")), KEYS.ballot("2"), 0.0)
    # the old key is removed from the roster: what it signs is refused
    core.set_roster(roster_of(IDS, generations=(1,)))
    old = sealer("2", boot=5_000)
    assert core.on_ballot(old.seal(ballot("2", 3), KEYS.ballot("2")), KEYS.ballot("2"), 0.0) is None
    assert core.counters["invalid.unknown_key"] == 1
    # the agent's own key
    core.set_signing_key(node_key("1", 1))
    assert core.signing_key.kid == node_key("1", 1).kid
    open_core = AgentCore("1", CONFIG, 0.0, keys=KEYS)
    with pytest.raises(AgentConfigError):
        open_core.set_roster(roster_of())
    with pytest.raises(AgentConfigError):
        open_core.set_signing_key(node_key("1"))


def test_an_open_core_should_take_signed_messages_unverified_as_it_takes_unsigned_ones():
    core = AgentCore("1", CONFIG, 0.0, keys=KEYS)
    for node in IDS:
        core.on_member_joined(node, 0.0)
    signed = Sealer("9", SWARM, node_key("9"), 1).seal(ballot("9", 1, "3"), KEYS.ballot("9"))
    assert core.on_ballot(signed, KEYS.ballot("9"), 0.0) is not None
    assert core.counters["rx.unverified"] == 1 and not core.signed and core.roster is None
    assert core.on_ballot(signed[:-1], KEYS.ballot("9"), 0.0) is None
    assert core.counters["invalid.bad_envelope"] == 1


# ---------------------------------------------------------------------------------- files and keygen


def test_keygen_should_write_a_private_key_only_its_owner_reads_and_a_roster_entry(tmp_path, capsys):
    assert main(["keygen", "--id", "3", "--out", str(tmp_path)]) == 0
    private_path, public_path = key_paths(tmp_path, "3")
    assert os.stat(private_path).st_mode & 0o777 == 0o600
    key = load_signing_key(private_path)
    assert parse_public_key(public_path.read_text().strip()) == key.public_raw
    out = capsys.readouterr().out
    entry = out[out.index("[nodes") :]
    roster = parse_roster(entry)
    assert roster.entries["3"].keys == (key.public_raw,) and roster.entries["3"].roles == frozenset(Role)
    assert key.kid == key_id(key.public_raw) and key.kid.hex() in out
    assert main(["keygen", "--id", "3", "--out", str(tmp_path)]) == 2  # never overwrites a key
    assert "refusing to overwrite" in capsys.readouterr().err


def test_roster_files_should_parse_and_name_what_is_wrong(tmp_path):
    keys = {n: node_key(n).public_text for n in ("1", "2", "a.b")}
    text = roster_toml(
        {
            "1": ([keys["1"]], None),
            "2": ([keys["2"], node_key("2", 1).public_text], ["voter"]),
            "a.b": ([keys["a.b"]], ["ranger"]),
        },
        swarm=SWARM,
    )
    path = tmp_path / "roster.toml"
    path.write_text(text)
    roster = load_roster(path)
    assert roster.swarm == SWARM and roster.nodes == {"1", "2", "a.b"}
    assert roster.voters == {"1", "2"} and len(roster.entries["2"].keys) == 2
    bad = {
        "nodes = 3": "no [nodes.<id>] table",
        '[nodes.1]\nkeys = ["ed25519:AAAA"]': "holds 3 bytes",
        '[nodes.1]\nkeys = ["rsa:AAAA"]': "ed25519:",
        f'[nodes.1]\nkeys = ["{keys["1"]}"]\nroles = ["king"]': "unknown role",
        f'[nodes.1]\nkeys = ["{keys["1"]}"]\nkees = 1': "unknown key(s) ['kees']",
        f'[nodes."bad id"]\nkeys = ["{keys["1"]}"]': "invalid node id",
        "[nodes.1": "not valid TOML",
        f'swarms = "x"\n[nodes.1]\nkeys = ["{keys["1"]}"]': "unknown top-level",
    }
    for body, message in bad.items():
        with pytest.raises(SecurityFileError, match=None) as info:
            parse_roster(body, "r.toml")
        assert message in str(info.value) and "r.toml" in str(info.value), (body, str(info.value))
    with pytest.raises(SecurityFileError, match="cannot read roster"):
        load_roster(tmp_path / "missing.toml")
    (tmp_path / "not.key").write_text("hello")
    with pytest.raises(SecurityFileError, match="not an unencrypted PEM"):
        load_signing_key(tmp_path / "not.key")


def test_security_files_should_hand_back_what_changed_and_keep_the_old_on_a_broken_file(tmp_path):
    roster_path = tmp_path / "roster.toml"
    roster_path.write_text(roster_toml({"1": ([node_key("1").public_text], None)}))
    private_path, _ = write_key_pair(tmp_path, "1", node_key("1"))
    files = SecurityFiles(roster_path, private_path)
    roster, key = files.load()
    assert roster.nodes == {"1"} and key.kid == node_key("1").kid
    assert files.changed() == (None, None, [])
    roster_path.write_text(roster_toml({n: ([node_key(n).public_text], None) for n in ("1", "2")}))
    stamp = time.time_ns() + 10**9
    os.utime(roster_path, ns=(stamp, stamp))  # a new modification time, whatever the file system's clock
    roster, key, errors = files.changed()
    assert roster.nodes == {"1", "2"} and key is None and errors == []
    roster_path.write_text("[nodes.1")
    os.utime(roster_path, ns=(stamp + 10**9, stamp + 10**9))
    roster, key, errors = files.changed()
    assert roster is None and len(errors) == 1 and "keeping the previous one" in errors[0]
    roster, key, errors = files.changed(force=True)  # SIGHUP: read again even if unchanged
    assert key.kid == node_key("1").kid and len(errors) == 1


def test_agent_flags_should_refuse_a_roster_without_a_key_and_a_roster_without_the_node(tmp_path, capsys):
    roster_path = tmp_path / "roster.toml"
    roster_path.write_text(roster_toml({"2": ([node_key("2").public_text], None)}, swarm="other"))
    private_path, _ = write_key_pair(tmp_path, "1", node_key("1"))
    base = ["agent", "--id", "1", "--swarm", SWARM]
    assert main([*base, "--roster", str(roster_path)]) == 2
    assert "--roster needs --key" in capsys.readouterr().err
    assert main([*base, "--roster", str(roster_path), "--key", str(private_path)]) == 2
    assert "is for swarm 'other'" in capsys.readouterr().err
    roster_path.write_text(roster_toml({"2": ([node_key("2").public_text], None)}))
    assert main([*base, "--roster", str(roster_path), "--key", str(private_path)]) == 2
    assert "does not list node '1'" in capsys.readouterr().err
    roster_path.write_text(roster_toml({"1": ([node_key("1", 1).public_text], None)}))
    assert main([*base, "--roster", str(roster_path), "--key", str(private_path)]) == 2
    assert "does not list the key" in capsys.readouterr().err
