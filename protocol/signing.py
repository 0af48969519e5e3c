"""Signed envelopes: who said a message, on which key, and that it is not a replay (Ed25519).

A swarm with a roster (:class:`Roster`: node id -> public keys and roles) signs every range report and
ballot. The sender wraps the encoded message (:func:`protocol.codec.encode`, unchanged) in a signed
envelope (:meth:`Sealer.seal`); a receiver checks the envelope (:meth:`Verifier.open`) before it decodes
the message inside. Without a roster the swarm runs open and messages travel as before.

Wire layout (signed envelope, version 1)
=========================================

One msgpack array of 8, at most :data:`protocol.codec.MAX_PAYLOAD_BYTES` bytes::

    signed  = [16, 1, signer, kid, boot, seq, inner, sig]
    16      uint   type code of a signed envelope (messages use 1-3: unsigned and signed payloads differ
                   in their first bytes, 0x93 against 0x98 0x10)
    1       uint   envelope version
    signer  str    node id of the signer; must be the node in the key the envelope is published on
    kid     bin 8  key id: the first 8 bytes of SHA-256 of the signer's raw 32-byte Ed25519 public key
    boot    uint   the signer's boot id: its start time in microseconds since the Unix epoch
    seq     uint   per key and boot: 1 for the signer's first envelope on that key, then increasing by 1
    inner   bin    the encoded message (``[type, version, body]``, :mod:`protocol.codec`)
    sig     bin 64 Ed25519 signature

The signature covers ``DOMAIN || u16 len(swarm) || swarm || u16 len(key) || key || head`` where ``head``
is the envelope's bytes up to and including the ``c4 40`` header of ``sig`` (everything but the 64
signature bytes), ``swarm`` the swarm name and ``key`` the key expression the envelope is published on:
an envelope cannot be moved to another key, node, swarm or protocol.

Checks, cheapest first (each failure raises :class:`~protocol.errors.ProtocolError` with its reason, so
that agents count rejected messages by reason): size; the first bytes (``unsigned`` for an unsigned
message, ``bad_envelope`` for anything else) and the signature header at the end; one msgpack unpack of
the envelope (the message inside stays bytes) and its field types; the signer on the roster
(``unknown_signer``), the signer equal to the key's node (``signer_mismatch``), the signer's role
allowing the channel (``not_permitted``), the key id on the signer's roster entry (``unknown_key``); the
boot and sequence number newer than the last accepted ones for the key (``stale_boot``, ``replayed``,
``stale``); the key's budget of failed signatures (``rate_limited``, below); only then the signature
(``bad_signature``, about 0.13 ms). The replay state is updated only for an envelope whose signature holds,
so forged envelopes cannot move it.

Floods of forged envelopes: every failed signature on a key spends one of that key's
``failure_budget`` tokens (refilled at ``failure_budget`` per second, at most ``failure_budget`` held);
with none left, envelopes on the key are dropped without a signature check until a token is back. A
flood of well-formed forgeries under every member's keys then costs at most ``failure_budget`` checks per
second per key, while an honest signer's envelopes, which never fail, spend nothing; during such a flood
the attacked keys' honest envelopes may be dropped too (the agreement rule treats that voter as silent).
Floods are for the router's access control to stop (see README).

Replays and restarts: per key, a receiver keeps the last accepted ``(boot, seq)``. A greater boot id is
a restart of the signer and is accepted whatever its sequence number; within one boot the sequence
number must increase. A signer silent for ``forget_after_s`` (default 300 s) is forgotten, so a robot
whose clock stepped back across a restart is heard again after that; what an old envelope carries is
then stale anyway (ranges older than the range age limit are dropped, ballots of past epochs no longer
count).
"""

from __future__ import annotations

import base64
import hashlib
import math
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique

import msgpack
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from protocol.codec import MAX_PAYLOAD_BYTES, MAX_UINT
from protocol.errors import ProtocolError
from protocol.errors import ProtocolErrorReason as R
from protocol.keys import Channel
from protocol.types import is_valid_node_id

SIGNED_TYPE = 16
"""Type code of a signed envelope (messages use 1-3)."""
SIGNED_VERSION = 1
"""Version of the signed envelope written and read here."""
DOMAIN = b"uwb-swarm signed envelope v1\x00"
"""Leads the signed bytes, so a signature made here means nothing to any other protocol."""
KEY_ID_BYTES = 8
"""Length of a key id."""
SIGNATURE_BYTES = 64
"""Length of an Ed25519 signature."""
PUBLIC_KEY_PREFIX = "ed25519:"
"""Text form of a public key: this prefix and the base64 of its 32 raw bytes."""

_HEAD = bytes((0x98, SIGNED_TYPE, SIGNED_VERSION))
"""First bytes of every signed envelope: array of 8, type 16, version 1."""
_SIG_HEADER = b"\xc4\x40"
"""msgpack header of a 64-byte bin: the bytes just before the signature."""
_UNSIGNED_HEAD = 0x93
"""First byte of an unsigned message (array of 3)."""
_MIN_BYTES = len(_HEAD) + 1 + 2 + KEY_ID_BYTES + 1 + 1 + 2 + len(_SIG_HEADER) + SIGNATURE_BYTES
"""The shortest possible signed envelope."""
_MAX_MEMO_KEYS = 4096
"""Most key expressions whose signed prefix is remembered."""


@unique
class Role(Enum):
    """What a roster member may publish."""

    RANGER = "ranger"
    """Publishes range reports (``.../<node>/ranges``)."""
    VOTER = "voter"
    """Casts ballots (``.../<node>/ballot``) and counts as a voter."""


CHANNEL_ROLES: dict[Channel, Role] = {Channel.RANGES: Role.RANGER, Channel.BALLOT: Role.VOTER}
"""The role a signer needs to publish on each signed channel."""
ALL_ROLES = frozenset(Role)
"""The roles of a roster entry that names none."""


def key_id(public_raw: bytes) -> bytes:
    """The key id of a raw 32-byte Ed25519 public key: the first 8 bytes of its SHA-256."""
    return hashlib.sha256(public_raw).digest()[:KEY_ID_BYTES]


def public_key_text(public_raw: bytes) -> str:
    """The text form of a raw public key, ``ed25519:<base64>`` (as in roster files)."""
    return PUBLIC_KEY_PREFIX + base64.b64encode(public_raw).decode("ascii")


def parse_public_key(text: str) -> bytes:
    """The raw 32 bytes of a public key in text form.

    Raises:
        ValueError: not ``ed25519:`` followed by the base64 of 32 bytes.
    """
    if not isinstance(text, str) or not text.startswith(PUBLIC_KEY_PREFIX):
        raise ValueError(f"a public key reads '{PUBLIC_KEY_PREFIX}<base64 of 32 bytes>', got {text!r:.60}")
    try:
        raw = base64.b64decode(text[len(PUBLIC_KEY_PREFIX) :], validate=True)
    except ValueError as exc:
        raise ValueError(f"public key {text!r:.60} is not valid base64") from exc
    if len(raw) != 32:
        raise ValueError(f"public key {text!r:.60} holds {len(raw)} bytes, not 32")
    return raw


@dataclass(frozen=True)
class RosterEntry:
    """One member of the swarm."""

    node: str
    """The member's node id."""
    keys: tuple[bytes, ...]
    """Its raw 32-byte Ed25519 public keys; more than one while a key is being rotated."""
    roles: frozenset[Role] = ALL_ROLES
    """What it may publish."""

    def __post_init__(self) -> None:
        if not is_valid_node_id(self.node):
            raise ValueError(f"roster: invalid node id {self.node!r}")
        if not self.keys:
            raise ValueError(f"roster: node {self.node!r} has no key")
        for k in self.keys:
            if not isinstance(k, bytes) or len(k) != 32:
                raise ValueError(f"roster: node {self.node!r}: a public key must be 32 raw bytes")
        if not self.roles or not all(isinstance(r, Role) for r in self.roles):
            raise ValueError(f"roster: node {self.node!r}: roles must be a non-empty set of Role")


@dataclass(frozen=True)
class Roster:
    """The swarm's members: node id -> public keys and roles. What the roster lists is all a verifier
    trusts: anyone holding a listed private key speaks for that node."""

    entries: Mapping[str, RosterEntry]
    """Node id -> its entry."""
    swarm: str | None = None
    """The swarm the roster is for (None: any); an agent of another swarm refuses it."""
    _keys: dict[tuple[str, bytes], tuple[bytes, Ed25519PublicKey]] = field(
        init=False, repr=False, compare=False, default_factory=dict
    )

    def __post_init__(self) -> None:
        for node, entry in self.entries.items():
            if entry.node != node:
                raise ValueError(f"roster: entry of {entry.node!r} listed under {node!r}")
            for raw in entry.keys:
                self._keys[(node, key_id(raw))] = (raw, Ed25519PublicKey.from_public_bytes(raw))

    @classmethod
    def of(cls, entries: Iterable[RosterEntry], swarm: str | None = None) -> Roster:
        """A roster of ``entries`` (node ids must be distinct)."""
        by_node: dict[str, RosterEntry] = {}
        for entry in entries:
            if entry.node in by_node:
                raise ValueError(f"roster: node {entry.node!r} listed twice")
            by_node[entry.node] = entry
        return cls(by_node, swarm)

    @property
    def nodes(self) -> frozenset[str]:
        """Every member."""
        return frozenset(self.entries)

    @property
    def voters(self) -> frozenset[str]:
        """The members that may cast ballots."""
        return frozenset(n for n, e in self.entries.items() if Role.VOTER in e.roles)

    def public_key(self, node: str, kid: bytes) -> tuple[bytes, Ed25519PublicKey] | None:
        """The raw and loaded public key of ``node`` with key id ``kid``, or None."""
        return self._keys.get((node, kid))


class SigningKey:
    """A node's Ed25519 private key with its public key and key id."""

    def __init__(self, private: Ed25519PrivateKey) -> None:
        self.private = private
        self.public_raw = private.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw
        )
        """The raw 32-byte public key."""
        self.kid = key_id(self.public_raw)
        """Its key id."""

    @classmethod
    def generate(cls) -> SigningKey:
        """A new random key."""
        return cls(Ed25519PrivateKey.generate())

    @classmethod
    def from_seed(cls, seed: bytes) -> SigningKey:
        """The key of a 32-byte seed (deterministic keys for tests)."""
        return cls(Ed25519PrivateKey.from_private_bytes(seed))

    @property
    def public_text(self) -> str:
        """The public key in text form (``ed25519:<base64>``)."""
        return public_key_text(self.public_raw)


def _signed_prefix(swarm: str, key_expr: str) -> bytes:
    s, k = swarm.encode(), key_expr.encode()
    return DOMAIN + struct.pack(">H", len(s)) + s + struct.pack(">H", len(k)) + k


class Sealer:
    """Signs one node's messages: wraps encoded messages in signed envelopes with its boot id and a
    sequence number per key.

    Args:
        node: the signing node's id.
        swarm: the swarm name.
        key: the node's signing key (:meth:`rekey` replaces it).
        boot: the boot id, the start time in microseconds since the Unix epoch (the shell reads the
            clock; a restarted node must get a greater one).
    """

    def __init__(self, node: str, swarm: str, key: SigningKey, boot: int) -> None:
        if not is_valid_node_id(node):
            raise ValueError(f"invalid node id {node!r}")
        if isinstance(boot, bool) or not isinstance(boot, int) or not 0 <= boot <= MAX_UINT:
            raise ValueError(f"boot id must be an integer in [0, {MAX_UINT}], got {boot!r}")
        self.node = node
        self.swarm = swarm
        self.key = key
        self.boot = boot
        self._seq: dict[str, int] = {}
        self._prefixes: dict[str, bytes] = {}

    def rekey(self, key: SigningKey) -> None:
        """Sign with ``key`` from now on (key rotation; sequence numbers go on)."""
        self.key = key

    def seal(self, inner: bytes, key_expr: str) -> bytes:
        """The signed envelope of the encoded message ``inner`` to be published on ``key_expr``.

        Raises:
            ProtocolError: the envelope would exceed :data:`protocol.codec.MAX_PAYLOAD_BYTES` (``oversize``).
        """
        seq = self._seq.get(key_expr, 0) + 1
        self._seq[key_expr] = seq
        head = msgpack.packb(
            [SIGNED_TYPE, SIGNED_VERSION, self.node, self.key.kid, self.boot, seq, inner], use_bin_type=True
        )
        head = b"\x98" + head[1:] + _SIG_HEADER  # array of 8: the signature follows
        if len(head) + SIGNATURE_BYTES > MAX_PAYLOAD_BYTES:
            raise ProtocolError(R.OVERSIZE, "signed", f"envelope of {len(head) + 64} bytes is too large")
        prefix = self._prefixes.get(key_expr)
        if prefix is None:
            prefix = _signed_prefix(self.swarm, key_expr)
            if len(self._prefixes) < _MAX_MEMO_KEYS:
                self._prefixes[key_expr] = prefix
        return head + self.key.private.sign(prefix + head)


@dataclass(frozen=True, slots=True)
class Envelope:
    """A signed envelope taken apart (not verified)."""

    signer: str
    """The node id it names as signer."""
    kid: bytes
    """The key id it names."""
    boot: int
    """The signer's boot id."""
    seq: int
    """Its sequence number."""
    inner: bytes
    """The encoded message inside."""
    head: bytes
    """The signed part of the envelope (everything but the signature)."""
    sig: bytes
    """The signature."""


def is_signed(data: object) -> bool:
    """Whether ``data`` starts as a signed envelope does (a cheap test of its first three bytes)."""
    return type(data) is bytes and data[:3] == _HEAD


def screen(data: object) -> R | None:
    """Why ``data`` cannot be a signed envelope, from its size and first and last bytes alone (None: it may
    be one). The first of :func:`parse_envelope`'s checks, cheap enough for the thread that receives the
    bytes: a flood of garbage is dropped there, before it costs the agent's event loop anything."""
    if type(data) is not bytes:
        return R.WRONG_TYPE
    size = len(data)
    if size > MAX_PAYLOAD_BYTES:
        return R.OVERSIZE
    if data[:3] != _HEAD:
        return R.UNSIGNED if size and data[0] == _UNSIGNED_HEAD else R.BAD_ENVELOPE
    if size < _MIN_BYTES or data[-SIGNATURE_BYTES - 2 : -SIGNATURE_BYTES] != _SIG_HEADER:
        return R.BAD_ENVELOPE
    return None


def parse_envelope(data: object) -> Envelope:
    """Take a signed envelope apart without verifying it: size, first bytes, one unpack, field types.

    Raises:
        ProtocolError: ``wrong_type`` (not bytes), ``oversize``, ``unsigned`` (an unsigned message),
            ``bad_envelope`` (anything else that is not a well-formed signed envelope).
    """
    if type(data) is not bytes:
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ProtocolError(R.WRONG_TYPE, "payload", f"expected bytes, got {type(data).__name__}")
        data = bytes(data)
    size = len(data)
    if size > MAX_PAYLOAD_BYTES:
        raise ProtocolError(R.OVERSIZE, "payload", f"{size} bytes exceeds {MAX_PAYLOAD_BYTES}")
    if data[:3] != _HEAD:
        if size and data[0] == _UNSIGNED_HEAD:
            raise ProtocolError(R.UNSIGNED, "payload", "an unsigned message where signed ones are required")
        raise ProtocolError(R.BAD_ENVELOPE, "signed", f"not a signed envelope (starts {data[:3].hex()})")
    if size < _MIN_BYTES or data[-SIGNATURE_BYTES - 2 : -SIGNATURE_BYTES] != _SIG_HEADER:
        raise ProtocolError(R.BAD_ENVELOPE, "signed.sig", "no 64-byte signature at the end")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            max_str_len=64,
            max_bin_len=MAX_PAYLOAD_BYTES,
            max_array_len=8,
            max_map_len=0,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises many types
        raise ProtocolError(R.BAD_ENVELOPE, "signed", f"{type(exc).__name__}: {exc}") from exc
    if type(obj) is not list or len(obj) != 8:
        raise ProtocolError(R.BAD_ENVELOPE, "signed", "expected an array of 8")
    _, _, signer, kid, boot, seq, inner, sig = obj
    if type(signer) is not str or not is_valid_node_id(signer):
        raise ProtocolError(R.BAD_ENVELOPE, "signed.signer", f"not a node id: {signer!r:.40}")
    if type(kid) is not bytes or len(kid) != KEY_ID_BYTES:
        raise ProtocolError(R.BAD_ENVELOPE, "signed.kid", "expected 8 bytes")
    for name, value in (("boot", boot), ("seq", seq)):
        if type(value) is not int or not 0 <= value <= MAX_UINT:
            raise ProtocolError(R.BAD_ENVELOPE, f"signed.{name}", f"expected a uint, got {value!r:.40}")
    if type(inner) is not bytes:
        raise ProtocolError(R.BAD_ENVELOPE, "signed.inner", "expected bytes")
    head = data[:-SIGNATURE_BYTES]
    if type(sig) is not bytes or sig != data[-SIGNATURE_BYTES:]:
        raise ProtocolError(R.BAD_ENVELOPE, "signed.sig", "the signature is not the last 64 bytes")
    return Envelope(signer, kid, boot, seq, inner, head, sig)


class VerifyMemo:
    """Signatures already verified, for many receivers of the same envelopes in one process.

    The agents of one process each receive every peer's envelopes: verifying each distinct envelope once
    for all of them changes no outcome (a signature check is a pure function of the bytes, the key they
    were published on and the public key), while every agent still checks the roster, the key and its
    own replay state. Only envelopes whose signature holds are remembered.

    Args:
        maxsize: envelopes remembered (oldest dropped first; >= 1).
    """

    def __init__(self, maxsize: int = 512) -> None:
        if maxsize < 1:
            raise ValueError(f"maxsize must be >= 1, got {maxsize!r}")
        self.maxsize = maxsize
        self._memo: dict[tuple[bytes, str], bytes] = {}
        self.hits = 0
        """Signatures found verified."""
        self.misses = 0
        """Signatures verified."""

    def verified(self, data: bytes, key_expr: str, public_raw: bytes) -> bool:
        """Whether ``data`` on ``key_expr`` was verified with ``public_raw``."""
        if self._memo.get((data, key_expr)) == public_raw:
            self.hits += 1
            return True
        self.misses += 1
        return False

    def remember(self, data: bytes, key_expr: str, public_raw: bytes) -> None:
        """Remember that ``data`` on ``key_expr`` holds a valid signature by ``public_raw``."""
        memo = self._memo
        if len(memo) >= self.maxsize:
            del memo[next(iter(memo))]
        memo[(data, key_expr)] = public_raw


class Verifier:
    """Checks signed envelopes against a roster and rejects replays; time is passed in.

    Args:
        swarm: the swarm name (part of what is signed).
        roster: the members (:meth:`set_roster` replaces it).
        forget_after_s: a key with nothing accepted for this long is forgotten, seconds (> 0).
        memo: signatures verified by other receivers in this process (optional).
        failure_budget: failed signature checks allowed per key and second, and at most at once (>= 1).
    """

    def __init__(
        self,
        swarm: str,
        roster: Roster,
        *,
        forget_after_s: float = 300.0,
        memo: VerifyMemo | None = None,
        failure_budget: float = 20.0,
    ) -> None:
        if not (math.isfinite(forget_after_s) and forget_after_s > 0):
            raise ValueError(f"forget_after_s must be positive and finite, got {forget_after_s!r}")
        if not (math.isfinite(failure_budget) and failure_budget >= 1):
            raise ValueError(f"failure_budget must be finite and >= 1, got {failure_budget!r}")
        self.failure_budget = failure_budget
        self._tokens: dict[str, tuple[float, float]] = {}
        """Key expression -> failed-signature tokens left and when they were counted (only keys whose
        signatures failed)."""
        self.swarm = swarm
        self.roster = roster
        self.forget_after_s = forget_after_s
        self.memo = memo
        self._last: dict[str, tuple[int, int, float]] = {}
        """Key expression -> boot, sequence number and time of the last accepted envelope."""
        self._prefixes: dict[str, bytes] = {}
        self.reboots = 0
        """Envelopes accepted with a newer boot id than the last one of their key (signer restarts)."""

    def set_roster(self, roster: Roster) -> None:
        """Check against ``roster`` from now on; the replay state of nodes no longer on it is dropped."""
        self.roster = roster
        keep = roster.nodes
        self._last = {k: v for k, v in self._last.items() if k.rsplit("/", 2)[-2] in keep}
        self._tokens = {k: v for k, v in self._tokens.items() if k.rsplit("/", 2)[-2] in keep}

    def open(self, data: bytes, key_expr: str, node: str, channel: Channel, now: float) -> bytes:
        """The encoded message inside ``data``, received on ``key_expr`` (whose node and channel the caller
        has parsed), once the envelope passes every check (see the module docstring).

        Raises:
            ProtocolError: the reason of the first check that failed.
        """
        env = parse_envelope(data)
        signer = env.signer
        entry = self.roster.entries.get(signer)
        if entry is None:
            raise ProtocolError(R.UNKNOWN_SIGNER, "signed.signer", f"{signer!r} is not on the roster")
        if signer != node:
            raise ProtocolError(
                R.SIGNER_MISMATCH, "signed.signer", f"{signer!r} signed an envelope on node {node!r}'s key"
            )
        role = CHANNEL_ROLES.get(channel)
        if role is None or role not in entry.roles:
            raise ProtocolError(
                R.NOT_PERMITTED, "signed.signer", f"{signer!r} may not publish on {channel.value}"
            )
        found = self.roster.public_key(signer, env.kid)
        if found is None:
            raise ProtocolError(R.UNKNOWN_KEY, "signed.kid", f"key {env.kid.hex()} is not {signer!r}'s")
        last = self._last.get(key_expr)
        fresh = last is None or now - last[2] > self.forget_after_s
        if not fresh:
            boot, seq, _ = last
            if env.boot < boot:
                raise ProtocolError(R.STALE_BOOT, "signed.boot", f"boot {env.boot} is older than {boot}")
            if env.boot == boot and env.seq <= seq:
                reason = R.REPLAYED if env.seq == seq else R.STALE
                raise ProtocolError(reason, "signed.seq", f"sequence number {env.seq}, last accepted {seq}")
        raw, public = found
        tokens = self._tokens.get(key_expr)
        if tokens is not None:
            budget = self.failure_budget
            left = min(budget, tokens[0] + (now - tokens[1]) * budget)
            if left < 1.0:
                self._tokens[key_expr] = (left, now)
                raise ProtocolError(
                    R.RATE_LIMITED, "signed.sig", f"too many failed signatures on {key_expr} lately"
                )
            if left >= budget:
                del self._tokens[key_expr]
                tokens = None
            else:
                tokens = (left, now)
                self._tokens[key_expr] = tokens
        memo = self.memo
        if memo is None or not memo.verified(data, key_expr, raw):
            prefix = self._prefixes.get(key_expr)
            if prefix is None:
                prefix = _signed_prefix(self.swarm, key_expr)
                if len(self._prefixes) < _MAX_MEMO_KEYS:
                    self._prefixes[key_expr] = prefix
            try:
                public.verify(env.sig, prefix + env.head)
            except InvalidSignature:
                left = tokens[0] if tokens is not None else self.failure_budget
                self._tokens[key_expr] = (left - 1.0, now)
                raise ProtocolError(
                    R.BAD_SIGNATURE, "signed.sig", f"signature does not hold for {signer!r}"
                ) from None
            if memo is not None:
                memo.remember(data, key_expr, raw)
        if not fresh and env.boot > last[0]:
            self.reboots += 1
        self._last[key_expr] = (env.boot, env.seq, now)
        return env.inner

    def last(self, key_expr: str) -> tuple[int, int] | None:
        """The boot and sequence number last accepted on ``key_expr``, or None."""
        found = self._last.get(key_expr)
        return None if found is None else found[:2]


def unwrap_unverified(data: bytes) -> bytes:
    """The message inside a signed envelope, unverified: for open swarms, which take signed messages from
    signing peers as they take unsigned ones (see :func:`parse_envelope` for what it raises)."""
    return parse_envelope(data).inner
