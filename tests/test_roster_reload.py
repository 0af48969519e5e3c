"""A signed ``uwb-swarm agent`` process: it says how it runs at start-up and takes a new roster on SIGHUP."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from agent.query import query_states
from agent.roster import roster_toml, write_key_pair
from agent.zenoh_config import ZenohOptions, bound_locators, build_config, close_session, open_session
from protocol.codec import encode
from protocol.keys import SwarmKeys
from protocol.messages import Ballot
from protocol.signing import Sealer, SigningKey

pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)

ROOT = Path(__file__).resolve().parents[1]


def node_key(node: str) -> SigningKey:
    return SigningKey.from_seed(hashlib.sha256(f"reload/{node}".encode()).digest())


@pytest.mark.slow
def test_an_agent_should_take_a_new_roster_on_sighup_and_then_accept_its_new_member(tmp_path, key_prefix):
    roster = tmp_path / "roster.toml"
    roster.write_text(roster_toml({"1": ([node_key("1").public_text], None)}, swarm="reload"))
    key, _ = write_key_pair(tmp_path, "1", node_key("1"))
    keys = SwarmKeys("reload", key_prefix)
    session = open_session(build_config(ZenohOptions(adminspace=True)))
    lines: list[str] = []
    proc = None
    try:
        endpoint = next(loc for loc in bound_locators(session) if loc.startswith("tcp/"))
        proc = subprocess.Popen(
            [
                sys.executable, "-m", "agent.cli", "agent", "--id", "1", "--swarm", "reload",
                "--prefix", key_prefix, "--connect", endpoint, "--key", str(key), "--roster", str(roster),
            ],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
        reader.start()
        sealer = Sealer("9", "reload", node_key("9"), 10**15)

        def counters() -> dict[str, int]:
            found = query_states(session, keys, "1", timeout_s=1.0).states
            return dict(found[0].counters) if found else {}

        def publish_until(predicate, timeout_s: float, what: str) -> dict[str, int]:
            deadline = time.monotonic() + timeout_s
            while True:
                for _ in range(5):
                    ballot = encode(Ballot("9", 1, ()))
                    session.put(keys.ballot("9"), sealer.seal(ballot, keys.ballot("9")))
                    time.sleep(0.02)
                found = counters()
                if predicate(found):
                    return found
                assert time.monotonic() < deadline, f"timed out waiting for {what}: {found} {lines[-3:]}"

        before = publish_until(lambda c: c.get("invalid.unknown_signer", 0) >= 5, 40.0, "9 to be refused")
        assert before.get("rx.verified", 0) == 0
        stamp = roster.stat()
        roster.write_text(
            roster_toml({n: ([node_key(n).public_text], None) for n in ("1", "9")}, swarm="reload")
        )
        os.utime(roster, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))  # unchanged to the watcher: SIGHUP it
        time.sleep(1.5)
        assert counters().get("roster.reloaded", 0) == 0
        proc.send_signal(signal.SIGHUP)
        after = publish_until(lambda c: c.get("rx.verified", 0) >= 5, 10.0, "9 to be accepted")
        assert after["roster.reloaded"] >= 1
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=15)
        reader.join(timeout=5)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        close_session(session)
    out = "".join(lines)
    assert proc.returncode == 0, out
    assert "signed swarm: roster" in out and "1 members" in out, out
    assert "roster reloaded: 2 members" in out, out
