"""rmw_zenoh's conventions as pure functions: key expressions, liveliness tokens, GIDs and attachments.

These follow rmw_zenoh's design document (``docs/design.md`` of the ``ros2/rmw_zenoh`` repository) and its
``liveliness_utils.cpp``:

- **Data keys**: ``<domain_id>/<topic without leading slash>/<DDS type name>/<type hash>``, e.g.
  ``0/uwb/tof/n_1/n_2/distance/sensor_msgs::msg::dds_::Range_/RIHS01_b42b...``; the DDS type name of
  ``pkg/msg/Type`` is ``pkg::msg::dds_::Type_``; releases without type hashes (Humble) write
  ``TypeHashNotSupported``.
- **Graph (liveliness) tokens**, one per entity, in the hermetic ``@ros2_lv`` namespace:
  ``@ros2_lv/<domain>/<zid>/<nid>/<nid>/NN/<enclave>/<namespace>/<node name>`` for a node and
  ``@ros2_lv/<domain>/<zid>/<nid>/<id>/MP|MS/<enclave>/<namespace>/<node name>/<topic>/<type>/<hash>/<qos>``
  for a publisher or a subscription, every name with ``/`` replaced by ``%`` (an empty one is ``%``).
  ``<qos>`` is rmw_zenoh's compact form: only what differs from its defaults (reliable, volatile, keep
  last 42, no deadline, lifespan or lease), so a keep-last-10 profile is ``::,10:,:,:,,``.
- **GID** of an entity: the 128-bit XXH3 hash of its liveliness key expression, low 64 bits first, each
  little-endian.
- **Attachment** of every sample a publisher puts: the sequence number (int64, from 1) and the source
  timestamp (int64 ns since the Unix epoch), both little-endian, then the GID's length (one byte, 16)
  and the GID: 33 bytes.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from enum import Enum, unique

import xxhash

from agent.errors import AgentError
from agent.ros2.typehash import RIHS01_PREFIX

ADMIN_SPACE = "@ros2_lv"
"""First chunk of every graph liveliness token (a hermetic namespace: ``*`` and ``**`` never match it)."""

NO_TYPE_HASH = "TypeHashNotSupported"
"""The type-hash chunk rmw_zenoh writes on releases without type hashes (Humble)."""

GID_SIZE = 16
"""Bytes of an rmw GID."""

ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE
"""Bytes of a publisher's attachment."""

DEFAULT_QOS = "::,10:,:,:,,"
"""A reliable, volatile, keep-last-10 profile (rclcpp's default) in rmw_zenoh's compact form."""

MAX_DOMAIN_ID = 232
"""Largest ROS domain id (``ROS_DOMAIN_ID`` is 0-232 on every RMW)."""

_ROS_NAME_CHUNK = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


class RmwError(AgentError, ValueError):
    """A name, key or attachment that does not follow rmw_zenoh's conventions."""


@unique
class EntityKind(Enum):
    """Kinds of graph entity (the ``<entity_kind>`` chunk of a liveliness token)."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"
    SERVICE = "SS"
    CLIENT = "SC"


@dataclass(frozen=True)
class RosType:
    """A message type as rmw_zenoh names it."""

    name: str
    """ROS name, ``pkg/msg/Type``."""
    hash: str
    """RIHS01 hash string, or :data:`NO_TYPE_HASH`."""

    def __post_init__(self) -> None:
        parts = self.name.split("/")
        if len(parts) != 3 or parts[1] != "msg" or not all(parts):
            raise RmwError(f"message type names look like pkg/msg/Type, got {self.name!r}")
        if self.hash != NO_TYPE_HASH and not re.fullmatch(RIHS01_PREFIX + "[0-9a-f]{64}", self.hash):
            raise RmwError(f"type hash must be RIHS01_<64 hex digits> or {NO_TYPE_HASH}, got {self.hash!r}")

    @property
    def dds_name(self) -> str:
        """The DDS type name in keys and tokens: ``pkg::msg::dds_::Type_``."""
        pkg, _, name = self.name.split("/")
        return f"{pkg}::msg::dds_::{name}_"


def dds_to_ros_name(dds_name: str) -> str | None:
    """``pkg::msg::dds_::Type_`` -> ``pkg/msg/Type`` (None when it is not of that form)."""
    match = re.fullmatch(r"([A-Za-z0-9_]+)::msg::dds_::([A-Za-z0-9_]+)_", dds_name)
    return None if match is None else f"{match[1]}/msg/{match[2]}"


def check_domain(domain: int) -> int:
    """``domain`` when it is a valid ROS domain id.

    Raises:
        RmwError: not an integer in 0..232.
    """
    if isinstance(domain, bool) or not isinstance(domain, int) or not 0 <= domain <= MAX_DOMAIN_ID:
        raise RmwError(f"ROS domain id must be an integer in 0..{MAX_DOMAIN_ID}, got {domain!r}")
    return domain


def check_topic(topic: str) -> str:
    """``topic`` when it is a fully qualified ROS topic name (``/a/b_c``).

    Raises:
        RmwError: relative, empty chunk, trailing slash or characters ROS names do not allow.
    """
    chunks = topic.split("/")
    valid = all(_ROS_NAME_CHUNK.fullmatch(c) for c in chunks[1:])
    if not topic.startswith("/") or len(chunks) < 2 or not valid:
        raise RmwError(
            f"ROS topic names are absolute, chunks of letters, digits and _ not starting with a digit "
            f"(e.g. /uwb/n_3/poses), got {topic!r}"
        )
    return topic


def ros_name(text: str) -> str:
    """``text`` with every character a ROS name does not allow (other than letters, digits and ``_``)
    made ``_``: node id ``robot-3.a`` -> ``robot_3_a``. Callers prefix it (``n_``) so that it never starts
    with a digit."""
    return re.sub(r"[^A-Za-z0-9_]", "_", text) or "_"


def mangle(name: str) -> str:
    """A name as one key chunk: every ``/`` becomes ``%`` (an empty name is ``%``)."""
    return name.replace("/", "%") or "%"


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle`."""
    return chunk.replace("%", "/")


def topic_key(domain: int, topic: str, msgtype: RosType) -> str:
    """The data key expression of ``topic`` carrying ``msgtype`` on ``domain``."""
    return f"{check_domain(domain)}/{check_topic(topic).strip('/')}/{msgtype.dds_name}/{msgtype.hash}"


def topic_pattern(domain: int, dds_name: str) -> str:
    """A key expression matching every topic of one DDS type on ``domain``, whatever its name and hash."""
    return f"{check_domain(domain)}/**/{dds_name}/*"


@dataclass(frozen=True)
class DataKey:
    """A data key taken apart."""

    domain: int
    """ROS domain id."""
    topic: str
    """Fully qualified topic name (with its leading slash)."""
    dds_name: str
    """DDS type name."""
    hash: str
    """Type hash chunk (an RIHS01 string or :data:`NO_TYPE_HASH`)."""


def parse_topic_key(key: str) -> DataKey | None:
    """Take a data key expression apart (None when it is not ``<domain>/<topic...>/<type>/<hash>``)."""
    chunks = key.split("/")
    if len(chunks) < 4 or not chunks[0].isdigit():
        return None
    return DataKey(int(chunks[0]), "/" + "/".join(chunks[1:-2]), chunks[-2], chunks[-1])


def node_token(domain: int, zid: str, nid: int, name: str, namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness token of a node."""
    return "/".join(
        (
            ADMIN_SPACE,
            str(check_domain(domain)),
            zid,
            str(nid),
            str(nid),
            EntityKind.NODE.value,
            mangle(enclave),
            mangle(namespace),
            name,
        )
    )


def entity_token(
    domain: int,
    zid: str,
    nid: int,
    entity_id: int,
    kind: EntityKind,
    node_name: str,
    topic: str,
    msgtype: RosType,
    *,
    namespace: str = "/",
    enclave: str = "/",
    qos: str = DEFAULT_QOS,
) -> str:
    """The liveliness token of a publisher or subscription of node ``nid`` on ``topic``."""
    if kind not in (EntityKind.PUBLISHER, EntityKind.SUBSCRIPTION):
        raise RmwError(f"topic entities are publishers or subscriptions, got {kind}")
    return "/".join(
        (
            ADMIN_SPACE,
            str(check_domain(domain)),
            zid,
            str(nid),
            str(entity_id),
            kind.value,
            mangle(enclave),
            mangle(namespace),
            node_name,
            mangle(check_topic(topic)),
            msgtype.dds_name,
            msgtype.hash,
            qos,
        )
    )


def gid(token: str) -> bytes:
    """The GID rmw_zenoh gives the entity of liveliness token ``token`` (XXH3-128 of the key, low half
    first, little-endian)."""
    return xxhash.xxh3_128_intdigest(token.encode("utf-8")).to_bytes(GID_SIZE, "little")


@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to every published sample."""

    sequence_number: int
    """Per-publisher sequence number, from 1."""
    timestamp_ns: int
    """Source timestamp, nanoseconds since the Unix epoch."""
    gid: bytes
    """The publisher's GID (16 bytes)."""

    def encode(self) -> bytes:
        """The 33-byte attachment."""
        if len(self.gid) != GID_SIZE:
            raise RmwError(f"a GID has {GID_SIZE} bytes, got {len(self.gid)}")
        return struct.pack("<qqB", self.sequence_number, self.timestamp_ns, GID_SIZE) + self.gid

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """Read an attachment.

        Raises:
            RmwError: wrong size or GID length.
        """
        if len(data) != ATTACHMENT_SIZE:
            raise RmwError(f"an rmw_zenoh attachment has {ATTACHMENT_SIZE} bytes, got {len(data)}")
        seq, stamp, size = struct.unpack_from("<qqB", data)
        if size != GID_SIZE:
            raise RmwError(f"attachment GID length must be {GID_SIZE}, got {size}")
        return cls(seq, stamp, bytes(data[17:]))
