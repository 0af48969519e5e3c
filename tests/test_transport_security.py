"""Transport security on loopback: mutual TLS with a CA and per-robot certificates made here, and Zenoh
access control at a router letting each certificate's common name publish only under its own node's keys.

Agents are configured by ``--zenoh-config``-style files alone (client mode, a ``tls/`` endpoint, their
certificate): the router's ACL drops what a robot publishes under another robot's keys before any agent
sees it, and a client without a certificate cannot connect.
"""

from __future__ import annotations

import asyncio
import datetime
import ipaddress
import json
import socket
import threading
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent.node import Agent
from agent.sources import WallClock
from agent.zenoh_config import ZenohOptions, build_config, close_session, open_session
from protocol.codec import decode, encode
from protocol.keys import SwarmKeys
from protocol.messages import Ballot, Suspect
from sim_harness.scenarios import Scenario
from sim_harness.sim_source import SimulatedSource

pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)

AGENTS = ("1", "2", "3")
FORGED_SCORE = 123.0
"""The score in the ballots robot 3's certificate forges under robot 1's key (no agent ever sends it)."""
SWARM = "tls"


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(key: ec.EllipticCurvePrivateKey, path: Path) -> None:
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )


def make_pki(out: Path, names: tuple[str, ...]) -> None:
    """A CA (``ca.pem``) and, for every name, a certificate with that common name signed by it
    (``<name>.pem``, ``<name>.key``), valid for loopback as server and as client."""
    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(minutes=5), now + datetime.timedelta(hours=1))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name("uwb-swarm test CA"))
        .issuer_name(_name("uwb-swarm test CA"))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    for common_name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(_name(common_name))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(valid[0])
            .not_valid_after(valid[1])
            .add_extension(
                x509.SubjectAlternativeName(
                    [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
                ),
                critical=False,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        (out / f"{common_name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(key, out / f"{common_name}.key")


PUBLISH = ["put", "delete", "declare_queryable", "liveliness_token"]
LISTEN = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
EVERYTHING = [*PUBLISH, *LISTEN, "reply"]


def router_acl(keys: SwarmKeys, robots: tuple[str, ...]) -> dict:
    """Default deny; each robot (certificate common name) may publish, declare its queryable and its
    liveliness token only under ``<prefix>/<swarm>/<its id>/**``, and subscribe to and query the swarm."""
    root = keys.root
    listened = [keys.everything(), keys.all_ranges(), keys.all_ballots(), keys.all_alive(), keys.all_states()]
    rules = [
        {
            "id": "listen",
            "messages": LISTEN,
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": listened,
        },
        {
            "id": "deliver",
            "messages": EVERYTHING,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{root}/**"],
        },
        {
            "id": "replies",
            "messages": ["reply"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [f"{root}/**"],
        },
    ]
    subjects, policies = [], []
    for robot in robots:
        rules.append(
            {
                "id": f"own-{robot}",
                "messages": PUBLISH,
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{root}/{robot}/**"],
            }
        )
        subjects.append({"id": f"robot-{robot}", "cert_common_names": [robot]})
        policies.append(
            {"rules": ["listen", "deliver", "replies", f"own-{robot}"], "subjects": [f"robot-{robot}"]}
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_json(path: Path, value: dict) -> Path:
    path.write_text(json.dumps(value, indent=2))
    return path


def client_file(pki: Path, endpoint: str, common_name: str | None, path: Path) -> Path:
    tls: dict = {"root_ca_certificate": str(pki / "ca.pem")}
    if common_name is not None:
        tls.update(
            enable_mtls=True,
            connect_certificate=str(pki / f"{common_name}.pem"),
            connect_private_key=str(pki / f"{common_name}.key"),
        )
    return write_json(
        path,
        {
            "mode": "client",
            "connect": {"endpoints": [endpoint], "exit_on_failure": True},
            "scouting": {"multicast": {"enabled": False}, "delay": 0},
            "transport": {"link": {"tls": tls}},
        },
    )


@pytest.mark.slow
async def test_mtls_and_router_acl_should_let_each_robot_publish_only_under_its_own_keys(
    tmp_path, key_prefix
):
    pki = tmp_path / "pki"
    pki.mkdir()
    make_pki(pki, ("router", *AGENTS, "observer"))
    keys = SwarmKeys(SWARM, key_prefix)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_file = write_json(
        tmp_path / "router.json5",
        {
            "mode": "router",
            "listen": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}, "delay": 0},
            "transport": {
                "link": {
                    "tls": {
                        "root_ca_certificate": str(pki / "ca.pem"),
                        "listen_certificate": str(pki / "router.pem"),
                        "listen_private_key": str(pki / "router.key"),
                        "enable_mtls": True,
                    }
                }
            },
            "access_control": router_acl(keys, (*AGENTS, "observer")),
        },
    )
    router = await asyncio.to_thread(open_session, build_config(ZenohOptions(config_file=router_file)))
    sessions: list[zenoh.Session] = []
    agents: list[Agent] = []
    try:
        clock = WallClock()
        scenario = Scenario(name="tls", description="test", n_nodes=5, duration_s=60.0)
        for node in AGENTS:
            options = ZenohOptions(
                config_file=client_file(pki, endpoint, node, tmp_path / f"agent-{node}.json5")
            )
            source = SimulatedSource.standalone(scenario, 3, node, clock)
            agents.append(
                Agent(node, SWARM, source=source, zenoh_config=options, keys_prefix=key_prefix, clock=clock)
            )
        await asyncio.gather(*(a.start() for a in agents))
        # an observer robot, and robot 3's certificate in a second (rogue) client
        seen: list[str] = []
        lock = threading.Lock()

        def on_ballot(sample: zenoh.Sample) -> None:
            with lock:
                seen.append((str(sample.key_expr), sample.payload.to_bytes()))

        observer = await asyncio.to_thread(
            open_session,
            build_config(
                ZenohOptions(config_file=client_file(pki, endpoint, "observer", tmp_path / "o.json5"))
            ),
        )
        sessions.append(observer)
        subscriber = observer.declare_subscriber(keys.all_ballots(), on_ballot)
        rogue = await asyncio.to_thread(
            open_session,
            build_config(ZenohOptions(config_file=client_file(pki, endpoint, "3", tmp_path / "r.json5"))),
        )
        sessions.append(rogue)
        fake = rogue.liveliness().declare_token(keys.alive("9"))  # a made-up node, under keys not its own
        # a client without a certificate is refused by mutual TLS
        with pytest.raises(zenoh.ZError):
            bare = await asyncio.to_thread(
                open_session,
                build_config(
                    ZenohOptions(config_file=client_file(pki, endpoint, None, tmp_path / "bare.json5"))
                ),
            )
            sessions.append(bare)

        loop = asyncio.get_running_loop()
        deadline = loop.time() + 15.0
        while not all(
            set(AGENTS) <= a.core.members and a.core.counters.get("rx.ranges", 0) >= 20 for a in agents
        ):
            assert loop.time() < deadline, {a.node: a.core.counters for a in agents}
            await asyncio.sleep(0.1)
        for k in range(20):
            epoch = agents[0].core.epoch + 1
            rogue.put(keys.ballot("3"), encode(Ballot("3", epoch, ())))
            forged = encode(Ballot("1", epoch, (Suspect("2", FORGED_SCORE),)))
            rogue.put(keys.ballot("1"), forged)  # under robot 1's key
            await asyncio.sleep(0.02 if k else 0.2)
        await asyncio.sleep(0.5)
        subscriber.undeclare()
        with lock:
            got = list(seen)
        ballots = {a.node: a.core.tally.ballots(a.core.tally.open_epoch) for a in agents}
        members = {a.node: a.core.members for a in agents}
        fake.undeclare()
    finally:
        for agent in agents:
            await agent.close()
        for session in sessions:
            await asyncio.to_thread(close_session, session)
        await asyncio.to_thread(close_session, router)
    # the agents heard each other through the router over mutual TLS
    assert all(set(AGENTS) <= m for m in members.values()), members
    assert not any("9" in m for m in members.values()), members  # the router dropped the forged token
    # what robot 3's certificate publishes under its own keys goes through, under robot 1's keys never
    on = [key for key, _ in got]
    assert on.count(keys.ballot("3")) >= 20 and {keys.ballot(n) for n in AGENTS} <= set(on), sorted(set(on))
    from_1 = [decode(payload, Ballot) for key, payload in got if key == keys.ballot("1")]
    assert from_1 and not any(s.score == FORGED_SCORE for b in from_1 for s in b.suspects)
    assert not any("2" in names for held in ballots.values() for names in held.values()), ballots
