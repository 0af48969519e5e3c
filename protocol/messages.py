"""The messages agents exchange over Zenoh: one frozen dataclass per message.

Every message class has two class constants: ``TYPE``, its small integer type code on the wire, and
``VERSION``, the layout version this code writes and reads. The byte layout is defined in
:mod:`protocol.codec`, which also validates every field when encoding and decoding; the classes
themselves are plain values and do not validate on construction.

Three messages make up the protocol:

- :class:`RangeReport` (type 1) — a node's own two-way-ranging results of one round, published on
  ``.../<node>/ranges``. Every agent builds the same shared range table from these.
- :class:`Ballot` (type 2) — a node's suspects for one voting epoch, published on ``.../<node>/ballot``.
- :class:`AgentState` (type 3) — an agent's view of the swarm, the reply to a query on
  ``.../<node>/state``.

In a signed swarm every range report and ballot travels inside a signed envelope (type code 16,
:mod:`protocol.signing`) around its unchanged encoding.

There is deliberately no ``Hello`` and no ``Verdict`` message. Membership is carried by Zenoh
liveliness tokens (``.../<node>/alive``): a token appears when a node joins and disappears when it
leaves or its session dies, which a hello message would only duplicate less reliably. Verdicts are not
sent because there is no leader: every agent applies the same pure rule (:mod:`agent.voting`) to the
ballots it received and reaches its own verdict; an agent's resulting exclusions are visible to others
in :attr:`AgentState.excluded`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from protocol.types import RangeMeasurement


@dataclass(frozen=True, slots=True)
class Measurement:
    """One ranging result inside a :class:`RangeReport`: the reporting node measured ``peer``."""

    peer: str
    """Id of the responding node (the reporting node is the initiator)."""
    range_m: float
    """Measured distance in metres, in ``[0, protocol.types.MAX_RANGE_M]``."""
    t: float
    """Time of the measurement in seconds, in the sender's time base."""


@dataclass(frozen=True, slots=True)
class RangeReport:
    """A node's own measurements of one ranging round (the node is ``src``, each peer is ``dst``)."""

    TYPE: ClassVar[int] = 1
    VERSION: ClassVar[int] = 1

    node: str
    """Id of the reporting node, the initiator of every measurement in the report."""
    seq: int
    """Per-sender sequence number, increasing by at least one per report; used to drop replays."""
    t: float
    """Time the report was built, in seconds, in the sender's time base."""
    measurements: tuple[Measurement, ...]
    """The round's results, at most :data:`protocol.codec.MAX_MEASUREMENTS`; may be empty."""

    def to_range_measurements(self) -> tuple[RangeMeasurement, ...]:
        """The measurements as shared :class:`~protocol.types.RangeMeasurement` values (src = node)."""
        return tuple(
            RangeMeasurement(t=m.t, src=self.node, dst=m.peer, range_m=m.range_m) for m in self.measurements
        )


@dataclass(frozen=True, slots=True)
class Suspect:
    """A node a voter believes is ranging faultily, with the voter's anomaly score for it."""

    node: str
    """Id of the suspected node."""
    score: float
    """The voter's anomaly score for the node (higher is more suspicious); informative only — the
    agreement rule counts names, not scores."""


@dataclass(frozen=True, slots=True)
class Ballot:
    """A voter's suspects for one voting epoch. An empty ``suspects`` tuple means "no suspects"."""

    TYPE: ClassVar[int] = 2
    VERSION: ClassVar[int] = 1

    voter: str
    """Id of the voting node."""
    epoch: int
    """The voting epoch the ballot is for (non-negative)."""
    suspects: tuple[Suspect, ...]
    """The nodes the voter names in this epoch, each at most once, at most
    :data:`protocol.codec.MAX_NODES` of them."""

    @property
    def names(self) -> frozenset[str]:
        """The ids of the named nodes."""
        return frozenset(s.node for s in self.suspects)


@dataclass(frozen=True, slots=True)
class AgentState:
    """An agent's view of the swarm, returned by its state queryable.

    The dict fields are excluded from hashing (equality still compares them), so the value stays
    hashable only if never hashed — use it as a record, not as a set member.
    """

    TYPE: ClassVar[int] = 3
    VERSION: ClassVar[int] = 1

    node: str
    """Id of the answering agent."""
    t: float
    """Time of the snapshot in seconds, in the agent's time base."""
    positions: dict[str, tuple[float, float]] = field(hash=False)
    """Latest estimated position ``(x, y)`` in metres of every placed node, in the agent's relative frame."""
    excluded: tuple[str, ...]
    """Nodes the agent currently treats as excluded (its latest verdict), each once."""
    scores: dict[str, float] = field(hash=False)
    """Latest per-node anomaly score of the agent's own estimator."""
    ballots: dict[str, tuple[str, ...]] = field(hash=False)
    """Voter id -> the node ids that voter named in the current epoch, as received by this agent."""
    members: tuple[str, ...]
    """Nodes the agent currently sees as live (liveliness tokens present), each once."""
    counters: dict[str, int] = field(hash=False)
    """Named non-negative event counters (messages received, rejected by reason, frames, ...)."""
    frame_ms: dict[str, float] = field(hash=False)
    """Named frame-time statistics in milliseconds, e.g. ``median``, ``p99``, ``last``."""
    epoch: int
    """The agent's current voting epoch."""


Message = RangeReport | Ballot | AgentState
"""Any message of the protocol."""

MESSAGE_TYPES: dict[int, type[RangeReport] | type[Ballot] | type[AgentState]] = {
    cls.TYPE: cls for cls in (RangeReport, Ballot, AgentState)
}
"""Type code -> message class."""
