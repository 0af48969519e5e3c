"""One agent per process: `uwb-swarm agent` subprocesses on loopback, queried over Zenoh by the test."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from agent.query import query_states
from agent.zenoh_config import ZenohOptions, bound_locators, build_config, close_session, open_session
from protocol.keys import SwarmKeys

# These tests run agents in real time; on a loaded machine one run may miss a frame deadline.
pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)

ROOT = Path(__file__).resolve().parents[1]
AGENTS = ("1", "2", "3", "4")


def start_agent(node: str, endpoint: str, prefix: str) -> subprocess.Popen:
    command = [
        sys.executable,
        "-m",
        "agent.cli",
        "agent",
        "--id",
        node,
        "--swarm",
        "procs",
        "--prefix",
        prefix,
        "--connect",
        endpoint,
        "--source",
        "sim",
        "--scenario",
        "nominal",
        "--seed",
        "7",
    ]
    return subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def poll(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def states(session: zenoh.Session, keys: SwarmKeys) -> dict:
    return {s.node: s for s in query_states(session, keys, timeout_s=1.0).states}


@pytest.mark.slow
def test_agent_processes_should_answer_queries_notice_a_killed_peer_and_stop_cleanly(key_prefix):
    keys = SwarmKeys("procs", key_prefix)
    session = open_session(build_config(ZenohOptions(adminspace=True)))
    procs: dict[str, subprocess.Popen] = {}
    try:
        endpoint = next(loc for loc in bound_locators(session) if loc.startswith("tcp/"))
        procs = {node: start_agent(node, endpoint, key_prefix) for node in AGENTS}

        def all_up():
            found = states(session, keys)
            ok = set(found) == set(AGENTS) and all(
                set(AGENTS) <= set(s.members) and s.counters.get("frames", 0) > 5 for s in found.values()
            )
            return found if ok else None

        first = poll(all_up, 40.0, "four agents that see each other and run frames")
        for s in first.values():
            assert len(s.positions) >= 4  # the four agents and the robots they range with
            assert s.excluded == ()

        reply = subprocess.run(
            [
                sys.executable,
                "-m",
                "agent.cli",
                "query",
                "--swarm",
                "procs",
                "--prefix",
                key_prefix,
                "--connect",
                endpoint,
                "--json",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
        assert reply.returncode == 0, reply.stderr
        assert sorted(obj["node"] for obj in json.loads(reply.stdout)) == list(AGENTS)

        procs["4"].kill()
        procs["4"].wait(timeout=10)

        def noticed():
            found = states(session, keys)
            ok = set(found) == {"1", "2", "3"} and all("4" not in s.members for s in found.values())
            return found if ok else None

        before = poll(noticed, 10.0, "the others to see agent 4 leave")
        time.sleep(0.6)
        after = states(session, keys)
        for node in ("1", "2", "3"):
            assert after[node].counters["frames"] > before[node].counters["frames"]
            assert after[node].counters.get("members.left", 0) >= 1

        for node in ("1", "2", "3"):
            procs[node].send_signal(signal.SIGTERM)
        for node in ("1", "2", "3"):
            out, _ = procs[node].communicate(timeout=15)
            assert procs[node].returncode == 0, out
            assert f"agent {node} stopped" in out
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
            if proc.stdout is not None:
                proc.stdout.close()
        close_session(session)
