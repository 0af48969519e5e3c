"""Roster and key files of a signed swarm, and their reload while an agent runs.

Key files
=========

``uwb-swarm keygen --id 3 --out DIR`` writes ``DIR/node-3.key``, the node's Ed25519 private key (PKCS#8
PEM, unencrypted, mode 0600: keep it on the robot) and ``DIR/node-3.pub``, its public key in text form
(``ed25519:<base64 of the 32 raw bytes>``), and prints the roster entry to add.

Roster file (TOML)
==================

::

    swarm = "lab"                      # optional: agents of another swarm refuse this roster

    [nodes.1]
    keys = ["ed25519:Rj9k...="]        # one or more public keys (two while a key is rotated)
    roles = ["ranger", "voter"]        # optional, default both: publishes ranges, casts ballots

    [nodes.2]
    keys = ["ed25519:8fQ2...=", "ed25519:c1Xb...="]

    [nodes."anchor.1"]                 # ids with a dot are quoted
    keys = ["ed25519:..."]
    roles = ["ranger"]                 # ranges only: its ballots are refused, it is no voter

Unknown keys in the file are an error (a typo must not silently drop a setting).

Reload and rotation
===================

:class:`SecurityFiles` re-reads the roster and the agent's key file when their modification time
changes (the agent checks every second) or when told to (``SIGHUP`` to ``uwb-swarm agent``). A file that
cannot be read or parsed keeps the previous roster or key in force, and the error is reported. To rotate a
node's key: generate a new key, add its public key to the node's roster entry and let every agent reload
the roster; replace the node's key file (its agent signs with the new key from its next reload); then
remove the old public key from the roster.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from agent.errors import AgentError
from protocol.signing import Role, Roster, RosterEntry, SigningKey, parse_public_key

log = logging.getLogger(__name__)

_ROLES = {r.value: r for r in Role}


class SecurityFileError(AgentError, ValueError):
    """A roster or key file cannot be read or is not valid; the message names the file and the problem."""


# ------------------------------------------------------------------------------------------------ keys


def key_paths(out_dir: str | Path, node: str) -> tuple[Path, Path]:
    """Where :func:`write_key_pair` puts ``node``'s private and public key."""
    out = Path(out_dir)
    return out / f"node-{node}.key", out / f"node-{node}.pub"


def write_key_pair(out_dir: str | Path, node: str, key: SigningKey | None = None) -> tuple[Path, Path]:
    """Write a new (or the given) key of ``node`` into ``out_dir``; refuses to overwrite a key.

    Returns:
        The private and public key paths.

    Raises:
        SecurityFileError: a key file of ``node`` exists already, or the files cannot be written.
    """
    key = key if key is not None else SigningKey.generate()
    private_path, public_path = key_paths(out_dir, node)
    if private_path.exists() or public_path.exists():
        raise SecurityFileError(f"{private_path} or {public_path} exists: refusing to overwrite a key")
    pem = key.private.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    try:
        private_path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(pem)
        public_path.write_text(key.public_text + "\n")
    except OSError as exc:
        raise SecurityFileError(f"cannot write the key of node {node} to {out_dir}: {exc}") from exc
    return private_path, public_path


def load_signing_key(path: str | Path) -> SigningKey:
    """The Ed25519 private key in a PEM file.

    Raises:
        SecurityFileError: unreadable, not PEM, or not an Ed25519 key.
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise SecurityFileError(f"cannot read key file {path}: {exc}") from exc
    try:
        private = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityFileError(f"key file {path} is not an unencrypted PEM private key: {exc}") from exc
    if not isinstance(private, Ed25519PrivateKey):
        raise SecurityFileError(f"key file {path} holds a {type(private).__name__}, not an Ed25519 key")
    return SigningKey(private)


# ---------------------------------------------------------------------------------------------- roster


def parse_roster(text: str, where: str = "roster") -> Roster:
    """The roster in TOML ``text`` (see the module docstring); ``where`` names it in errors.

    Raises:
        SecurityFileError: not TOML, or a field is missing, unknown or invalid.
    """
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SecurityFileError(f"{where}: not valid TOML: {exc}") from exc
    unknown = set(doc) - {"swarm", "nodes"}
    if unknown:
        raise SecurityFileError(f"{where}: unknown top-level key(s) {sorted(unknown)} (swarm, nodes)")
    swarm = doc.get("swarm")
    if swarm is not None and not isinstance(swarm, str):
        raise SecurityFileError(f"{where}: swarm must be a string, got {swarm!r}")
    nodes = doc.get("nodes", {})
    if not isinstance(nodes, dict) or not nodes:
        raise SecurityFileError(f"{where}: no [nodes.<id>] table")
    entries = []
    for node, table in nodes.items():
        at = f"{where}: nodes.{node}"
        if not isinstance(table, dict):
            raise SecurityFileError(f"{at}: expected a table with keys = [...]")
        unknown = set(table) - {"keys", "roles"}
        if unknown:
            raise SecurityFileError(f"{at}: unknown key(s) {sorted(unknown)} (keys, roles)")
        keys = table.get("keys")
        if not isinstance(keys, list) or not keys:
            raise SecurityFileError(f"{at}: keys must be a non-empty list of 'ed25519:...' strings")
        roles_v = table.get("roles", [r.value for r in Role])
        if not isinstance(roles_v, list) or not roles_v:
            raise SecurityFileError(f"{at}: roles must be a non-empty list of {sorted(_ROLES)}")
        bad = [r for r in roles_v if r not in _ROLES]
        if bad:
            raise SecurityFileError(f"{at}: unknown role(s) {bad} (known: {sorted(_ROLES)})")
        try:
            raw = tuple(parse_public_key(k) for k in keys)
            entries.append(RosterEntry(node, raw, frozenset(_ROLES[r] for r in roles_v)))
        except ValueError as exc:
            raise SecurityFileError(f"{at}: {exc}") from exc
    return Roster.of(entries, swarm)


def load_roster(path: str | Path) -> Roster:
    """The roster in a TOML file (see :func:`parse_roster`)."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise SecurityFileError(f"cannot read roster {path}: {exc}") from exc
    return parse_roster(text, str(path))


def roster_toml(entries: dict[str, tuple[list[str], list[str] | None]], swarm: str | None = None) -> str:
    """A roster file's text: node -> (public keys in text form, roles or None for both)."""
    lines = [f'swarm = "{swarm}"', ""] if swarm is not None else []
    for node, (keys, roles) in entries.items():
        lines.append(f'[nodes."{node}"]')
        lines.append("keys = [" + ", ".join(f'"{k}"' for k in keys) + "]")
        if roles is not None:
            lines.append("roles = [" + ", ".join(f'"{r}"' for r in roles) + "]")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- reload


def _mtime(path: Path) -> int | None:
    try:
        return path.stat().st_mtime_ns
    except OSError:
        return None


@dataclass
class SecurityFiles:
    """An agent's roster and key files, re-read when they change.

    Args:
        roster_path: the roster file (None: an open swarm, nothing verified).
        key_path: the agent's private key file (None: nothing signed).
    """

    roster_path: Path | None
    """The roster file."""
    key_path: Path | None
    """The agent's private key file."""

    def __post_init__(self) -> None:
        self._stamps: dict[Path, int | None] = {}

    def load(self) -> tuple[Roster | None, SigningKey | None]:
        """Read both files now (at start-up).

        Raises:
            SecurityFileError: a file cannot be read or parsed.
        """
        roster = load_roster(self.roster_path) if self.roster_path is not None else None
        key = load_signing_key(self.key_path) if self.key_path is not None else None
        for path in (self.roster_path, self.key_path):
            if path is not None:
                self._stamps[path] = _mtime(path)
        return roster, key

    def changed(self, force: bool = False) -> tuple[Roster | None, SigningKey | None, list[str]]:
        """The roster and key re-read when their file changed since the last read (or ``force``); None
        where nothing changed or the new file is not valid. The list holds the errors, one line each."""
        roster = key = None
        errors: list[str] = []
        for path, load in ((self.roster_path, load_roster), (self.key_path, load_signing_key)):
            if path is None:
                continue
            stamp = _mtime(path)
            if not force and stamp == self._stamps.get(path):
                continue
            self._stamps[path] = stamp
            try:
                value = load(path)
            except SecurityFileError as exc:
                errors.append(f"{exc} (keeping the previous one)")
                continue
            if load is load_roster:
                roster = value
            else:
                key = value
        return roster, key, errors


async def watch_security(
    files: SecurityFiles,
    apply: Callable[[Roster | None, SigningKey | None], None],
    every_s: float = 1.0,
    reload_now: asyncio.Event | None = None,
) -> None:
    """Check ``files`` every ``every_s`` seconds (and whenever ``reload_now`` is set: a ``SIGHUP``) and
    hand what changed to ``apply``; runs until cancelled."""
    while True:
        force = False
        if reload_now is not None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(reload_now.wait(), timeout=every_s)
            force = reload_now.is_set()
            reload_now.clear()
        else:
            await asyncio.sleep(every_s)
        roster, key, errors = files.changed(force)
        for error in errors:
            log.error("%s", error)
        if roster is not None or key is not None:
            apply(roster, key)
