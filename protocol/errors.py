"""Errors raised by the protocol package, all under one root, :class:`ProtocolError`.

Every one is a :class:`ValueError` subclass, so that callers treating bad input generically still catch
them:

- :class:`ProtocolError`: the root, and what the wire contract raises itself: a received payload (or a
  message about to be sent) violates the wire contract, or a message fails a freshness check. It carries a
  machine-readable :class:`ProtocolErrorReason` so an agent can count rejected messages by reason, and the
  path of the offending field.
- :class:`KeySchemeError`: a swarm name, node id or key prefix cannot be used in the key-expression
  scheme of :mod:`protocol.keys`.
- :class:`protocol.logs.LogError`: an interchange file cannot be used.

The subclasses carry a message only (their :attr:`ProtocolError.reason` is None).
"""

from __future__ import annotations

from enum import Enum, unique


@unique
class ProtocolErrorReason(Enum):
    """Why a payload was rejected. Values are stable strings, usable as counter names."""

    OVERSIZE = "oversize"
    """The payload is larger than :data:`protocol.codec.MAX_PAYLOAD_BYTES`."""
    NOT_MSGPACK = "not_msgpack"
    """The bytes are not exactly one well-formed msgpack object within the decoder limits
    (invalid, truncated, trailing bytes, too deeply nested or a container/string over a limit)."""
    BAD_ENVELOPE = "bad_envelope"
    """The top-level object is not a ``[type, version, body]`` array with integer type and version."""
    UNKNOWN_TYPE = "unknown_type"
    """The envelope's type code names no known message."""
    UNSUPPORTED_VERSION = "unsupported_version"
    """The message type is known but its version is not one this decoder reads."""
    UNEXPECTED_TYPE = "unexpected_type"
    """A valid message of another type than the one the caller expected."""
    MISSING_FIELD = "missing_field"
    """A positional record has fewer fields than its layout requires."""
    EXTRA_FIELD = "extra_field"
    """A positional record has more fields than its layout allows."""
    WRONG_TYPE = "wrong_type"
    """A field has the wrong msgpack type (bool is never an int; an int is accepted where a float is)."""
    NOT_FINITE = "not_finite"
    """A float field is NaN or infinite."""
    OUT_OF_RANGE = "out_of_range"
    """A number is outside its allowed interval (negative or absurd range, negative sequence number...)."""
    BAD_NODE_ID = "bad_node_id"
    """A node id does not match ``[A-Za-z0-9_.-]{1,32}``."""
    BAD_NAME = "bad_name"
    """A counter or statistic name does not match :data:`protocol.codec.NAME_PATTERN`."""
    SELF_REFERENCE = "self_reference"
    """A measurement names the reporting node as its own peer."""
    TOO_MANY = "too_many"
    """A list or map has more entries than the protocol allows."""
    DUPLICATE = "duplicate"
    """A node appears twice in a field that is a set (suspects, excluded, members)."""
    STALE = "stale"
    """The sequence number is older than the last one accepted from this sender."""
    REPLAYED = "replayed"
    """The sequence number equals the last one accepted from this sender."""
    UNSIGNED = "unsigned"
    """An unsigned message where the swarm's roster requires signed envelopes (:mod:`protocol.signing`)."""
    UNKNOWN_SIGNER = "unknown_signer"
    """The signed envelope names a signer that is not on the roster."""
    SIGNER_MISMATCH = "signer_mismatch"
    """The signer is a member, but not the node in the key the envelope was published on."""
    NOT_PERMITTED = "not_permitted"
    """The signer's roster roles do not allow it to publish on this channel."""
    UNKNOWN_KEY = "unknown_key"
    """The envelope's key id is not one of the signer's keys on the roster (e.g. a rotated-out key)."""
    BAD_SIGNATURE = "bad_signature"
    """The Ed25519 signature does not hold for the envelope, its key and the signer's key."""
    STALE_BOOT = "stale_boot"
    """The envelope's boot id is older than the signer's last accepted one (a replay from an earlier run)."""
    RATE_LIMITED = "rate_limited"
    """Signatures on this key failed too often lately: the envelope was dropped without a signature check
    (a flood of forged envelopes costs a bounded amount of verification)."""
    STALE_EPOCH = "stale_epoch"
    """A signed ballot for an epoch too old to count any more (a replay)."""


class ProtocolError(ValueError):
    """A message violates the wire contract or fails a freshness check.

    ``str(error)`` reads ``"<reason>: <path>: <detail>"``, e.g.
    ``"out_of_range: RangeReport.measurements[2].range_m: -0.5 is below 0"``.
    """

    reason: ProtocolErrorReason | None
    """Machine-readable cause, for counting rejected messages by reason (None for the subclasses that are
    not about a message: :class:`KeySchemeError`, :class:`protocol.logs.LogError`)."""
    path: str
    """Where the problem is: a dotted/indexed field path such as ``RangeReport.measurements[2].peer``,
    or ``payload``/``envelope`` for problems above the message body."""
    detail: str
    """Human-readable description of what was wrong."""

    def __init__(self, reason: ProtocolErrorReason, path: str, detail: str) -> None:
        super().__init__(f"{reason.value}: {path}: {detail}")
        self.reason = reason
        self.path = path
        self.detail = detail


class KeySchemeError(ProtocolError):
    """A swarm name, node id or key prefix cannot be used to build or parse key expressions."""

    def __init__(self, message: str) -> None:
        ValueError.__init__(self, message)
        self.reason = None
        self.path = ""
        self.detail = message
