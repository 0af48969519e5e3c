"""Recording a run to MCAP (``--record FILE.mcap`` on ``agent`` and ``sim``): the ranges in, the poses and
verdicts out, and the ballots, as ROS 2 messages (CDR, ``ros2msg`` schemas) that ROS 2 tools, Foxglove and
``uwb-swarm replay FILE.mcap`` read.

Topics (``<n>`` a node id):

- ``/uwb/tof/n_<src>/n_<dst>/distance`` — ``sensor_msgs/msg/Range``, one message per measurement, the TIERS
  layout that ``replay`` reads: ``header.stamp`` the measurement's time, ``header.frame_id`` ``uwb_<src>``,
  ``range`` in metres (float32), ``max_range`` :data:`protocol.types.MAX_RANGE_M`.
- ``/uwb_swarm/n_<n>/poses`` — ``geometry_msgs/msg/PoseArray``, agent ``<n>``'s estimate of every frame:
  ``header.frame_id`` ``uwb_swarm/n_<n>`` (that agent's relative frame, metres, z = 0, identity
  orientation); the poses are the placed nodes in natural id order (``1, 2, ..., 10``), as listed by the
  verdict of the same stamp.
- ``/uwb_swarm/n_<n>/verdict`` — ``diagnostic_msgs/msg/DiagnosticArray``, the same frame's verdict: one
  status per node of the frame in natural id order (placed nodes first, in the poses' order, then the
  others), ``hardware_id`` the node id, ``level`` OK, WARN when this agent's estimator excludes it but the
  swarm has not (a suspect), ERROR when the swarm excluded it; values ``x``, ``y`` (when placed),
  ``score``, ``bias`` (an excluded node's fitted range bias, m) and ``links`` (peers of its reported bad
  links, ``;``-separated).
- ``/uwb_swarm/n_<voter>/ballot`` — ``uwb_swarm_msgs/msg/Ballot`` (:data:`BALLOT_MSG`): the nodes a voter
  named for an epoch. A recording agent writes its own ballot for every epoch (also those it did not
  publish because they named the same nodes) and the peers' ballots as they arrived; ``sim`` writes every
  agent's own.

The recorder never works on the caller's time: :class:`McapRecorder` takes values into a queue and a
writer thread serialises (CDR with ``rosbags``) and writes them (the ``mcap`` package). A full queue drops
the newest item and counts it (:attr:`McapRecorder.counters`).
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agent.sources import RangeSource
from protocol.logs import natural_key
from protocol.types import MAX_RANGE_M, RangeMeasurement

if TYPE_CHECKING:
    from agent.core import FrameDone
    from agent.node import Agent

log = logging.getLogger(__name__)

RANGE_TYPE = "sensor_msgs/msg/Range"
POSES_TYPE = "geometry_msgs/msg/PoseArray"
VERDICT_TYPE = "diagnostic_msgs/msg/DiagnosticArray"
BALLOT_TYPE = "uwb_swarm_msgs/msg/Ballot"

BALLOT_MSG = """\
# A voter's ballot for one voting epoch of a uwb-swarm swarm.
std_msgs/Header header   # stamp: the frame that cast it (or its arrival); frame_id: the voter
string voter             # the voting node
int64 epoch              # the voting epoch
string[] suspects        # the nodes it names
float64[] scores         # its anomaly score of each named node (NaN when unknown)
"""
"""Definition of :data:`BALLOT_TYPE` (the ``ros2msg`` schema written into the file)."""


def range_topic(src: str, dst: str) -> str:
    """The topic of ranges measured by ``src`` to ``dst``."""
    return f"/uwb/tof/n_{src}/n_{dst}/distance"


def poses_topic(node: str) -> str:
    """The topic of agent ``node``'s estimated poses."""
    return f"/uwb_swarm/n_{node}/poses"


def verdict_topic(node: str) -> str:
    """The topic of agent ``node``'s verdicts."""
    return f"/uwb_swarm/n_{node}/verdict"


def ballot_topic(voter: str) -> str:
    """The topic of ``voter``'s ballots."""
    return f"/uwb_swarm/n_{voter}/ballot"


def typestore():
    """A ROS 2 type store with the message types of a recording (:data:`BALLOT_TYPE` included)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(BALLOT_MSG, BALLOT_TYPE))
    return store


def _stamp(store, t: float):
    t = float(t) if math.isfinite(t) else 0.0
    sec = math.floor(t)
    nanosec = min(round((t - sec) * 1e9), 999_999_999)
    return store.types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nanosec)


def _nanoseconds(t: float) -> int:
    return max(0, round(t * 1e9)) if math.isfinite(t) else 0


# ------------------------------------------------------------------------------------- messages (pure)


class Messages:
    """Builds the recording's ROS 2 messages from the agents' values (pure; one type store)."""

    def __init__(self, store=None) -> None:
        self.store = store if store is not None else typestore()
        types = self.store.types
        self._header = types["std_msgs/msg/Header"]
        self._range = types[RANGE_TYPE]
        self._pose_array = types[POSES_TYPE]
        self._pose = types["geometry_msgs/msg/Pose"]
        self._point = types["geometry_msgs/msg/Point"]
        self._quaternion = types["geometry_msgs/msg/Quaternion"]
        self._array = types[VERDICT_TYPE]
        self._status = types["diagnostic_msgs/msg/DiagnosticStatus"]
        self._kv = types["diagnostic_msgs/msg/KeyValue"]
        self._ballot = types[BALLOT_TYPE]

    def header(self, t: float, frame_id: str):
        return self._header(stamp=_stamp(self.store, t), frame_id=frame_id)

    def range(self, m: RangeMeasurement):
        """A measurement as ``sensor_msgs/msg/Range``."""
        return self._range(
            header=self.header(m.t, f"uwb_{m.src}"),
            radiation_type=0,
            field_of_view=0.0,
            min_range=0.0,
            max_range=float(MAX_RANGE_M),
            range=float(m.range_m),
        )

    def frame(self, node: str, done: FrameDone) -> tuple[Any, Any]:
        """A frame of agent ``node`` as (``PoseArray``, ``DiagnosticArray``)."""
        record = done.record
        placed = sorted(record.positions, key=natural_key)
        known = set(record.scores) | set(record.excluded) | set(done.estimate.ids)
        others = sorted(known - set(placed), key=natural_key)
        frame_id = f"uwb_swarm/n_{node}"
        header = self.header(done.t, frame_id)
        identity = self._quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        poses = self._pose_array(
            header=header,
            poses=[
                self._pose(
                    position=self._point(x=float(xy[0]), y=float(xy[1]), z=0.0),
                    orientation=identity,
                )
                for xy in (record.positions[n] for n in placed)
            ],
        )
        swarm_excluded = set(record.excluded)
        suspects = set(done.estimate.excluded) - swarm_excluded
        links: dict[str, list[str]] = {}
        for a, b in record.links:
            links.setdefault(a, []).append(b)
            links.setdefault(b, []).append(a)
        statuses = []
        for n in (*placed, *others):
            if n in swarm_excluded:
                level, message = 2, "excluded by the swarm"
            elif n in suspects:
                level, message = 1, "suspected by this agent"
            else:
                level, message = 0, "ok" if n in record.positions else "not placed"
            values = []
            if n in record.positions:
                x, y = record.positions[n][:2]
                values += [("x", f"{x:.4f}"), ("y", f"{y:.4f}")]
            if n in record.scores:
                values.append(("score", f"{record.scores[n]:.6g}"))
            if record.biases and n in record.biases:
                values.append(("bias", f"{record.biases[n]:.4f}"))
            if n in links:
                values.append(("links", ";".join(sorted(links[n], key=natural_key))))
            statuses.append(
                self._status(
                    level=level,
                    name=f"uwb_swarm/n_{n}",
                    message=message,
                    hardware_id=n,
                    values=[self._kv(key=k, value=v) for k, v in values],
                )
            )
        return poses, self._array(header=header, status=statuses)

    def ballot(self, voter: str, epoch: int, t: float, suspects: Sequence[str], scores: Sequence[float]):
        """A ballot as ``uwb_swarm_msgs/msg/Ballot``."""
        return self._ballot(
            header=self.header(t, voter),
            voter=voter,
            epoch=int(epoch),
            suspects=list(suspects),
            scores=np.asarray(scores, dtype=np.float64),
        )


# ------------------------------------------------------------------------------------------- the writer

_STOP = object()


class McapRecorder:
    """Writes a run's messages to an MCAP file from a writer thread.

    Args:
        path: the ``.mcap`` file (its directory is created).
        queue_size: items waiting for the writer before new ones are dropped (and counted).

    Raises:
        OSError: the file cannot be created.
    """

    def __init__(self, path: str | Path, *, queue_size: int = 100_000) -> None:
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = self.path.open("wb")
        self._writer = Writer(self._stream)
        self._writer.start(profile="ros2", library="uwb-swarm")
        self._messages = Messages()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: Counter[int] = Counter()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._last_epoch: dict[str, int] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="mcap-recorder", daemon=True)
        self._thread.start()

    @property
    def counters(self) -> dict[str, int]:
        """Messages written by kind (``ranges``, ``frames``, ``ballots``), ``dropped``, ``invalid``
        (undecodable received payloads), ``errors`` (a copy)."""
        with self._lock:
            return dict(self._counters)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    # -- taking values in (any thread; never blocks) ----------------------------------------------------

    def _put(self, item: tuple) -> None:
        if self._closed:
            return
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self._count("dropped")

    def ranges(self, measurements: Iterable[RangeMeasurement]) -> None:
        """Record measurements (ranges in)."""
        batch = tuple(measurements)
        if batch:
            self._put(("ranges", batch))

    def frame(self, node: str, done: FrameDone) -> None:
        """Record agent ``node``'s frame: its poses and verdict."""
        self._put(("frame", node, done))

    def ballot(
        self, voter: str, epoch: int, t: float, suspects: Sequence[str], scores: Sequence[float] = ()
    ) -> None:
        """Record a ballot (``scores`` NaN when not given)."""
        scores = tuple(scores) if scores else (math.nan,) * len(suspects)
        self._put(("ballot", voter, int(epoch), float(t), tuple(suspects), scores))

    def payload(self, kind: str, payload: bytes, t: float) -> None:
        """Record a received wire message (a range report or a ballot, decoded by the writer thread)."""
        self._put(("payload", kind, bytes(payload), float(t)))

    def agent_frame(self, agent: Agent, done: FrameDone) -> None:
        """Record an agent's frame and, at the first frame of an epoch, the ballot it cast for it (from its
        tally; scores from the frame)."""
        self.frame(agent.node, done)
        if self._last_epoch.get(agent.node) == done.epoch:
            return
        self._last_epoch[agent.node] = done.epoch
        names = agent.core.tally.ballots(done.epoch).get(agent.node)
        if names is None:
            return
        scores = [done.record.scores.get(n, math.nan) for n in names]
        self.ballot(agent.node, done.epoch, done.t, names, scores)

    # -- the writer thread ------------------------------------------------------------------------------

    def _channel(self, topic: str, msgtype: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            schema = self._schemas.get(msgtype)
            if schema is None:
                text, _ = self._messages.store.generate_msgdef(msgtype, ros_version=2)
                schema = self._writer.register_schema(name=msgtype, encoding="ros2msg", data=text.encode())
                self._schemas[msgtype] = schema
            channel = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema)
            self._channels[topic] = channel
        return channel

    def _write(self, topic: str, msgtype: str, msg: Any, t: float) -> None:
        channel = self._channel(topic, msgtype)
        data = bytes(self._messages.store.serialize_cdr(msg, msgtype))
        stamp = _nanoseconds(t)
        self._writer.add_message(
            channel, log_time=stamp, data=data, publish_time=stamp, sequence=self._sequence[channel]
        )
        self._sequence[channel] += 1

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        messages = self._messages
        if kind == "ranges":
            for m in item[1]:
                self._write(range_topic(m.src, m.dst), RANGE_TYPE, messages.range(m), m.t)
            self._count("ranges", len(item[1]))
        elif kind == "frame":
            _, node, done = item
            poses, verdict = messages.frame(node, done)
            self._write(poses_topic(node), POSES_TYPE, poses, done.t)
            self._write(verdict_topic(node), VERDICT_TYPE, verdict, done.t)
            self._count("frames")
        elif kind == "ballot":
            _, voter, epoch, t, suspects, scores = item
            msg = messages.ballot(voter, epoch, t, suspects, scores)
            self._write(ballot_topic(voter), BALLOT_TYPE, msg, t)
            self._count("ballots")
        elif kind == "payload":
            self._received(item[1], item[2], item[3])

    def _received(self, kind: str, payload: bytes, t: float) -> None:
        from protocol.codec import decode
        from protocol.errors import ProtocolError
        from protocol.messages import Ballot, RangeReport

        try:
            message = decode(payload)
        except ProtocolError:
            self._count("invalid")
            return
        if kind == "ranges" and isinstance(message, RangeReport):
            self._handle(("ranges", message.to_range_measurements()))
        elif kind == "ballot" and isinstance(message, Ballot):
            names = [s.node for s in message.suspects]
            scores = [s.score for s in message.suspects]
            self._handle(("ballot", message.voter, message.epoch, t, names, scores))
        else:
            self._count("invalid")

    def _run(self) -> None:
        failed = False
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if failed:
                continue
            try:
                self._handle(item)
            except Exception:  # a full disk or a value the serializer rejects: stop writing, keep the agent
                failed = True
                self._count("errors")
                log.exception("recording to %s failed; nothing more is written", self.path)

    def close(self) -> dict[str, int]:
        """Write what is queued, finish the file and return :attr:`counters`. Idempotent."""
        if not self._closed:
            self._closed = True
            self._queue.put(_STOP)
            self._thread.join()
            try:
                self._writer.finish()
            except Exception:
                self._count("errors")
                log.exception("cannot finish %s", self.path)
            finally:
                self._stream.close()
        return self.counters

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------ shell adapters


class RecordedSource(RangeSource):
    """A :class:`agent.sources.RangeSource` whose batches are also recorded (an agent's own ranges in)."""

    def __init__(self, source: RangeSource, record: Callable[[Iterable[RangeMeasurement]], None]) -> None:
        self.source = source
        self._record = record

    async def measurements(self):
        async for batch in self.source.measurements():
            self._record(batch)
            yield batch

    def close(self) -> None:
        self.source.close()

    def __getattr__(self, name: str) -> Any:  # counters, spec, node of the wrapped source
        return getattr(self.source, name)


def subscribe_received(session, keys, recorder: McapRecorder, clock) -> list[Any]:
    """Record what arrives on ``session`` on every node's ranges and ballot keys (a recording agent's peers;
    its own messages do not come back to its session). Returns the subscribers, to undeclare."""
    import zenoh

    def handler(kind: str):
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                recorder.payload(kind, sample.payload.to_bytes(), clock.now())

        return on_sample

    return [
        session.declare_subscriber(keys.all_ranges(), handler("ranges")),
        session.declare_subscriber(keys.all_ballots(), handler("ballot")),
    ]


class AgentRecording:
    """Record a (not yet started) agent: its own ranges (its source is wrapped), its frames and ballots
    (its ``on_frame``), and, once its session is open, what its peers publish. ``async with agent,
    AgentRecording(agent, recorder):``."""

    def __init__(self, agent: Agent, recorder: McapRecorder) -> None:
        self.agent = agent
        self.recorder = recorder
        self._subscribers: list[Any] = []
        agent.source = RecordedSource(agent.source, recorder.ranges)
        previous = agent.on_frame

        def on_frame(a: Agent, done: FrameDone) -> None:
            recorder.agent_frame(a, done)
            if previous is not None:
                previous(a, done)

        agent.on_frame = on_frame

    async def __aenter__(self) -> AgentRecording:
        agent = self.agent
        if agent.session is not None:
            self._subscribers = subscribe_received(agent.session, agent.keys, self.recorder, agent.clock)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        subscribers, self._subscribers = self._subscribers, []
        for subscriber in subscribers:
            with contextlib.suppress(Exception):
                subscriber.undeclare()


# ------------------------------------------------------------------------------------------ reading back


def read_messages(path: str | Path, topics: Sequence[str] | None = None) -> Iterator[tuple[str, int, Any]]:
    """``(topic, log time in ns, decoded message)`` of a recording, in log-time order (``topics``: only
    those)."""
    from rosbags.highlevel import AnyReader

    with AnyReader([Path(path)], default_typestore=typestore()) as reader:
        connections = [c for c in reader.connections if topics is None or c.topic in topics]
        for connection, stamp, raw in reader.messages(connections=connections):
            yield connection.topic, stamp, reader.deserialize(raw, connection.msgtype)
