"""One Zenoh session for the agents of one process: one subscriber per key expression for all of them.

An in-process swarm (:class:`sim_harness.swarm.Swarm` with ``share_session``,
:class:`sim_harness.log_swarm.LogSwarm`) hands one :class:`SharedSession` to its agents as their
:class:`agent.node.SessionBus`. A robot runs one agent and never needs it.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from agent.node import Agent, Receiver


def _fan_out(receivers: tuple[Receiver, ...], key: str, payload: bytes) -> list[Agent]:
    """Hand a sample to every receiver but its publisher; returns the agents whose loop must be woken."""
    return [r.agent for r in receivers if key != r.own_key and r.enqueue(key, payload)]


class SharedSession:
    """A Zenoh session shared by the agents of one process, with one subscriber per key expression for all.

    A :class:`agent.node.SessionBus`: pass it as ``Agent(session=...)``. A sample from another session on a
    key expression the agents subscribed to is taken from Zenoh once and handed to every agent that
    subscribed to it; the loop is woken once per sample for all the agents that were idle. The agents publish
    with ``Locality.REMOTE`` and hand each payload to :meth:`deliver`, which puts it into the inboxes of the
    other agents here that subscribed to its key. No agent is handed the messages of its own key. The
    caller owns the session and closes it after the agents.

    Args:
        session: the open session.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._lock = threading.Lock()
        self._routes: dict[str, tuple[Any, tuple[Receiver, ...]]] = {}
        self._matching: dict[str, tuple[str, ...]] = {}
        """Concrete key -> the subscribed key expressions it matches (cleared on every change)."""

    def subscribe(self, key_expr: str, receiver: Receiver) -> Callable[[], None]:
        """Hand ``receiver`` the samples on ``key_expr``; returns the function that ends it."""
        with self._lock:
            route = self._routes.get(key_expr)
            if route is None:
                subscriber = self.session.declare_subscriber(key_expr, self._dispatcher(key_expr))
                route = (subscriber, ())
            self._routes[key_expr] = (route[0], (*route[1], receiver))
            self._matching = {}

        def unsubscribe() -> None:
            with self._lock:
                route = self._routes.get(key_expr)
                if route is None or receiver not in route[1]:
                    return
                self._matching = {}
                rest = tuple(r for r in route[1] if r is not receiver)
                if rest:
                    self._routes[key_expr] = (route[0], rest)
                    return
                del self._routes[key_expr]
            with contextlib.suppress(Exception):
                route[0].undeclare()

        return unsubscribe

    def deliver(self, key: str, payload: bytes) -> None:
        """Hand a payload published on ``key`` by an agent here to the other agents here subscribed to it
        (call on the agents' event loop)."""
        routes = self._routes
        matching = self._matching.get(key)
        if matching is None:
            concrete = zenoh.KeyExpr(key)
            matching = tuple(k for k in list(routes) if zenoh.KeyExpr(k).intersects(concrete))
            self._matching[key] = matching
        woken: list[Agent] = []
        for key_expr in matching:
            route = routes.get(key_expr)
            if route is not None:
                woken += _fan_out(route[1], key, payload)
        if not woken:
            return
        try:
            current = asyncio.get_running_loop()
        except RuntimeError:
            current = None
        here = [a for a in woken if a.event_loop is current]
        _set_ready(here)
        if len(here) < len(woken):
            _wake_all([a for a in woken if a.event_loop is not current])

    def _dispatcher(self, key_expr: str) -> Callable[[zenoh.Sample], None]:
        routes = self._routes

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            route = routes.get(key_expr)
            if route is None:
                return
            woken = _fan_out(route[1], str(sample.key_expr), sample.payload.to_bytes())
            if woken:
                _wake_all(woken)

        return on_sample


def _wake_all(agents: list[Agent]) -> None:
    """Wake the loops of ``agents`` (from a Zenoh thread): one call per loop."""
    by_loop: dict[asyncio.AbstractEventLoop, list[Agent]] = {}
    for agent in agents:
        loop = agent.event_loop
        if loop is not None:
            by_loop.setdefault(loop, []).append(agent)
    for loop, group in by_loop.items():
        try:
            loop.call_soon_threadsafe(_set_ready, group)
        except RuntimeError:  # the loop closed in between
            for agent in group:
                agent.wake_failed()


def _set_ready(agents: list[Agent]) -> None:
    for agent in agents:
        agent.inbox_filled()
