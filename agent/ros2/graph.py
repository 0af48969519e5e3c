"""A ROS 2 node in rmw_zenoh's graph, on a Zenoh session: its liveliness tokens and publishers.

``ros2 node list``, ``ros2 topic list`` and ``ros2 topic info`` on a machine running rmw_zenoh build their
view from the liveliness tokens under ``@ros2_lv/<domain>/``; ``ros2 topic echo`` subscribes to the data
key of the topic. A :class:`RosNode` declares the token of the node and one per publisher and
subscription (:mod:`agent.ros2.rmw`), and its :class:`RosPublisher` puts CDR payloads with rmw_zenoh's
attachment. Node and entity ids are numbered per session, as rmw_zenoh numbers them per context.
"""

from __future__ import annotations

import contextlib
import itertools
import threading
import time
from typing import Any

import zenoh

from agent.ros2.rmw import (
    Attachment,
    EntityKind,
    RosType,
    check_domain,
    entity_token,
    gid,
    node_token,
    topic_key,
)

_ids: dict[str, itertools.count] = {}
_ids_lock = threading.Lock()


def _next_id(zid: str) -> int:
    """The next node or entity id of the session ``zid`` (unique within the session)."""
    with _ids_lock:
        return next(_ids.setdefault(zid, itertools.count()))


class RosPublisher:
    """A publisher of one topic: a Zenoh publisher on the topic's data key and the entity's liveliness
    token. :meth:`put` may be called from any thread."""

    def __init__(self, node: RosNode, topic: str, msgtype: RosType) -> None:
        session = node.session
        self.topic = topic
        self.msgtype = msgtype
        self.key = topic_key(node.domain, topic, msgtype)
        """The data key expression."""
        self.token = entity_token(
            node.domain,
            node.zid,
            node.nid,
            _next_id(node.zid),
            EntityKind.PUBLISHER,
            node.name,
            topic,
            msgtype,
            namespace=node.namespace,
        )
        """The publisher's liveliness token."""
        self.gid = gid(self.token)
        """The publisher's GID (sent in every attachment)."""
        self.sequence_number = 0
        """Sequence number of the last sample put."""
        self._lock = threading.Lock()
        self._publisher = session.declare_publisher(self.key)
        try:
            self._token = session.liveliness().declare_token(self.token)
        except Exception:
            self._publisher.undeclare()
            raise

    def put(self, payload: bytes, timestamp_ns: int | None = None) -> None:
        """Publish one CDR payload with the next sequence number (timestamp: now)."""
        with self._lock:
            self.sequence_number += 1
            attachment = Attachment(
                self.sequence_number, time.time_ns() if timestamp_ns is None else timestamp_ns, self.gid
            ).encode()
            self._publisher.put(payload, attachment=attachment)

    def undeclare(self) -> None:
        """Withdraw the token and the publisher."""
        for entity in (self._token, self._publisher):
            with contextlib.suppress(Exception):
                entity.undeclare()


class RosNode:
    """One ROS 2 node of rmw_zenoh's graph on an open Zenoh session.

    Args:
        session: the Zenoh session (the caller's; it stays open).
        name: node name (a valid ROS name chunk).
        namespace: node namespace (``/`` or ``/a/b``).
        domain: ROS domain id.
    """

    def __init__(self, session: zenoh.Session, name: str, *, namespace: str = "/", domain: int = 0) -> None:
        self.session = session
        self.name = name
        self.namespace = namespace
        self.domain = check_domain(domain)
        self.zid = str(session.info.zid())
        """The session id, as in every token."""
        self.nid = _next_id(self.zid)
        """The node's id within the session."""
        self.token = node_token(self.domain, self.zid, self.nid, name, namespace)
        """The node's liveliness token."""
        self._entities: list[Any] = []
        self._subscriptions: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._entities.append(session.liveliness().declare_token(self.token))

    def publisher(self, topic: str, msgtype: RosType) -> RosPublisher:
        """Declare a publisher of ``topic`` (token and Zenoh publisher)."""
        publisher = RosPublisher(self, topic, msgtype)
        with self._lock:
            self._entities.append(publisher)
        return publisher

    def subscription(self, topic: str, msgtype: RosType) -> str:
        """Declare (once) the liveliness token of a subscription to ``topic``; returns the token. The data
        subscriber itself is the caller's (one wildcard subscriber may serve many topics)."""
        with self._lock:
            known = self._subscriptions.get((topic, msgtype.hash))
            if known is not None or self._closed:
                return known[0] if known else ""
            token = entity_token(
                self.domain,
                self.zid,
                self.nid,
                _next_id(self.zid),
                EntityKind.SUBSCRIPTION,
                self.name,
                topic,
                msgtype,
                namespace=self.namespace,
            )
            self._subscriptions[(topic, msgtype.hash)] = (
                token,
                self.session.liveliness().declare_token(token),
            )
            return token

    def close(self) -> None:
        """Withdraw every token and publisher of the node. Idempotent."""
        with self._lock:
            self._closed = True
            entities = [*self._entities, *(e for _, e in self._subscriptions.values())]
            self._entities.clear()
            self._subscriptions.clear()
        for entity in reversed(entities):
            with contextlib.suppress(Exception):
                entity.undeclare()
