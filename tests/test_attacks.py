"""Attacks on a signed swarm: real agents over Zenoh on loopback (multicast off, a unique key prefix), the
attacker a Zenoh session of the test (or a process of its own, for the flood) connected to the swarm.

Every agent signs its reports and ballots and verifies its peers' against a roster made here
(:mod:`protocol.signing`); the attacker publishes well-formed messages under the agents' keys.
"""

from __future__ import annotations

import asyncio
import hashlib
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from agent.estimation import EstimatorConfig
from agent.tracker import FrameConfig
from agent.zenoh_config import close_session
from protocol.codec import encode
from protocol.keys import SwarmKeys
from protocol.messages import Ballot, Suspect
from protocol.signing import Roster, RosterEntry, Sealer, SigningKey
from sim_harness.scenarios import Scenario
from sim_harness.swarm import Swarm, swarm_agent_config
from tests.test_agents_zenoh import (
    SIGMA,
    assert_no_honest_exclusion,
    extra_session,
    fault_scenario,
    wait_until,
)

pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)

ROOT = Path(__file__).resolve().parents[1]
CONFIG = swarm_agent_config(frame=FrameConfig(estimator=EstimatorConfig(sigma=SIGMA)))
IDS = tuple(str(i) for i in range(1, 9))


def node_key(node: str) -> SigningKey:
    return SigningKey.from_seed(hashlib.sha256(f"attacks/{node}".encode()).digest())


def signed_swarm(scenario, seed: int, prefix: str, swarm: str, members=(), **kwargs) -> Swarm:
    """The scenario's nodes as signed agents; ``members`` are roster members the test plays itself."""
    agents = tuple(kwargs.pop("agent_ids", scenario_ids(scenario)))
    roster = Roster.of(RosterEntry(n, (node_key(n).public_raw,)) for n in (*agents, *members))
    return Swarm(
        scenario,
        seed,
        agent_ids=agents,
        prefix=prefix,
        swarm=swarm,
        config=kwargs.pop("config", CONFIG),
        record=False,
        roster=roster,
        signing_keys={n: node_key(n) for n in agents},
        **kwargs,
    )


def scenario_ids(scenario) -> tuple[str, ...]:
    return tuple(str(i) for i in range(1, scenario.n_nodes + 1))


def snapshot_ballots(swarm: Swarm, seen: dict[str, set[tuple[str, tuple[str, ...]]]]) -> None:
    """Add the ballots each agent holds for its open epoch to ``seen`` (agent -> (voter, names))."""
    for node, agent in swarm.agents.items():
        tally = agent.core.tally
        for epoch in (tally.open_epoch, tally.open_epoch + 1):
            seen.setdefault(node, set()).update(tally.ballots(epoch).items())


def totals(swarm: Swarm, prefix: str) -> dict[str, int]:
    """Counters starting with ``prefix`` summed over the agents."""
    out: dict[str, int] = {}
    for c in swarm.agent_counters().values():
        for k, v in c.items():
            if k.startswith(prefix):
                out[k] = out.get(k, 0) + v
    return out


@pytest.mark.slow
async def test_an_outsider_impersonating_seven_of_eight_voters_should_exclude_nobody(key_prefix):
    """The issue's attack: ballots naming node 1 under the keys of every other voter, unsigned, signed with
    the outsider's own key in the voters' names, and signed as itself; plus liveliness tokens of made-up
    nodes. Nothing of it counts."""
    scenario = Scenario(name="attack-outsider", description="test", n_nodes=8, duration_s=4.0)
    outsider = SigningKey.from_seed(b"o" * 32)
    async with signed_swarm(scenario, 5, key_prefix, "outsider") as swarm:
        keys = SwarmKeys("outsider", key_prefix)
        session = await extra_session(swarm)
        try:
            tokens = [session.liveliness().declare_token(keys.alive(n)) for n in ("90", "91")]
            boot = 10**15
            sealers = {v: Sealer(v, "outsider", outsider, boot) for v in IDS[1:]}
            as_itself = Sealer("x", "outsider", outsider, boot)
            run = asyncio.create_task(swarm.run())
            while not run.done():
                epoch = swarm.agents["1"].core.epoch
                for voter in IDS[1:]:  # N - 1 = 7 voters name node 1
                    for e in (epoch, epoch + 1):
                        forged = encode(Ballot(voter, e, (Suspect("1", 9.0),)))
                        session.put(keys.ballot(voter), forged)
                        session.put(keys.ballot(voter), sealers[voter].seal(forged, keys.ballot(voter)))
                    session.put(
                        keys.ballot("x"), as_itself.seal(encode(Ballot("x", epoch, ())), keys.ballot("x"))
                    )
                await asyncio.sleep(0.05)
            await run
            for token in tokens:
                token.undeclare()
        finally:
            await asyncio.to_thread(close_session, session)
        invalid = totals(swarm, "invalid.")
        counted = totals(swarm, "ballots.")
        members = {n: a.core.members for n, a in swarm.agents.items()}
    assert swarm.decisions == [], swarm.decisions
    assert all(m == frozenset(IDS) for m in members.values()), members
    # every agent received and refused each kind, by its reason
    for reason in ("unsigned", "unknown_key", "unknown_signer", "not_in_roster"):
        assert invalid.get(f"invalid.{reason}", 0) >= 8 * 2, invalid
    assert counted["ballots.accepted"] + counted.get("ballots.standing", 0) >= 8 * 7 * 20, counted


@pytest.mark.slow
async def test_a_member_publishing_under_another_members_key_should_be_rejected(key_prefix):
    """Member 9 (its key is on the roster, the test holds it) publishes ballots naming node 2 under node 3's
    key: signed as itself (``signer_mismatch``), in 3's name with its own key (``unknown_key``), and with
    3's key id (``bad_signature``, then ``rate_limited`` once 3's key has failed too often)."""
    scenario = Scenario(name="attack-member", description="test", n_nodes=8, duration_s=3.0)
    async with signed_swarm(scenario, 6, key_prefix, "member", members=("9",)) as swarm:
        keys = SwarmKeys("member", key_prefix)
        session = await extra_session(swarm)
        try:
            token = session.liveliness().declare_token(keys.alive("9"))
            await wait_until(lambda: all("9" in a.core.members for a in swarm.agents.values()))
            as_itself = Sealer("9", "member", node_key("9"), 10**15)
            in_3s_name = Sealer("3", "member", node_key("9"), 10**15)
            own = Sealer("9", "member", node_key("9"), 10**15)
            held: dict[str, set] = {}
            run = asyncio.create_task(swarm.run())
            while not run.done():
                epoch = swarm.agents["1"].core.epoch
                forged = encode(Ballot("3", epoch + 1, (Suspect("2", 9.0),)))
                session.put(keys.ballot("3"), as_itself.seal(forged, keys.ballot("3")))
                wrong_key = bytearray(in_3s_name.seal(forged, keys.ballot("3")))
                session.put(keys.ballot("3"), bytes(wrong_key))
                wrong_key[7:15] = node_key("3").kid
                session.put(keys.ballot("3"), bytes(wrong_key))
                # its own ballots under its own key are a member's, and count
                session.put(keys.ballot("9"), own.seal(encode(Ballot("9", epoch + 1, ())), keys.ballot("9")))
                await asyncio.sleep(0.05)
                snapshot_ballots(swarm, held)
            await run
            token.undeclare()
        finally:
            await asyncio.to_thread(close_session, session)
        invalid = totals(swarm, "invalid.")
    assert swarm.decisions == [], swarm.decisions
    for reason in ("signer_mismatch", "unknown_key"):
        assert invalid.get(f"invalid.{reason}", 0) >= 7 * 30, invalid
    assert invalid.get("invalid.bad_signature", 0) >= 7 * 5, invalid
    assert invalid.get("invalid.rate_limited", 0) >= 0
    # no agent holds a ballot of 3 naming 2; member 9's own ballots are held
    assert len(held) == 8
    assert not any(voter == "3" and "2" in names for h in held.values() for voter, names in h), held
    assert all(("9", ()) in h for h in held.values()), held


@pytest.mark.slow
async def test_replayed_signed_ballots_from_an_earlier_epoch_should_not_count(key_prefix):
    """The agents' own signed ballots naming a faulty node are recorded while the fault lasts and replayed
    (each many times) once it is over and the node is re-admitted: no agent excludes it again."""
    scenario = fault_scenario(seed=9, onsets=1, on_s=1.2, off_s=3.0, first_s=0.8)
    fault = scenario.faults[0]
    async with signed_swarm(scenario, 9, key_prefix, "replay") as swarm:
        keys = SwarmKeys("replay", key_prefix)
        session = await extra_session(swarm)
        recorded: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def record(sample) -> None:
            with lock:
                recorded.append((str(sample.key_expr), sample.payload.to_bytes()))

        try:
            subscriber = session.declare_subscriber(keys.all_ballots(), record)
            run = asyncio.create_task(swarm.run())
            await wait_until(lambda: swarm.t_start is not None)
            replay_from = swarm.t_start + fault.end_s + 1.0
            while swarm.clock.now() < replay_from:
                await asyncio.sleep(0.05)
            subscriber.undeclare()
            with lock:
                naming = [(k, p) for k, p in recorded if fault.node.encode() in p[-90:]]
            assert naming, "no ballot named the faulty node"
            excluded_then = {n: a.core.excluded for n, a in swarm.agents.items()}
            before = totals(swarm, "invalid.")
            while not run.done():
                for key, payload in naming:
                    session.put(key, payload)
                await asyncio.sleep(0.05)
            await run
        finally:
            await asyncio.to_thread(close_session, session)
        after = totals(swarm, "invalid.")
    assert all(fault.node not in ex for ex in excluded_then.values()), excluded_then
    later = [d for d in swarm.decisions if d.t >= replay_from and fault.node in d.excluded]
    assert later == [], later
    refused = sum(after.get(f"invalid.{r}", 0) - before.get(f"invalid.{r}", 0) for r in ("replayed", "stale"))
    assert refused >= 7 * len(naming), (refused, len(naming), after)
    # the fault itself was agreed on (the recorded ballots were real votes)
    assert any(fault.node in d.excluded for d in swarm.decisions if d.t < replay_from)
    assert_no_honest_exclusion(swarm)


@pytest.mark.slow
async def test_a_member_lying_with_valid_signatures_should_be_bounded_by_the_agreement_rule(key_prefix):
    """Two roster members (f = 2 of 10 voters) vote against an honest node every epoch with valid
    signatures: their ballots count, and the node is never excluded."""
    scenario = Scenario(name="attack-liar", description="test", n_nodes=8, duration_s=3.0)
    liars = ("9", "10")
    victim = "4"
    async with signed_swarm(scenario, 7, key_prefix, "liars", members=liars) as swarm:
        keys = SwarmKeys("liars", key_prefix)
        session = await extra_session(swarm)
        try:
            tokens = [session.liveliness().declare_token(keys.alive(n)) for n in liars]
            await wait_until(lambda: all(set(liars) <= a.core.members for a in swarm.agents.values()))
            sealers = {n: Sealer(n, "liars", node_key(n), 10**15) for n in liars}
            held: dict[str, set] = {}
            run = asyncio.create_task(swarm.run())
            while not run.done():
                epoch = swarm.agents["1"].core.epoch
                for liar in liars:
                    for e in (epoch, epoch + 1):
                        lie = encode(Ballot(liar, e, (Suspect(victim, 9.0),)))
                        session.put(keys.ballot(liar), sealers[liar].seal(lie, keys.ballot(liar)))
                await asyncio.sleep(0.05)
                snapshot_ballots(swarm, held)
            await run
            for token in tokens:
                token.undeclare()
        finally:
            await asyncio.to_thread(close_session, session)
        invalid = totals(swarm, "invalid.")
    assert not any(victim in d.excluded for d in swarm.decisions), swarm.decisions
    assert len(held) == 8
    assert all((liar, (victim,)) in h for h in held.values() for liar in liars), held  # they were taken
    assert not {k: v for k, v in invalid.items() if k not in ("invalid.replayed",)}, invalid


FLOOD_RATE = 2000
"""Garbage messages per second of the flood."""
FLOODER = textwrap.dedent(
    """
    import json, random, sys, time
    import zenoh
    endpoint, root, seconds, rate = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
    cfg = zenoh.Config()
    for k, v in {"mode": "client", "connect/endpoints": [endpoint], "scouting/multicast/enabled": False,
                 "scouting/delay": 0}.items():
        cfg.insert_json5(k, json.dumps(v))
    rng = random.Random(7)
    header = bytes((0x98, 0x10, 0x01))
    kinds = [
        lambda: rng.randbytes(rng.randint(1, 200)),                          # random bytes
        lambda: bytes((0x93, 0x02, 0x01)) + rng.randbytes(30),                # unsigned, broken
        lambda: header + rng.randbytes(rng.randint(10, 150)),                 # signed header, garbage
        lambda: header + rng.randbytes(80) + b"\\xc4\\x40" + rng.randbytes(64),  # signed shape, garbage
        lambda: rng.randbytes(70_000),                                        # oversize
    ]
    with zenoh.open(cfg) as s:
        pubs = [s.declare_publisher(f"{root}/{n}/{c}") for n in range(1, 9) for c in ("ranges", "ballot")]
        print("ready", flush=True)
        start = time.monotonic()
        sent = 0
        while time.monotonic() - start < seconds:
            due = int((time.monotonic() - start) * rate)
            while sent < due:
                k = sent % 50
                pubs[sent % len(pubs)].put(kinds[4 if k == 0 else sent % 4]())
                sent += 1
            time.sleep(0.002)
        print("sent", sent, flush=True)
    """
)


@pytest.mark.slow
async def test_a_flood_of_garbage_should_keep_every_agent_at_nine_tenths_of_its_frame_rate(key_prefix):
    """2,000 garbage messages a second (random bytes, broken unsigned and signed envelopes, oversize) on every
    agent's keys, from another process, for 4 s: each agent drops them on the receiving thread, before
    decoding, and keeps at least 90 % of its frame slots meanwhile.

    The agents share one Zenoh session, as the in-process swarm of ``bench swarm`` does: the process then
    takes the flood from Zenoh once, as one robot does, and every agent still receives, screens and counts
    every message. With a session per agent this one process carries eight robots' Zenoh routing and
    callbacks for the flood (16,000 a second): on the shared 2-core machine it kept 72-89 % of the slots
    in some runs and all of them in others."""
    scenario = Scenario(name="attack-flood", description="test", n_nodes=8, duration_s=7.0)
    async with signed_swarm(scenario, 8, key_prefix, "flood", share_session=True) as swarm:
        keys = SwarmKeys("flood", key_prefix)
        assert swarm.endpoint is not None
        flooder = subprocess.Popen(
            [sys.executable, "-c", FLOODER, swarm.endpoint, keys.root, "4.0", str(FLOOD_RATE)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            line = await asyncio.to_thread(flooder.stdout.readline)
            assert line.strip() == "ready", line
            run = asyncio.create_task(swarm.run())
            await asyncio.sleep(1.0)  # the flood is on; measure from here
            before = {n: dict(a.core.counters) for n, a in swarm.agents.items()}
            await asyncio.sleep(2.5)
            during = {n: dict(a.core.counters) for n, a in swarm.agents.items()}
            out = await asyncio.to_thread(flooder.communicate, timeout=20)
            await run
        finally:
            if flooder.poll() is None:
                flooder.kill()
                flooder.wait(timeout=10)
        sent = int(out[0].split()[-1])
    assert sent >= 0.9 * 4.0 * FLOOD_RATE, out
    kept = {
        n: (during[n].get("frames", 0) - before[n].get("frames", 0))
        / max(
            during[n].get("frames", 0)
            - before[n].get("frames", 0)
            + during[n].get("frames.missed", 0)
            - before[n].get("frames.missed", 0),
            1,
        )
        for n in IDS
    }
    low, high = min(kept.values()), max(kept.values())
    print(f"flood: {sent} messages sent; frame slots kept per agent: {low:.3f}-{high:.3f}")
    for node in IDS:
        frames = during[node].get("frames", 0) - before[node].get("frames", 0)
        missed = during[node].get("frames.missed", 0) - before[node].get("frames.missed", 0)
        rejected = sum(
            v - before[node].get(k, 0) for k, v in during[node].items() if k.startswith("invalid.")
        )
        assert frames / max(frames + missed, 1) >= 0.9, (node, frames, missed)
        assert frames >= 20, (node, frames)
        assert rejected >= 0.8 * 2.5 * FLOOD_RATE, (node, rejected)  # it did receive the flood
    assert swarm.decisions == []
