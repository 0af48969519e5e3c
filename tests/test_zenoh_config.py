"""``--zenoh-config``: the file is the configuration; a flag overrides it only when given."""

from __future__ import annotations

import argparse
import json
import threading
from pathlib import Path

import zenoh

from agent.zenoh_config import (
    DEFAULT_LISTEN,
    Mode,
    ZenohOptions,
    add_zenoh_options,
    build_config,
    close_session,
    open_session,
    options_from_args,
)

KEYS = (
    "mode",
    "connect/endpoints",
    "listen/endpoints",
    "scouting/multicast/enabled",
    "scouting/gossip/enabled",
)


def read_back(config: zenoh.Config) -> dict[str, object]:
    return {key: json.loads(config.get_json(key)) for key in KEYS}


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_zenoh_options(parser)
    return parser.parse_args(argv)


def write_config(path: Path) -> Path:
    path.write_text(
        """{
  // a client of one router, multicast scouting on, no gossip
  mode: "client",
  connect: { endpoints: ["tcp/127.0.0.1:17447"] },
  listen: { endpoints: ["tcp/127.0.0.1:17448"] },
  scouting: { multicast: { enabled: true }, gossip: { enabled: false } },
}
"""
    )
    return path


def test_a_config_file_should_keep_its_mode_endpoints_and_scouting_when_no_flag_is_given(tmp_path):
    path = write_config(tmp_path / "zenoh.json5")
    config = build_config(options_from_args(parse(["--zenoh-config", str(path)])))
    assert read_back(config) == {
        "mode": "client",
        "connect/endpoints": ["tcp/127.0.0.1:17447"],
        "listen/endpoints": ["tcp/127.0.0.1:17448"],
        "scouting/multicast/enabled": True,
        "scouting/gossip/enabled": False,
    }


def test_flags_that_are_given_should_override_the_file_and_only_those(tmp_path):
    path = write_config(tmp_path / "zenoh.json5")
    args = parse(["--zenoh-config", str(path), "--mode", "peer", "--connect", "tcp/127.0.0.1:9000"])
    assert read_back(build_config(options_from_args(args))) == {
        "mode": "peer",
        "connect/endpoints": ["tcp/127.0.0.1:9000"],
        "listen/endpoints": ["tcp/127.0.0.1:17448"],
        "scouting/multicast/enabled": True,
        "scouting/gossip/enabled": False,
    }
    args = parse(["--zenoh-config", str(path), "--no-gossip", "--listen", "tcp/127.0.0.1:9001"])
    assert read_back(build_config(options_from_args(args)))["listen/endpoints"] == ["tcp/127.0.0.1:9001"]
    assert read_back(build_config(options_from_args(args)))["mode"] == "client"


def test_without_a_file_the_defaults_should_stay_as_they_were():
    assert read_back(build_config(options_from_args(parse([])))) == {
        "mode": "peer",
        "connect/endpoints": [],
        "listen/endpoints": [DEFAULT_LISTEN],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
    }
    client = read_back(build_config(ZenohOptions(mode=Mode.CLIENT, connect=("tcp/127.0.0.1:1",))))
    assert client["listen/endpoints"] == [] and client["connect/endpoints"] == ["tcp/127.0.0.1:1"]


def test_sessions_should_listen_and_connect_where_their_files_say(tmp_path, key_prefix):
    """A listener and a client configured by files alone (unix socket endpoints, multicast off): the
    client's put reaches the listener's subscriber, so the file's mode and endpoints took effect."""
    sock = tmp_path / "router.sock"
    listener_file = tmp_path / "listener.json5"
    listener_file.write_text(
        json.dumps(
            {
                "mode": "peer",
                "listen": {"endpoints": [f"unixsock-stream/{sock}"]},
                "scouting": {"multicast": {"enabled": False}, "delay": 0},
            }
        )
    )
    client_file = tmp_path / "client.json5"
    client_file.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [f"unixsock-stream/{sock}"]},
                "scouting": {"multicast": {"enabled": False}, "delay": 0},
            }
        )
    )
    got = threading.Event()
    listener = open_session(build_config(ZenohOptions(config_file=listener_file)))
    client = None
    try:
        sub = listener.declare_subscriber(f"{key_prefix}/x", lambda sample: got.set())
        client = open_session(build_config(ZenohOptions(config_file=client_file)))
        assert sock.exists()
        for _ in range(50):
            client.put(f"{key_prefix}/x", b"hello")
            if got.wait(0.1):
                break
        assert got.is_set()
        sub.undeclare()
    finally:
        if client is not None:
            close_session(client)
        close_session(listener)
