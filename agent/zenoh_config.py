"""The one place that turns command-line flags into a :class:`zenoh.Config` and opens sessions.

Defaults suit tests and a single host: peer mode, multicast scouting off (a test must never scout the LAN),
gossip on (peers that know only one seed still find each other), ``scouting/delay`` 0 (otherwise some
opens stall for half a second) and listening on ``tcp/127.0.0.1:0`` (an ephemeral loopback port; the
port actually bound can be read back with :func:`bound_locators`). On real robots turn multicast scouting
on (``--multicast``) or give the seeds with ``--connect``, and listen on a reachable interface.

With a configuration file (``--zenoh-config``) the file is the configuration: these defaults are not
applied, and only the options actually given (a flag on the command line, a field that is not None) are
set on top of it. What the file leaves out gets Zenoh's own default (note: Zenoh's default turns multicast
scouting on).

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

from agent.errors import AgentError

DEFAULT_LISTEN = "tcp/127.0.0.1:0"
"""Endpoint a peer listens on unless told otherwise: an ephemeral port on loopback."""


class ZenohConfigError(AgentError, ValueError):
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

    mode: Mode | None = None
    """Session mode; None: peer, or what the configuration file says."""
    connect: tuple[str, ...] | None = None
    """Endpoints to connect to (seeds), e.g. ``tcp/127.0.0.1:7447``; None: none, or the file's."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on; None means :data:`DEFAULT_LISTEN` for peers and routers, nothing for
    clients, or the file's endpoints."""
    multicast_scouting: bool | None = None
    """Discover peers by UDP multicast on the LAN; None: off, or what the file says."""
    gossip: bool | None = None
    """Learn about other peers from the peers already connected; None: on, or what the file says."""
    adminspace: bool = False
    """Answer admin-space queries (``@/<zid>/...``), needed to read back the bound port."""
    lease_ms: int | None = None
    """Transport lease in milliseconds (how soon a frozen peer is declared gone); None keeps Zenoh's
    default of 10 s."""
    config_file: Path | None = None
    """A Zenoh JSON5 configuration file to start from: the defaults above are then not applied, only the
    options that are not None override what the file says."""

    def __post_init__(self) -> None:
        if self.mode is not None and not isinstance(self.mode, Mode):
            raise ZenohConfigError(f"mode must be a Mode or None, got {self.mode!r}")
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
        """The endpoints listened on without a configuration file."""
        if self.listen is not None:
            return self.listen
        return () if self.mode is Mode.CLIENT else (DEFAULT_LISTEN,)

    def given(self) -> dict[str, object]:
        """The Zenoh keys and values these options set on top of a configuration file: only those given."""
        values: dict[str, object] = {}
        if self.mode is not None:
            values["mode"] = self.mode.value
        if self.multicast_scouting is not None:
            values["scouting/multicast/enabled"] = self.multicast_scouting
        if self.gossip is not None:
            values["scouting/gossip/enabled"] = self.gossip
        if self.connect is not None:
            values["connect/endpoints"] = list(self.connect)
        if self.listen is not None:
            values["listen/endpoints"] = list(self.listen)
        return values

    def defaults(self) -> dict[str, object]:
        """The Zenoh keys and values set without a configuration file: the defaults and the options given."""
        return {
            "mode": (self.mode or Mode.PEER).value,
            "scouting/multicast/enabled": bool(self.multicast_scouting),
            "scouting/gossip/enabled": self.gossip is not False,
            "scouting/delay": 0,
            "connect/endpoints": list(self.connect or ()),
            "listen/endpoints": list(self.listen_endpoints),
        }


def build_config(options: ZenohOptions | None = None) -> zenoh.Config:
    """A :class:`zenoh.Config` for ``options`` (defaults when None).

    Without a configuration file: the project's defaults (see the module docstring) with the options given.
    With one: the file, with only the options given set on top (:meth:`ZenohOptions.given`).

    Raises:
        ZenohConfigError: the file cannot be read or Zenoh rejects a value.
    """
    options = options if options is not None else ZenohOptions()
    if options.config_file is not None:
        try:
            config = zenoh.Config.from_file(str(options.config_file))
        except Exception as exc:  # zenoh raises its own ZError for unreadable or invalid files
            raise ZenohConfigError(f"cannot read Zenoh config {options.config_file}: {exc}") from exc
        values = options.given()
    else:
        config = zenoh.Config()
        values = options.defaults()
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
        "--mode", choices=[m.value for m in Mode], default=None, help="session mode (default peer)"
    )
    group.add_argument(
        "--connect",
        action="append",
        default=None,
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
        default=None,
        help="discover peers by UDP multicast scouting on the LAN (off by default)",
    )
    group.add_argument(
        "--no-gossip",
        dest="gossip",
        action="store_false",
        default=None,
        help="do not learn peers from connected peers",
    )
    group.add_argument(
        "--zenoh-config",
        dest="zenoh_config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 configuration file (TLS, access control, ...): it is the configuration, and only "
        "the flags above that are given override it; the defaults named above then do not apply",
    )


def options_from_args(args: argparse.Namespace, *, listen: Sequence[str] | None = None) -> ZenohOptions:
    """The :class:`ZenohOptions` that :func:`add_zenoh_options` flags describe: a flag not given is None."""
    chosen = getattr(args, "listen", None)
    return ZenohOptions(
        mode=Mode(args.mode) if args.mode is not None else None,
        connect=tuple(args.connect) if args.connect is not None else None,
        listen=tuple(chosen) if chosen is not None else (tuple(listen) if listen is not None else None),
        multicast_scouting=args.multicast,
        gossip=args.gossip,
        config_file=Path(args.zenoh_config) if args.zenoh_config else None,
    )
