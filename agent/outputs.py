"""What an agent hands its outputs every frame, and the thread that publishes it off the event loop.

An :class:`agent.node.Agent` given ``outputs`` (:class:`FrameSink`) builds one :class:`FrameOutput` per
frame from what the frame already holds (its record, the estimator's exclusions, the last verdict's
support) and hands it to every sink with :meth:`FrameSink.submit`, which returns at once. The sinks here
(:class:`agent.ros2.sink.Ros2Sink`, :class:`agent.foxglove.FoxgloveSink`) queue the frame on an
:class:`Offload`: one thread per process that serialises and publishes, in order, while the loop goes on
with the next frame. The queue keeps the newest frames: a consumer that cannot keep up loses old frames
(counted in :attr:`Offload.dropped`), it never holds up the agents.

The agents of an in-process swarm share one :class:`Offload` (:class:`sim_harness.swarm_outputs.OutputSet`).
"""

from __future__ import annotations

import abc
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import Any, Protocol

from agent.errors import AgentError
from protocol.logs import FrameRecord, natural_key

log = logging.getLogger(__name__)


@unique
class NodeStatus(Enum):
    """How an agent sees a node in one frame."""

    OK = "ok"
    """Neither excluded by the swarm nor suspected."""
    SUSPECTED = "suspected"
    """Named by this agent's estimator in the frame, or by a counted ballot of the last closed epoch, but
    not excluded by the swarm."""
    EXCLUDED = "excluded"
    """Excluded by the swarm's vote (as this agent tallied it)."""


Truth = Callable[[], "tuple[Mapping[str, tuple[float, float]], frozenset[str]] | None"]
"""In a simulation: the true positions of the latest round and the nodes faulty then (None before the
first round). Called on the output thread."""


@dataclass(frozen=True, slots=True)
class FrameOutput:
    """One frame of one agent, as its outputs publish it."""

    agent: str
    """The agent's node id."""
    swarm: str
    """Swarm name."""
    t: float
    """Time of the frame (its slot's nominal time), in the agent's time base, seconds."""
    epoch: int
    """Epoch of the frame."""
    ids: tuple[str, ...]
    """The frame's nodes in the estimator's order (:attr:`nodes` gives them in natural order)."""
    record: FrameRecord
    """The frame as a ``frames.jsonl`` record: positions (placed nodes), the swarm's verdict (``excluded``),
    scores, reported links, biases of excluded nodes."""
    estimator_excluded: tuple[str, ...]
    """Nodes the estimator excluded in this frame (the swarm-excluded ones passed to it included)."""
    support: Mapping[str, tuple[int, int]]
    """The last closed epoch's ``(votes, eligible voters)`` per node named or excluded (empty before the
    first close)."""
    compute_ms: float
    """Compute time of the frame, milliseconds."""
    voters: frozenset[str] = frozenset()
    """Voters whose ballots counted in the last closed epoch."""
    wall_ns: int = field(default_factory=time.time_ns)
    """Wall-clock time the output was built, nanoseconds since the Unix epoch."""

    @property
    def nodes(self) -> tuple[str, ...]:
        """The frame's nodes in natural id order (``2`` before ``10``): the order of every per-node list
        the outputs publish."""
        return tuple(sorted(self.ids, key=natural_key))

    def status(self, node: str) -> NodeStatus:
        """How this agent sees ``node`` in this frame."""
        if node in self.record.excluded:
            return NodeStatus.EXCLUDED
        if node in self.estimator_excluded or self.support.get(node, (0, 0))[0] > 0:
            return NodeStatus.SUSPECTED
        return NodeStatus.OK

    def votes(self, node: str) -> tuple[int, int]:
        """``(ballots naming node, voters)`` of the last closed epoch: the tally's support of a node named
        or excluded, else 0 of the counted voters other than the node and the excluded ones."""
        named = self.support.get(node)
        if named is not None:
            return named
        return 0, len(self.voters - {node} - set(self.record.excluded))

    def links_of(self, node: str) -> tuple[tuple[str, str], ...]:
        """Reported links that involve ``node``."""
        return tuple(link for link in self.record.links if node in link)


class OutputError(AgentError, RuntimeError):
    """An output could not be opened (a port in use, a declaration refused)."""


class FrameSink(Protocol):
    """Where an agent's frames go (ROS 2 topics, a Foxglove server)."""

    def open(self, agent: Any) -> None:
        """Start (on the event loop, once the agent's Zenoh session is open: ``agent.session``,
        ``agent.node``, ``agent.keys``). Raises :class:`OutputError`."""
        ...

    def submit(self, frame: FrameOutput) -> None:
        """Take one frame (on the event loop): return at once, publish elsewhere."""
        ...

    def close(self) -> None:
        """Stop (on the event loop, before the agent's session closes). Idempotent."""
        ...


class Offload:
    """One thread that runs queued jobs in order, off the event loop.

    :meth:`put` never blocks: when ``capacity`` jobs are waiting the oldest is dropped (counted in
    :attr:`dropped`). The thread starts with the first job and is a daemon: it never keeps the interpreter
    alive. A job that raises is logged once per kind of error and counted in :attr:`failed`.

    Args:
        capacity: most jobs waiting.
        name: the thread's name.
    """

    def __init__(self, capacity: int = 256, name: str = "uwb-outputs") -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity!r}")
        self.capacity = capacity
        self.name = name
        self._jobs: deque[tuple[Callable[[Any], None], Any]] = deque()
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self._thread: threading.Thread | None = None
        self._logged: set[str] = set()
        self.done = 0
        """Jobs run."""
        self.dropped = 0
        """Jobs dropped because the queue was full."""
        self.failed = 0
        """Jobs that raised."""

    def put(self, job: Callable[[Any], None], arg: Any) -> None:
        """Queue ``job(arg)`` (dropped when the offload is closed)."""
        with self._cond:
            if self._closed:
                return
            if len(self._jobs) >= self.capacity:
                self._jobs.popleft()
                self.dropped += 1
            self._jobs.append((job, arg))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
            self._cond.notify()

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until every queued job has run; False when ``timeout_s`` passed first."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._jobs or self._busy:
                left = deadline - time.monotonic()
                if left <= 0 or self._thread is None:
                    return not (self._jobs or self._busy)
                self._cond.wait(left)
        return True

    def close(self, timeout_s: float = 2.0) -> None:
        """Run what is queued (up to ``timeout_s``), then stop the thread. Idempotent."""
        self.flush(timeout_s)
        with self._cond:
            self._closed = True
            self._jobs.clear()
            self._cond.notify_all()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._jobs and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                job, arg = self._jobs.popleft()
                self._busy = True
            try:
                job(arg)
                self.done += 1
            except Exception as exc:
                self.failed += 1
                kind = f"{getattr(job, '__qualname__', job)}:{type(exc).__name__}"
                if kind not in self._logged:
                    self._logged.add(kind)
                    log.warning("output job %s failed: %r", kind, exc, exc_info=exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
            # Let go of the interpreter lock between jobs: a thread waiting for it (the agents' event loop)
            # gets it now, instead of after the 5 ms switch interval while this thread runs the next job.
            time.sleep(0)


class OffloadedSink(abc.ABC):
    """A :class:`FrameSink` whose frames are handled on an :class:`Offload` thread (:meth:`handle`).

    Args:
        offload: the thread to use (shared by the sinks of a process); None: one of its own, closed with
            the sink.
    """

    def __init__(self, offload: Offload | None = None) -> None:
        self._own_offload = offload is None
        self.offload = offload if offload is not None else Offload()
        self._open = False
        self.frames = 0
        """Frames submitted."""

    def open(self, agent: Any) -> None:
        """Start the sink (see :meth:`start`)."""
        self.start(agent)
        self._open = True

    def submit(self, frame: FrameOutput) -> None:
        """Queue ``frame`` for :meth:`handle`."""
        if self._open:
            self.frames += 1
            self.offload.put(self.handle, frame)

    def close(self) -> None:
        """Publish what is queued, then :meth:`stop`. Idempotent."""
        if not self._open:
            return
        self._open = False
        self.offload.flush()
        try:
            self.stop()
        finally:
            if self._own_offload:
                self.offload.close()

    @abc.abstractmethod
    def start(self, agent: Any) -> None:
        """Declare what the sink publishes on (on the event loop). Raises :class:`OutputError`."""

    @abc.abstractmethod
    def handle(self, frame: FrameOutput) -> None:
        """Publish one frame (on the offload thread)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Undeclare what :meth:`start` declared (on the event loop, after the queued frames ran)."""
