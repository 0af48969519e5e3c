"""The Zenoh key-expression scheme of a swarm, in one place.

Every key has the form ``<prefix>/<swarm>/<node>/<channel>``:

=========================  ===========================================================================
``.../<node>/ranges``      the node's :class:`~protocol.messages.RangeReport` publications
``.../<node>/ballot``      the node's :class:`~protocol.messages.Ballot` publications
``.../<node>/state``       the node's queryable, answering with an :class:`~protocol.messages.AgentState`
``.../<node>/alive``       the node's liveliness token (present while the node is up)
``.../<node>/poses``       reserved for the node's published poses
=========================  ===========================================================================

``prefix`` defaults to ``uwb`` and may have several chunks (``test/abc123/uwb``) so that tests and
separate deployments never see each other's traffic. Swarm names and node ids use the node-id
character set ``[A-Za-z0-9_.-]{1,32}``; prefix chunks the same set with up to 64 characters. None of
these characters has a meaning in Zenoh key expressions (no ``*``, ``$``, ``#``, ``?``, ``@``, no empty
chunk), so every key built here is a concrete key and every pattern has exactly one ``*`` chunk.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum, unique

from protocol.errors import KeySchemeError
from protocol.types import NODE_ID_PATTERN, is_valid_node_id

PREFIX_CHUNK_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,64}")
"""One ``/``-separated chunk of a key prefix."""
MAX_PREFIX_CHARS = 256
"""Longest accepted key prefix."""


@unique
class Channel(Enum):
    """The last chunk of a key: what the key carries."""

    RANGES = "ranges"
    """Range reports."""
    BALLOT = "ballot"
    """Ballots."""
    STATE = "state"
    """State queries and replies."""
    ALIVE = "alive"
    """Liveliness token."""
    POSES = "poses"
    """Published poses (reserved)."""


_CHANNELS = {c.value: c for c in Channel}


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A concrete key of the scheme, taken apart."""

    node: str
    """The node id in the key."""
    channel: Channel
    """What the key carries."""


def _check_node(node: object, what: str = "node id") -> str:
    if not is_valid_node_id(node):
        raise KeySchemeError(f"invalid {what} {node!r}: must match {NODE_ID_PATTERN.pattern}")
    return node  # type: ignore[return-value]


@dataclass(frozen=True, slots=True)
class SwarmKeys:
    """Builds and parses the key expressions of one swarm.

    Raises:
        KeySchemeError: on construction, when ``swarm`` or ``prefix`` is not valid; from the builders,
            when a node id is not valid.
    """

    swarm: str
    """Name of the swarm, with the node-id character set."""
    prefix: str = "uwb"
    """Leading chunks shared by every key, e.g. ``uwb`` or ``test/abc123/uwb``."""

    def __post_init__(self) -> None:
        _check_node(self.swarm, "swarm name")
        if not isinstance(self.prefix, str) or len(self.prefix) > MAX_PREFIX_CHARS:
            raise KeySchemeError(
                f"invalid key prefix {self.prefix!r}: must be a string of at most 256 characters"
            )
        for chunk in self.prefix.split("/"):
            if PREFIX_CHUNK_PATTERN.fullmatch(chunk) is None:
                raise KeySchemeError(
                    f"invalid key prefix {self.prefix!r}: "
                    f"chunk {chunk!r} must match {PREFIX_CHUNK_PATTERN.pattern}"
                )

    @property
    def root(self) -> str:
        """``<prefix>/<swarm>``: the part every key of this swarm starts with."""
        return f"{self.prefix}/{self.swarm}"

    def key(self, node: str, channel: Channel) -> str:
        """The concrete key ``<prefix>/<swarm>/<node>/<channel>``."""
        return f"{self.root}/{_check_node(node)}/{channel.value}"

    def pattern(self, channel: Channel) -> str:
        """The pattern ``<prefix>/<swarm>/*/<channel>`` matching that channel of every node."""
        return f"{self.root}/*/{channel.value}"

    def everything(self) -> str:
        """The pattern ``<prefix>/<swarm>/**`` matching every key of this swarm."""
        return f"{self.root}/**"

    def ranges(self, node: str) -> str:
        """Key of ``node``'s range reports."""
        return self.key(node, Channel.RANGES)

    def ballot(self, node: str) -> str:
        """Key of ``node``'s ballots."""
        return self.key(node, Channel.BALLOT)

    def state(self, node: str) -> str:
        """Key of ``node``'s state queryable."""
        return self.key(node, Channel.STATE)

    def alive(self, node: str) -> str:
        """Key of ``node``'s liveliness token."""
        return self.key(node, Channel.ALIVE)

    def poses(self, node: str) -> str:
        """Key reserved for ``node``'s published poses."""
        return self.key(node, Channel.POSES)

    def all_ranges(self) -> str:
        """Pattern matching every node's range reports."""
        return self.pattern(Channel.RANGES)

    def all_ballots(self) -> str:
        """Pattern matching every node's ballots."""
        return self.pattern(Channel.BALLOT)

    def all_states(self) -> str:
        """Pattern matching every node's state queryable (a query on it reaches every agent)."""
        return self.pattern(Channel.STATE)

    def all_alive(self) -> str:
        """Pattern matching every node's liveliness token."""
        return self.pattern(Channel.ALIVE)

    def all_poses(self) -> str:
        """Pattern matching every node's published poses."""
        return self.pattern(Channel.POSES)

    def parse(self, key: object) -> ParsedKey | None:
        """Take a concrete key of this swarm apart; None when ``key`` does not belong to the scheme
        (another prefix or swarm, unknown channel, invalid node id, wrong number of chunks)."""
        head = self.root + "/"
        if not isinstance(key, str) or not key.startswith(head):
            return None
        chunks = key[len(head) :].split("/")
        if len(chunks) != 2:
            return None
        node, channel_name = chunks
        channel = _CHANNELS.get(channel_name)
        if channel is None or not is_valid_node_id(node):
            return None
        return ParsedKey(node=node, channel=channel)

    def node_of(self, key: object) -> str | None:
        """The node id in a concrete key of this swarm, or None when the key does not belong to the scheme."""
        parsed = self.parse(key)
        return None if parsed is None else parsed.node
