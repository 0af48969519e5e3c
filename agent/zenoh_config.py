"""The one place that turns command-line flags into a :class:`zenoh.Config` and opens sessions.

Defaults suit tests and a single host: peer mode, multicast scouting off (a test must never scout the LAN),
gossip on (peers that know only one seed still find each other), ``scouting/delay`` 0 (otherwise some
opens stall for half a second) and listening on ``tcp/127.0.0.1:0`` (an ephemeral loopback port; the
port actually bound can be read back with :func:`bound_locators`). On real robots turn multicast scouting
on (``--multicast``) or give the seeds with ``--connect``, and listen on a reachable interface.

Every session the project opens goes through :func:`open_session` and :func:`close_session`, which keep a
registry of open sessions: a session left open with callback entities makes the interpreter hang at exit,
and the test suite fails any test that leaves one behind (:func:`open_sessions`).
"""

from __future__ import annotations

import argparse
import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum, unique
from pathlib import Path

import zenoh

DEFAULT_LISTEN = "tcp/127.0.0.1:0"
"""Endpoint a peer listens on unless told otherwise: an ephemeral port on loopback."""


class ZenohConfigError(ValueError):
    """The Zenoh options cannot be turned into a configuration (bad endpoint, bad file, bad value)."""


@unique
class Mode(Enum):
    """Zenoh session mode."""

    PEER = "peer"
    """Talks directly to other peers (and routes for clients connected to it)."""
    CLIENT = "client"
    """Talks only through the peer or router it connects to; never listens."""
    ROUTER = "router"
    """An in-process router: other sessions connect to it."""


@dataclass(frozen=True)
class ZenohOptions:
    """How to open a Zenoh session."""

    mode: Mode = Mode.PEER
    """Session mode."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (seeds), e.g. ``tcp/127.0.0.1:7447``."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on; None means :data:`DEFAULT_LISTEN` for peers and routers, nothing for
    clients."""
    multicast_scouting: bool = False
    """Discover peers by UDP multicast on the LAN (off by default)."""
    gossip: bool = True
    """Learn about other peers from the peers already connected."""
    adminspace: bool = False
    """Answer admin-space queries (``@/<zid>/...``), needed to read back the bound port."""
    lease_ms: int | None = None
    """Transport lease in milliseconds (how soon a frozen peer is declared gone); None keeps Zenoh's
    default of 10 s."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file to start from; the other options are applied on top of it."""

    def __post_init__(self) -> None:
        if not isinstance(self.mode, Mode):
            raise ZenohConfigError(f"mode must be a Mode, got {self.mode!r}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str):
                raise ZenohConfigError(f"{name} must be a sequence of endpoints, got the string {value!r}")
            value = tuple(value)
            bad = [e for e in value if not isinstance(e, str) or "/" not in e]
            if bad:
                raise ZenohConfigError(f"{name}: endpoints look like 'tcp/127.0.0.1:7447', got {bad!r}")
            object.__setattr__(self, name, value)
        if self.lease_ms is not None and not (isinstance(self.lease_ms, int) and self.lease_ms > 0):
            raise ZenohConfigError(f"lease_ms must be a positive integer, got {self.lease_ms!r}")

    @property
    def listen_endpoints(self) -> tuple[str, ...]:
        """The endpoints actually listened on."""
        if self.listen is not None:
            return self.listen
        return () if self.mode is Mode.CLIENT else (DEFAULT_LISTEN,)


def build_config(options: ZenohOptions | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``options`` (defaults when None).

    Raises:
        ZenohConfigError: the file cannot be read or Zenoh rejects a value.
    """
    options = options if options is not None else ZenohOptions()
    if options.config_file is not None:
        try:
            config = zenoh.Config.from_file(str(options.config_file))
        except Exception as exc:  # zenoh raises its own ZError for unreadable or invalid files
            raise ZenohConfigError(f"cannot read Zenoh config {options.config_file}: {exc}") from exc
    else:
        config = zenoh.Config()
    values: dict[str, object] = {
        "mode": options.mode.value,
        "scouting/multicast/enabled": options.multicast_scouting,
        "scouting/gossip/enabled": options.gossip,
        "scouting/delay": 0,
        "connect/endpoints": list(options.connect),
        "listen/endpoints": list(options.listen_endpoints),
    }
    if options.adminspace:
        values["adminspace/enabled"] = True
    if options.lease_ms is not None:
        values["transport/link/tx/lease"] = options.lease_ms
    for key, value in values.items():
        try:
            config.insert_json5(key, json.dumps(value))
        except Exception as exc:
            raise ZenohConfigError(f"Zenoh rejected {key} = {value!r}: {exc}") from exc
    return config


# ------------------------------------------------------------------------------------------ sessions

_lock = threading.Lock()
_open: dict[int, zenoh.Session] = {}


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a session and register it (blocking: call it with :func:`asyncio.to_thread` from a loop)."""
    session = zenoh.open(config)
    with _lock:
        _open[id(session)] = session
    return session


def close_session(session: zenoh.Session) -> None:
    """Close a session (idempotent) and drop it from the registry. Blocking: up to about a second."""
    try:
        if not session.is_closed():
            session.close()
    finally:
        with _lock:
            _open.pop(id(session), None)


def open_sessions() -> list[zenoh.Session]:
    """Sessions opened by :func:`open_session` and not closed since."""
    with _lock:
        sessions = list(_open.values())
    return [s for s in sessions if not s.is_closed()]


def bound_locators(session: zenoh.Session, timeout: float = 2.0) -> list[str]:
    """The locators a session listens on, read from its admin space (needs ``adminspace=True``).

    Useful after listening on port 0. Blocking.
    """
    zid = str(session.zid())
    for reply in session.get(f"@/{zid}/*", timeout=timeout):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_string())
        except ValueError:
            continue
        if isinstance(info, dict) and isinstance(info.get("locators"), list):
            return [str(x) for x in info["locators"]]
    return []


# ------------------------------------------------------------------------------------------ CLI flags


def add_zenoh_options(parser: argparse.ArgumentParser, *, with_listen: bool = True) -> None:
    """The shared Zenoh flags: ``--mode --connect --listen --multicast --no-gossip --zenoh-config``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--mode", choices=[m.value for m in Mode], default=Mode.PEER.value, help="session mode (default peer)"
    )
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="EP",
        help="endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)",
    )
    if with_listen:
        group.add_argument(
            "--listen",
            action="append",
            default=None,
            metavar="EP",
            help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN}, none in client mode)",
        )
    group.add_argument(
        "--multicast",
        action="store_true",
        help="discover peers by UDP multicast scouting on the LAN (off by default)",
    )
    group.add_argument("--no-gossip", action="store_true", help="do not learn peers from connected peers")
    group.add_argument(
        "--zenoh-config",
        dest="zenoh_config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 configuration file to start from; the flags above are applied on top",
    )


def options_from_args(args: argparse.Namespace, *, listen: Sequence[str] | None = None) -> ZenohOptions:
    """The :class:`ZenohOptions` that :func:`add_zenoh_options` flags describe."""
    chosen = getattr(args, "listen", None)
    return ZenohOptions(
        mode=Mode(args.mode),
        connect=tuple(args.connect),
        listen=tuple(chosen) if chosen is not None else (tuple(listen) if listen is not None else None),
        multicast_scouting=bool(args.multicast),
        gossip=not args.no_gossip,
        config_file=Path(args.zenoh_config) if args.zenoh_config else None,
    )
