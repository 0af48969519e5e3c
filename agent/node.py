"""The agent's asyncio + Zenoh shell around :class:`agent.core.AgentCore`.

One :class:`Agent` per robot. As an async context manager it opens a Zenoh session and declares:

- subscribers on every node's ranges and ballots (``<prefix>/<swarm>/*/ranges``, ``.../*/ballot``),
- a liveliness token ``.../<node>/alive`` and a liveliness subscriber with history (PUT = join,
  DELETE = leave),
- a queryable on ``.../<node>/state`` answering with the encoded :class:`protocol.messages.AgentState`,
- publishers for its own ranges and ballots,

and runs three tasks: *ingest* (everything Zenoh delivers, handed over from Zenoh's threads through one
queue), *radio* (own measurements from the :class:`agent.sources.RangeSource`, published as range
reports) and *clock* (calls :meth:`AgentCore.tick` at the core's deadlines and performs the actions).

Zenoh callbacks never do work: each only checks that the loop is open and calls
``loop.call_soon_threadsafe`` with the raw bytes. Decoding, validation and estimation happen in the core,
on the event loop; queries are answered from the loop too, with a fresh state. Leaving the context (or
:meth:`Agent.close`) cancels the tasks, undeclares everything and closes the session in a ``finally``, so no
session outlives its agent.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
from collections.abc import Callable
from typing import Any

import zenoh

from agent.core import (
    AgentConfig,
    AgentCore,
    EstimateFn,
    FrameDone,
    PublishBallot,
    PublishRanges,
    VerdictReached,
)
from agent.sources import Clock, RangeSource, WallClock
from agent.zenoh_config import ZenohOptions, build_config, close_session, open_session
from protocol.codec import encode
from protocol.errors import ProtocolError
from protocol.keys import SwarmKeys
from protocol.messages import AgentState

log = logging.getLogger(__name__)

_RANGES, _BALLOT, _JOIN, _LEAVE, _QUERY = "ranges", "ballot", "join", "leave", "query"


def _resolve(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


class AgentError(RuntimeError):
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
        queue_size: most received messages waiting for the ingest task; beyond it new ones are dropped and
            counted as ``rx.overflow``.
        estimator: estimation function handed to the core (e.g. a shared
            :class:`agent.core.SharedEstimates` for agents in one process).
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
        estimator: EstimateFn | None = None,
    ) -> None:
        if not 0.0 <= drop_probability <= 1.0:
            raise ValueError(f"drop_probability must be in [0, 1], got {drop_probability!r}")
        self.node = node_id
        self.keys = SwarmKeys(swarm, keys_prefix)
        self.source = source
        self.clock: Clock = clock if clock is not None else WallClock()
        self.config = config if config is not None else AgentConfig()
        self._zenoh_config = zenoh_config
        self.core = AgentCore(node_id, self.config, self.clock.now(), keys=self.keys, estimator=estimator)
        self.drop_probability = drop_probability
        self._rng = random.Random(seed)
        self.on_frame = on_frame
        self.on_verdict = on_verdict
        self._queue_size = queue_size
        self.session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._pub_ranges: zenoh.Publisher | None = None
        self._pub_ballot: zenoh.Publisher | None = None
        self._queue: asyncio.Queue[tuple[str, str, Any]] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task] = set()
        self._wakeup: asyncio.Future | None = None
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
            AgentError: the session could not be opened or an entity not declared (nothing is left open).
        """
        if self.session is not None:
            raise AgentError(f"agent {self.node} is already started")
        self._loop = asyncio.get_running_loop()
        self._queue = asyncio.Queue()
        cfg = self._zenoh_config
        if not isinstance(cfg, zenoh.Config):
            cfg = build_config(cfg)
        try:
            self.session = await asyncio.to_thread(open_session, cfg)
        except Exception as exc:
            raise AgentError(f"agent {self.node}: cannot open a Zenoh session: {exc}") from exc
        try:
            self._declare()
        except Exception as exc:
            await self.close()
            raise AgentError(f"agent {self.node}: cannot declare Zenoh entities: {exc}") from exc
        for name, coro in (("ingest", self._ingest()), ("radio", self._radio()), ("clock", self._clock())):
            task = asyncio.create_task(coro, name=f"agent-{self.node}-{name}")
            self._tasks.add(task)
            task.add_done_callback(self._task_done)

    def _declare(self) -> None:
        s = self.session
        assert s is not None
        keys = self.keys
        self._entities.append(s.declare_subscriber(keys.all_ranges(), self._sample_handler(_RANGES)))
        self._entities.append(s.declare_subscriber(keys.all_ballots(), self._sample_handler(_BALLOT)))
        self._entities.append(s.declare_queryable(keys.state(self.node), self._on_query))
        self._entities.append(
            s.liveliness().declare_subscriber(keys.all_alive(), self._on_liveliness, history=True)
        )
        self._pub_ranges = s.declare_publisher(keys.ranges(self.node))
        self._pub_ballot = s.declare_publisher(keys.ballot(self.node))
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
        with contextlib.suppress(Exception):
            self.source.close()
        session, self.session = self.session, None
        try:
            for entity in reversed(self._entities):
                with contextlib.suppress(Exception):
                    entity.undeclare()
        finally:
            self._entities.clear()
            if session is not None:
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

    def _hand_off(self, item: tuple[str, str, Any]) -> None:
        loop = self._loop
        if loop is None or self._closing or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # the loop closed between the check and the call
            loop.call_soon_threadsafe(self._offer, item)

    def _offer(self, item: tuple[str, str, Any]) -> None:
        queue = self._queue
        if queue is None:
            return
        if queue.qsize() >= self._queue_size:
            self.core.count("rx.overflow")
            return
        queue.put_nowait(item)

    def _sample_handler(self, kind: str) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            self._hand_off((kind, str(sample.key_expr), sample.payload.to_bytes()))

        return on_sample

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        kind = _JOIN if sample.kind == zenoh.SampleKind.PUT else _LEAVE
        self._hand_off((kind, str(sample.key_expr), None))

    def _on_query(self, query: zenoh.Query) -> None:
        self._hand_off((_QUERY, str(query.key_expr), query))

    # -- tasks ------------------------------------------------------------------------------------------

    async def _ingest(self) -> None:
        queue = self._queue
        assert queue is not None
        core = self.core
        while True:
            kind, key, payload = await queue.get()
            now = self.clock.now()
            if kind == _RANGES:
                if self.drop_probability and self._rng.random() < self.drop_probability:
                    core.count("transport.dropped")
                    continue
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
                self._answer(payload, now)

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
            action = self.core.on_own_measurements(batch, self.clock.now())
            if action is not None:
                self._perform(action)

    async def _clock(self) -> None:
        core, clock = self.core, self.clock
        loop = asyncio.get_running_loop()
        while True:
            delay = core.next_deadline() - clock.now()
            if delay > 0:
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
            for action in core.tick(clock.now()):
                self._perform(action)

    def _wake(self) -> None:
        if self._wakeup is not None:
            _resolve(self._wakeup)

    def _perform(self, action: Any) -> None:
        if isinstance(action, PublishRanges):
            self._put(self._pub_ranges, action.payload)
        elif isinstance(action, PublishBallot):
            self._put(self._pub_ballot, action.payload)
        elif isinstance(action, FrameDone):
            if self.on_frame is not None:
                self._call(self.on_frame, action)
        elif isinstance(action, VerdictReached) and self.on_verdict is not None:
            self._call(self.on_verdict, action)

    def _put(self, publisher: zenoh.Publisher | None, payload: bytes) -> None:
        if publisher is None or self._closing:
            return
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
