"""The agent's asyncio + Zenoh shell around :class:`agent.core.AgentCore`.

One :class:`Agent` per robot. As an async context manager it opens a Zenoh session and declares:

- subscribers on every node's ranges and ballots (``<prefix>/<swarm>/*/ranges``, ``.../*/ballot``),
- a liveliness token ``.../<node>/alive`` and a liveliness subscriber with history (PUT = join,
  DELETE = leave),
- a queryable on ``.../<node>/state`` answering with the encoded :class:`protocol.messages.AgentState`,
- publishers for its own ranges and ballots,

and runs three tasks: *ingest* (everything Zenoh delivers, handed over from Zenoh's threads through one
inbox), *radio* (own measurements from the :class:`agent.sources.RangeSource`, published as range
reports) and *clock* (calls :meth:`AgentCore.tick` at the core's deadlines and performs the actions).

Zenoh callbacks never do work: each only appends the raw bytes (or the query) and the arrival time to a
thread-safe inbox and, when no wake-up of the loop is pending yet, schedules one with
``loop.call_soon_threadsafe``: a burst of samples costs one wake-up of the loop, not one per sample. The
ingest task then takes everything waiting in the inbox. Decoding, validation and estimation happen in the
core, on the event loop; queries are answered from the loop too, with a fresh state. Leaving the context
(or :meth:`Agent.close`) cancels the tasks, undeclares everything and closes the session in a ``finally``,
so no session outlives its agent.

Messages reach the core in arrival order, each as of its arrival time, interleaved with the core's ticks
in time order (:meth:`Agent._serve`): when the loop is late for a frame (one process running many agents),
what arrived after the period boundary that follows the frame's deadline waits until the frame has run, so
a late frame sees the same round of ranges as a punctual one.

Agents of one process may share a session through a :class:`SessionBus` (the in-process swarm's
:class:`sim_harness.shared_session.SharedSession`). They then subscribe through it, one
Zenoh subscriber per key expression for all of them: a sample from another process crosses from Zenoh
into Python once (one callback thread, one copy of the payload) and joins every agent's inbox with one
wake-up of the loop for all of them. What an agent publishes goes to the other processes through Zenoh
and straight into the inboxes of the other agents of the session, on the event loop: no thread hop
between agents that share a process. An agent is never handed its own messages. The payloads are the
same bytes either way; every agent decodes and validates what it receives as from any other sender.

Publishers are declared with ``allowed_destination=Locality.REMOTE`` (the agent's own subscribers do not
need its own messages: delivering them locally cost a decode each and made every ``put`` wait for this
session's subscriber threads; through a :class:`SessionBus` the agents here get them directly; only a
plain session handed to several agents needs ``Locality.ANY``, and then each agent drops its own messages)
and ``express=True`` (a report or ballot goes out at once instead of waiting in Zenoh's batching queue:
lower latency for the few small messages of each frame).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import random
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any, NamedTuple, Protocol

import zenoh

from agent.core import (
    AgentConfig,
    AgentCore,
    Estimator,
    FrameDone,
    PublishBallot,
    PublishRanges,
    VerdictReached,
)
from agent.errors import AgentError
from agent.outputs import FrameOutput, FrameSink
from agent.sources import Clock, RangeSource, WallClock
from agent.tracker import EstimateCall
from agent.zenoh_config import ZenohOptions, build_config, close_session, open_session
from protocol.codec import encode
from protocol.errors import ProtocolError
from protocol.keys import SwarmKeys
from protocol.messages import AgentState
from protocol.signing import Sealer, Verifier

log = logging.getLogger(__name__)

_RANGES, _BALLOT, _JOIN, _LEAVE, _QUERY = "ranges", "ballot", "join", "leave", "query"

_PUBLISHER_OPTIONS: dict[str, Any] = {"allowed_destination": zenoh.Locality.REMOTE, "express": True}
"""How the agent's publishers are declared (see the module docstring)."""


@contextlib.contextmanager
def frozen_heap() -> Iterator[None]:
    """Keep every object alive now out of the garbage collector's scans while the block runs
    (:func:`gc.freeze`; released at the end).

    What is set up before a run (modules, the world, the agents, their sessions) is never garbage, yet each
    full collection scans it all; in a process of many agents that costs frames (README, Measured).
    """
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class EstimatePrefetcher(Protocol):
    """Computes the estimates of prepared frames elsewhere, into the agent's estimator (an in-process
    swarm's worker pool: :class:`sim_harness.estimate_pool.EstimatePool`)."""

    def prefetch(self, call: EstimateCall) -> asyncio.Future | None:
        """Start computing ``call``; the future to wait for, or None when its result is already held by the
        estimator (or cannot be computed elsewhere: the frame then runs on the loop)."""
        ...


def _resolve(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


class Receiver(NamedTuple):
    """One agent's subscription through a :class:`SessionBus`."""

    own_key: str
    """The agent's own key on this channel: samples on it are not handed to it."""
    enqueue: Callable[[str, bytes], bool]
    """Adds a sample to the agent's inbox; True when the agent's loop must be woken for it."""
    agent: Agent
    """The agent (whose loop is woken: :attr:`Agent.event_loop`, :meth:`Agent.inbox_filled`)."""


class SessionBus(Protocol):
    """A Zenoh session shared by the agents of one process, with one subscription per key expression for
    all of them (the in-process swarm's :class:`sim_harness.shared_session.SharedSession`). An agent given
    one subscribes through it and hands it every payload it publishes."""

    session: zenoh.Session
    """The open session under the bus (publishers, the queryable and liveliness are declared on it)."""

    def subscribe(self, key_expr: str, receiver: Receiver) -> Callable[[], None]:
        """Hand ``receiver`` the samples on ``key_expr``; returns the function that ends it."""
        ...

    def deliver(self, key: str, payload: bytes) -> None:
        """Hand a payload published on ``key`` by an agent here to the other agents here subscribed to it."""
        ...


class _Undeclare:
    """A declared entity whose ``undeclare`` is a given function."""

    def __init__(self, undeclare: Callable[[], None]) -> None:
        self.undeclare = undeclare


class AgentRunError(AgentError, RuntimeError):
    """The agent could not start (Zenoh session, declarations)."""


class Agent:
    """One robot's agent: an :class:`AgentCore` wired to Zenoh, a range source and a clock.

    Args:
        node_id: this robot's node id.
        swarm: swarm name.
        source: where this robot's own measurements come from (closed with the agent).
        zenoh_config: a ready :class:`zenoh.Config`, or :class:`ZenohOptions` to build one (default options
            when None: peer, loopback, no multicast).
        config: agent parameters.
        keys_prefix: leading key chunks (``uwb``; tests use a unique prefix each).
        clock: shared time base (default wall clock).
        drop_probability: share of received range reports dropped at the transport edge, for loss tests.
        seed: seed of the loss injection.
        on_frame: called with ``(agent, FrameDone)`` after each frame, on the event loop.
        on_verdict: called with ``(agent, VerdictReached)`` after each closed epoch, on the event loop.
        queue_size: most received messages waiting in the inbox for the ingest task; beyond it new ones are
            dropped and counted as ``rx.overflow``.
        estimator: estimation function handed to the core (e.g. a shared
            :class:`sim_harness.shared_estimates.SharedEstimates` for agents in one process).
        session: an open session to use instead of opening one (``zenoh_config`` is then ignored); agents
            of one process share one through a :class:`SessionBus` (their subscriptions shared too). It
            stays open when the agent closes; the agent undeclares only what it declared.
        decoder: payload decoder handed to the core (e.g. a :class:`protocol.codec.DecodeMemo` shared by the
            agents of one process).
        estimate_pool: worker processes that compute the frames' estimates into ``estimator`` (its
            :class:`sim_harness.estimate_pool.EstimatePool`): a due frame is prepared, its estimate asked
            for, and the frame runs once the estimate is held, while messages keep being handled.
        sealer: signs the agent's reports and ballots (:class:`protocol.signing.Sealer`); None: unsigned.
        verifier: verifies every received report and ballot against the swarm's roster
            (:class:`protocol.signing.Verifier`); None: an open swarm. Both are handed to the core.
        outputs: where every frame also goes (:class:`agent.outputs.FrameSink`: ROS 2 topics, a Foxglove
            view), opened once the session is up and closed before it closes. Each frame is handed to them
            as one :class:`agent.outputs.FrameOutput`; they publish it off the event loop.
    """

    def __init__(
        self,
        node_id: str,
        swarm: str,
        *,
        source: RangeSource,
        zenoh_config: zenoh.Config | ZenohOptions | None = None,
        config: AgentConfig | None = None,
        keys_prefix: str = "uwb",
        clock: Clock | None = None,
        drop_probability: float = 0.0,
        seed: int = 0,
        on_frame: Callable[[Agent, FrameDone], None] | None = None,
        on_verdict: Callable[[Agent, VerdictReached], None] | None = None,
        queue_size: int = 4096,
        estimator: Estimator | None = None,
        session: zenoh.Session | SessionBus | None = None,
        decoder: Callable[..., Any] | None = None,
        estimate_pool: EstimatePrefetcher | None = None,
        sealer: Sealer | None = None,
        verifier: Verifier | None = None,
        outputs: Sequence[FrameSink] = (),
    ) -> None:
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {drop_probability!r}")
        self.node = node_id
        self.keys = SwarmKeys(swarm, keys_prefix)
        self.source = source
        self.clock: Clock = clock if clock is not None else WallClock()
        self.config = config if config is not None else AgentConfig()
        self._zenoh_config = zenoh_config
        self._bus: SessionBus | None = session if callable(getattr(session, "deliver", None)) else None
        self._given_session = self._bus.session if self._bus is not None else session
        self.core = AgentCore(
            node_id,
            self.config,
            self.clock.now(),
            keys=self.keys,
            estimator=estimator,
            decoder=decoder,
            sealer=sealer,
            verifier=verifier,
        )
        self._ranges_key, self._ballot_key = self.keys.ranges(node_id), self.keys.ballot(node_id)
        self._own_keys = frozenset((self._ranges_key, self._ballot_key))
        self._sent: deque[bytes] = deque(maxlen=8)
        self.drop_probability = drop_probability
        self._rng = random.Random(seed)
        self.on_frame = on_frame
        self.on_verdict = on_verdict
        self._queue_size = queue_size
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._pub_ranges: zenoh.Publisher | None = None
        self._pub_ballot: zenoh.Publisher | None = None
        self._inbox: deque[tuple[str, str, Any, float]] = deque()
        self._inbox_lock = threading.Lock()
        self._wake_pending = False
        self._overflow = 0
        self._screened: dict[str, int] = {}
        """Payloads dropped on the receiving thread (:meth:`AgentCore.screen`) and not counted yet."""
        self._inbox_ready: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task] = set()
        self._wakeup: asyncio.Future | None = None
        self._pool = estimate_pool
        self._landing: asyncio.Future | None = None
        """The estimate of the prepared frame, on its way from the pool."""
        self._outputs = tuple(outputs)
        self._opened_outputs: list[FrameSink] = []
        self._support: dict[str, tuple[int, int]] = {}
        """The last closed epoch's support per node (for the outputs)."""
        self._voters: frozenset[str] = frozenset()
        """Voters whose ballots counted in the last closed epoch (for the outputs)."""
        self._closing = False
        self.failure: BaseException | None = None
        """The exception that stopped one of the agent's tasks, if any."""

    # -- lifecycle --------------------------------------------------------------------------------------

    async def __aenter__(self) -> Agent:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    @property
    def running(self) -> bool:
        """True between :meth:`start` and :meth:`close` while no task has failed."""
        return self.session is not None and not self._closing and self.failure is None

    async def start(self) -> None:
        """Open the session, declare everything and start the tasks.

        Raises:
            AgentRunError: the session could not be opened or an entity not declared (nothing is left open).
        """
        if self.session is not None:
            raise AgentRunError(f"agent {self.node} is already started")
        self._loop = asyncio.get_running_loop()
        self._inbox_ready = asyncio.Event()
        if self._given_session is not None:
            if self._given_session.is_closed():
                raise AgentRunError(f"agent {self.node}: the session it was given is closed")
            self.session = self._given_session
        else:
            cfg = self._zenoh_config
            if not isinstance(cfg, zenoh.Config):
                cfg = build_config(cfg)
            try:
                self.session = await asyncio.to_thread(open_session, cfg)
            except Exception as exc:
                raise AgentRunError(f"agent {self.node}: cannot open a Zenoh session: {exc}") from exc
        try:
            self._declare()
        except Exception as exc:
            await self.close()
            raise AgentRunError(f"agent {self.node}: cannot declare Zenoh entities: {exc}") from exc
        for sink in self._outputs:
            try:
                sink.open(self)
            except Exception as exc:
                await self.close()
                raise AgentRunError(
                    f"agent {self.node}: cannot open output {type(sink).__name__}: {exc}"
                ) from exc
            self._opened_outputs.append(sink)
        for name, coro in (("ingest", self._ingest()), ("radio", self._radio()), ("clock", self._clock())):
            task = asyncio.create_task(coro, name=f"agent-{self.node}-{name}")
            self._tasks.add(task)
            task.add_done_callback(self._task_done)

    def _declare(self) -> None:
        s = self.session
        assert s is not None
        keys = self.keys
        for kind, key_expr, own in (
            (_RANGES, keys.all_ranges(), self._ranges_key),
            (_BALLOT, keys.all_ballots(), self._ballot_key),
        ):
            if self._bus is not None:
                receiver = Receiver(own, self._enqueuer(kind), self)
                self._entities.append(_Undeclare(self._bus.subscribe(key_expr, receiver)))
            else:
                self._entities.append(s.declare_subscriber(key_expr, self._sample_handler(kind)))
        self._entities.append(s.declare_queryable(keys.state(self.node), self._on_query))
        self._entities.append(
            s.liveliness().declare_subscriber(keys.all_alive(), self._on_liveliness, history=True)
        )
        # The agent's messages only need to leave the process: through a session bus (SessionBus) they are
        # handed to the other agents here directly; a plain session given by the caller also delivers them
        # to the subscribers of the other agents declared on it.
        options = dict(_PUBLISHER_OPTIONS)
        if self._given_session is not None and self._bus is None:
            options["allowed_destination"] = zenoh.Locality.ANY
        self._pub_ranges = s.declare_publisher(self._ranges_key, **options)
        self._pub_ballot = s.declare_publisher(self._ballot_key, **options)
        self._entities += [self._pub_ranges, self._pub_ballot]
        self._entities.append(s.liveliness().declare_token(keys.alive(self.node)))

    async def close(self) -> None:
        """Stop the tasks, undeclare everything and close the session. Idempotent."""
        if self._closing:
            return
        self._closing = True
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.gather(*tasks, return_exceptions=True)
        self._tasks.clear()
        self._drop_inbox()
        with contextlib.suppress(Exception):
            self.source.close()
        sinks, self._opened_outputs = self._opened_outputs, []
        for sink in sinks:  # they publish what is queued on the session, then withdraw what they declared
            try:
                await asyncio.to_thread(sink.close)
            except Exception:
                log.exception("agent %s: closing output %s failed", self.node, type(sink).__name__)
        session, self.session = self.session, None
        try:
            for entity in reversed(self._entities):
                with contextlib.suppress(Exception):
                    entity.undeclare()
        finally:
            self._entities.clear()
            if session is not None and session is not self._given_session:
                await asyncio.to_thread(close_session, session)

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if task.cancelled() or self._closing:
            return
        exc = task.exception()
        if exc is not None:
            self.failure = exc
            log.error("agent %s: task %s failed: %r", self.node, task.get_name(), exc, exc_info=exc)

    # -- Zenoh callbacks (Zenoh threads: hand off only) -------------------------------------------------

    def _hand_off(self, kind: str, key: str, payload: Any) -> None:
        if not self._enqueue(kind, key, payload):
            return
        loop, ready = self._loop, self._inbox_ready
        assert loop is not None and ready is not None
        try:
            loop.call_soon_threadsafe(ready.set)
        except RuntimeError:  # the loop closed between the check and the call
            self._wake_failed()

    def _enqueue(self, kind: str, key: str, payload: Any) -> bool:
        """Add a received item to the inbox; True when the loop must be woken for it (none pending yet).

        In a signed swarm a report or ballot that cannot be a signed envelope (its size and first and last
        bytes: :meth:`AgentCore.screen`) is dropped here, on the receiving thread, and only counted."""
        loop = self._loop
        if loop is None or self._closing or loop.is_closed():
            return False
        if kind in (_RANGES, _BALLOT):
            dropped = self.core.screen(payload)
            if dropped is not None:
                with self._inbox_lock:
                    self._screened[dropped] = self._screened.get(dropped, 0) + 1
                return False
        with self._inbox_lock:
            if len(self._inbox) >= self._queue_size:
                self._overflow += 1
                return False
            self._inbox.append((kind, key, payload, self.clock.now()))
            if self._wake_pending:
                return False
            self._wake_pending = True
            return True

    def _enqueuer(self, kind: str) -> Callable[[str, bytes], bool]:
        def enqueue(key: str, payload: bytes) -> bool:
            return self._enqueue(kind, key, payload)

        return enqueue

    @property
    def event_loop(self) -> asyncio.AbstractEventLoop | None:
        """The loop the agent runs on (None before :meth:`start`), for a :class:`SessionBus` to wake."""
        return self._loop

    def inbox_filled(self) -> None:
        """Tell the ingest task that the inbox holds messages (call on the agent's loop)."""
        if self._inbox_ready is not None:
            self._inbox_ready.set()

    def wake_failed(self) -> None:
        """The agent's loop could not be woken (it closed): what waits in the inbox is dropped."""
        self._wake_failed()

    def _wake_failed(self) -> None:
        with self._inbox_lock:
            self._wake_pending = False

    def _serve(self, until: float | None = None) -> None:
        """Hand the core the waiting messages in arrival order, each as of its arrival, and run the ticks
        that are due.

        When the loop is late for a tick (busy with other agents), messages that arrived after the frame
        period boundary following the tick's deadline are held back until the tick has run: a late frame
        then sees the same round of ranges as a punctual one, not a mix with the next round's, and agents
        holding the same messages still compute the same frame. With ``until``, only ticks due before that
        time are run (the radio's measurements of a round come before the ticks that follow the round,
        however late the radio task runs).
        """
        core = self.core
        period = self.config.period_s
        inbox, lock = self._inbox, self._inbox_lock
        with lock:
            self._wake_pending = False
            overflow, self._overflow = self._overflow, 0
            screened = self._screened
            if screened:
                self._screened = {}
        if overflow:
            core.count("rx.overflow", overflow)
        for name, n in screened.items():
            core.count(name, n)
        due = None
        while not self._closing:
            if due is None:
                due = core.next_deadline()
                boundary = (math.floor(due / period + 1e-9) + 1) * period
            with lock:
                item = inbox.popleft() if inbox and inbox[0][3] < boundary else None
            if item is not None:
                kind, key, payload, arrived = item
                self._receive(kind, key, payload, arrived)
                if kind != _RANGES:  # a ballot or a membership change may move the deadline
                    due = None
                continue
            now = self.clock.now()
            if due > now or (until is not None and due >= until):
                return
            if self._pool is not None and not self._frame_ready(now):
                return  # the clock task runs the tick once the estimate is held
            for action in core.tick(now):
                self._perform(action)
            due = None

    def _frame_ready(self, now: float) -> bool:
        """With an estimate pool: whether the tick due at ``now`` can run. The first time, the frame due is
        prepared and its estimate asked for: False while it is on its way."""
        landing = self._landing
        if landing is not None:
            if not landing.done():
                return False
            self._landing = None
            return True
        assert self._pool is not None
        actions, call = self.core.prepare(now)
        for action in actions:
            self._perform(action)
        if call is None:
            return True
        landing = self._pool.prefetch(call)
        if landing is None:
            return True
        self._landing = landing
        return False

    def _drop_inbox(self) -> None:
        with self._inbox_lock:
            items = list(self._inbox)
            self._inbox.clear()
        for kind, _, payload, _ in items:
            if kind == _QUERY:  # unanswered queries get their final reply now, not at garbage collection
                with contextlib.suppress(Exception):
                    payload.drop()

    def _sample_handler(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            self._hand_off(kind, str(sample.key_expr), sample.payload.to_bytes())

        return on_sample

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        kind = _JOIN if sample.kind == zenoh.SampleKind.PUT else _LEAVE
        self._hand_off(kind, str(sample.key_expr), None)

    def _on_query(self, query: zenoh.Query) -> None:
        self._hand_off(_QUERY, str(query.key_expr), query)

    # -- tasks ------------------------------------------------------------------------------------------

    async def _ingest(self) -> None:
        ready = self._inbox_ready
        assert ready is not None
        while True:
            await ready.wait()
            ready.clear()
            self._serve()

    def _receive(self, kind: str, key: str, payload: Any, now: float) -> None:
        """One message, as of ``now``, the time it arrived."""
        core = self.core
        if self._given_session is not None and key in self._own_keys and payload in self._sent:
            core.count("rx.self")  # its own message, back through a shared session
            return
        if kind == _RANGES:
            if self.drop_probability and self._rng.random() < self.drop_probability:
                core.count("transport.dropped")
                return
            core.on_range_report(payload, key, now)
        elif kind == _BALLOT:
            due = core.next_deadline()
            core.on_ballot(payload, key, now)
            if core.next_deadline() < due:  # the open epoch can close now: wake the clock
                self._wake()
        elif kind in (_JOIN, _LEAVE):
            node = self.keys.node_of(key)
            if node is None:
                core.count("invalid.member_key")
            elif kind == _JOIN:
                core.on_member_joined(node, now)
            else:
                core.on_member_left(node, now)
        elif kind == _QUERY:
            self._answer(payload, self.clock.now())

    def _answer(self, query: zenoh.Query, now: float) -> None:
        try:
            try:
                payload = encode(self.core.state(now))
            except ProtocolError as exc:
                self.core.count("query.failed")
                query.reply_err(f"state cannot be encoded: {exc}")
                return
            query.reply(self.keys.state(self.node), payload)
            self.core.count("query.answered")
        except zenoh.ZError as exc:
            self.core.count("query.failed")
            log.debug("agent %s: query reply failed: %s", self.node, exc)
        finally:
            query.drop()

    async def _radio(self) -> None:
        async for batch in self.source.measurements():
            times = [m.t for m in batch if isinstance(m.t, float | int) and math.isfinite(m.t)]
            if times:
                self._serve(until=max(times))
            action = self.core.on_own_measurements(batch, self.clock.now())
            if action is not None:
                self._perform(action)

    async def _clock(self) -> None:
        core, clock = self.core, self.clock
        loop = asyncio.get_running_loop()
        while True:
            landing = self._landing
            delay = core.next_deadline() - clock.now()
            if landing is not None and not landing.done():
                await asyncio.wait([landing])  # the prepared frame's estimate
            elif delay > 0:
                # sleep until the deadline, or until the ingest task wakes us for an earlier one
                wakeup = loop.create_future()
                timer = loop.call_later(delay, _resolve, wakeup)
                self._wakeup = wakeup
                try:
                    await wakeup
                finally:
                    timer.cancel()
                    self._wakeup = None
            else:
                await asyncio.sleep(0)
            # whatever reached the inbox before the deadline goes into this tick, even when the ingest task
            # has not run yet (a busy loop); what arrived after it, after the tick
            self._serve()

    def _wake(self) -> None:
        if self._wakeup is not None:
            _resolve(self._wakeup)

    def _perform(self, action: Any) -> None:
        if isinstance(action, PublishRanges):
            self._put(self._pub_ranges, self._ranges_key, action.payload)
        elif isinstance(action, PublishBallot):
            self._put(self._pub_ballot, self._ballot_key, action.payload)
        elif isinstance(action, FrameDone):
            if self.on_frame is not None:
                self._call(self.on_frame, action)
            if self._opened_outputs:
                self._emit(action)
        elif isinstance(action, VerdictReached):
            self._support, self._voters = action.verdict.support, action.verdict.counted_voters
            if self.on_verdict is not None:
                self._call(self.on_verdict, action)

    def _emit(self, done: FrameDone) -> None:
        """Hand the frame to the outputs (each only queues it)."""
        estimate = done.estimate
        frame = FrameOutput(
            agent=self.node,
            swarm=self.keys.swarm,
            t=done.t,
            epoch=done.epoch,
            ids=estimate.ids,
            record=done.record,
            estimator_excluded=estimate.excluded,
            support=self._support,
            voters=self._voters,
            compute_ms=done.compute_ms,
        )
        for sink in self._opened_outputs:
            try:
                sink.submit(frame)
            except Exception:
                self.core.count("output.failed")
                log.exception("agent %s: output %s failed", self.node, type(sink).__name__)

    def _put(self, publisher: zenoh.Publisher | None, key: str, payload: bytes) -> None:
        if publisher is None or self._closing:
            return
        if self._bus is not None:
            self._bus.deliver(key, payload)
        elif self._given_session is not None:
            self._sent.append(payload)
        try:
            publisher.put(payload)
        except zenoh.ZError as exc:
            self.core.count("tx.failed")
            log.debug("agent %s: publish failed: %s", self.node, exc)

    def _call(self, callback: Callable[[Agent, Any], None], action: Any) -> None:
        try:
            callback(self, action)
        except Exception:
            self.core.count("callback.failed")
            log.exception("agent %s: callback failed", self.node)

    # -- views ------------------------------------------------------------------------------------------

    def state(self) -> AgentState:
        """The agent's current view (as its queryable answers)."""
        return self.core.state(self.clock.now())

    def peers(self) -> int:
        """Number of Zenoh peers this session is connected to."""
        if self.session is None:
            return 0
        return len(list(self.session.info.peers_zid()))
