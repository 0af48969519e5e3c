"""An agent's own ranges from ROS 2 ``sensor_msgs/msg/Range`` topics over rmw_zenoh (``--source ros2``).

:class:`Ros2RangeSource` subscribes on the agent's Zenoh session to every ``Range`` topic of the ROS domain
(``<domain>/**/sensor_msgs::msg::dds_::Range_/*``: any name, any type hash) and keeps the topics whose name
matches a regular expression with named groups ``src`` and ``dst`` (default: the TIERS layout
``/uwb/tof/n_<src>/n_<dst>/distance``, as ``replay --topic``) and that involve the agent's node. Like the
replay source it hands the agent a batch every ``batch_s`` (one ranging round), so the agent sends one range
report per round. Measurements are stamped on the agent's clock with the start of the round (the multiple of
``batch_s``) in which they arrived, as the simulated radio stamps a round: robots whose clocks are not
synchronised, or a bag played back later, still give fresh ranges, and a frame the agent takes late still
counts a range that arrived after the frame's time as of its round, rather than as newer than the frame.
The first sample of each topic declares the subscription's graph token (``ros2 topic info`` then counts
the agent as a subscriber).

Nothing a publisher sends can stop the source: a payload that is no Range message, a topic with invalid ids
and a range outside the message's own ``[min_range, max_range]`` (when it gives one) are counted in
:attr:`Ros2RangeSource.dropped` by reason and left out.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
import threading
from collections import Counter, deque
from collections.abc import AsyncIterator
from typing import Any

import zenoh

from agent.errors import AgentError
from agent.ros2.graph import RosNode
from agent.ros2.messages import RANGE, RosDistro, RosMessageError, decode_range
from agent.ros2.rmw import RosType, parse_topic_key, topic_pattern
from agent.sources import Clock, RangeSource, SourceContext, SourceError, WallClock, register_source
from protocol.logs import DEFAULT_RANGE_TOPIC
from protocol.types import RangeMeasurement, is_valid_node_id

log = logging.getLogger(__name__)

RANGE_DDS_NAME = "sensor_msgs::msg::dds_::Range_"

INBOX_SIZE = 65536
"""Most samples waiting for the next batch; beyond it new ones are dropped (``overflow``)."""

MAX_TOPICS = 4096
"""Most topic names whose match is remembered (the memo starts again when full)."""


class Ros2SourceError(AgentError, ValueError):
    """The source cannot be set up (bad topic pattern)."""


def compile_topic_pattern(pattern: str) -> re.Pattern[str]:
    """A topic regular expression with named groups ``src`` and ``dst``.

    Raises:
        Ros2SourceError: not a valid expression, or a group is missing.
    """
    try:
        compiled = re.compile(pattern)
    except re.error as exc:
        raise Ros2SourceError(f"topic pattern {pattern!r} is not a valid regular expression ({exc})") from exc
    missing = [g for g in ("src", "dst") if g not in compiled.groupindex]
    if missing:
        raise Ros2SourceError(f"topic pattern {pattern!r} lacks the named group(s) {', '.join(missing)}")
    return compiled


class Ros2RangeSource(RangeSource):
    """The ``sensor_msgs/msg/Range`` topics of one ROS domain in which ``node_id`` takes part.

    Args:
        session: an open Zenoh session (the caller's; the agent's own, so that ROS 2 and the swarm share
            it); subscribed to when iteration starts.
        node_id: the agent's node.
        clock: the agent's time base (measurements are stamped on arrival).
        domain: ROS domain id.
        topic_pattern: regular expression searched in each topic name, with named groups ``src`` and
            ``dst`` giving the node ids.
        batch_s: seconds between the batches handed to the agent.
        ros_node: the agent's ROS node, to declare its subscriptions in the ROS graph (None: no tokens).

    Raises:
        Ros2SourceError: bad topic pattern; ValueError: bad batch length.
    """

    def __init__(
        self,
        session: zenoh.Session,
        node_id: str,
        clock: Clock | None = None,
        *,
        domain: int = 0,
        topic_pattern: str = DEFAULT_RANGE_TOPIC,
        batch_s: float = 0.1,
        ros_node: RosNode | None = None,
    ) -> None:
        if not batch_s > 0:
            raise ValueError(f"batch_s must be positive, got {batch_s!r}")
        self.session = session
        self.node = node_id
        self.clock = clock if clock is not None else WallClock()
        self.domain = domain
        self.pattern = compile_topic_pattern(topic_pattern)
        self.batch_s = batch_s
        self.ros_node = ros_node
        self.key_expr = _range_key_expr(domain)
        """The key expression subscribed to."""
        self.received = 0
        """Samples taken in (every topic of the domain)."""
        self.dropped: Counter[str] = Counter()
        """Samples left out, by reason: ``undecodable``, ``bad_id``, ``self_range``, ``out_of_limits``,
        ``overflow`` (topics that do not match or do not involve this node are not counted)."""
        self._inbox: deque[tuple[str, bytes, float]] = deque()
        self._lock = threading.Lock()
        self._subscriber: Any = None
        self._topics: dict[str, tuple[str, str] | None] = {}
        self._closed = False

    def _on_sample(self, sample: zenoh.Sample) -> None:  # a Zenoh thread: hand off only
        if sample.kind != zenoh.SampleKind.PUT:
            return
        item = (str(sample.key_expr), sample.payload.to_bytes(), self.clock.now())
        with self._lock:
            if len(self._inbox) >= INBOX_SIZE:
                self.dropped["overflow"] += 1
                return
            self._inbox.append(item)

    def _subscribe(self) -> None:
        if self._subscriber is None and not self._closed:
            self._subscriber = self.session.declare_subscriber(self.key_expr, self._on_sample)

    def _pair(self, topic: str, hash_chunk: str) -> tuple[str, str] | None:
        """The ``(src, dst)`` of a topic this node takes part in (None otherwise), memoised per topic."""
        if topic in self._topics:
            return self._topics[topic]
        if len(self._topics) >= MAX_TOPICS:  # a publisher inventing topic names cannot grow the memo
            self._topics.clear()
        match = self.pattern.search(topic)
        pair = None
        if match is not None:
            src, dst = match["src"], match["dst"]
            if self.node in (src, dst):
                pair = (src, dst)
                if self.ros_node is not None:
                    with contextlib.suppress(Exception):
                        self.ros_node.subscription(topic, _range_type(hash_chunk))
        self._topics[topic] = pair
        return pair

    def take(self) -> list[RangeMeasurement]:
        """The measurements that arrived since the last call (on the event loop)."""
        with self._lock:
            items = list(self._inbox)
            self._inbox.clear()
        batch: list[RangeMeasurement] = []
        for key, payload, arrived in items:
            self.received += 1
            parsed = parse_topic_key(key)
            if parsed is None:
                continue
            pair = self._pair(parsed.topic, parsed.hash)
            if pair is None:
                continue
            src, dst = pair
            if not (is_valid_node_id(src) and is_valid_node_id(dst)):
                self.dropped["bad_id"] += 1
                continue
            if src == dst:
                self.dropped["self_range"] += 1
                continue
            try:
                _, range_m, low, high = decode_range(payload, parsed.hash)
            except RosMessageError:
                self.dropped["undecodable"] += 1
                continue
            if high > low and not low <= range_m <= high:
                self.dropped["out_of_limits"] += 1
                continue
            batch.append(
                RangeMeasurement(math.floor(arrived / self.batch_s) * self.batch_s, src, dst, range_m)
            )
        return batch

    async def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """A batch of this node's measurements every ``batch_s`` (none when nothing arrived)."""
        self._subscribe()
        next_t = self.clock.now() + self.batch_s
        while not self._closed:
            await self.clock.sleep_until(next_t)
            next_t = max(next_t + self.batch_s, self.clock.now())
            batch = self.take()
            if batch:
                yield batch

    def close(self) -> None:
        """Undeclare the subscriber. Idempotent."""
        self._closed = True
        subscriber, self._subscriber = self._subscriber, None
        if subscriber is not None:
            with contextlib.suppress(Exception):
                subscriber.undeclare()
        if self.dropped:
            log.info("ros2 source of node %s left out: %s", self.node, dict(self.dropped))


def _range_key_expr(domain: int) -> str:
    return topic_pattern(domain, RANGE_DDS_NAME)


def _range_type(hash_chunk: str) -> RosType:
    """The Range type as the publisher of a key named it (its hash), for the subscription's token."""
    try:
        return RosType(RANGE, hash_chunk)
    except ValueError:  # a hash chunk of no known form: name the type as this release does
        return RosDistro.JAZZY.ros_type(RANGE)


def _ros2_source(arg: str, ctx: SourceContext) -> RangeSource:
    if ctx.session is None:
        raise SourceError("the ros2 source needs the agent's Zenoh session")
    return Ros2RangeSource(
        ctx.session,
        ctx.node,
        ctx.clock,
        domain=int(ctx.options.get("ros_domain", 0)),
        topic_pattern=arg or DEFAULT_RANGE_TOPIC,
        ros_node=ctx.options.get("ros_node"),
    )


register_source("ros2", _ros2_source, "ros2[:REGEX]", needs_session=True)
