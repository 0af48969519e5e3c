"""Asking running agents for their state over Zenoh (``uwb-swarm query``).

One ``get`` on ``<prefix>/<swarm>/<id>/state`` (or ``.../*/state`` for every agent) with consolidation
off, so replies stream in as the agents answer and two agents never get merged; every reply is decoded
and validated like any other message.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import zenoh

from protocol.codec import decode
from protocol.errors import ProtocolError
from protocol.keys import SwarmKeys
from protocol.logs import natural_key
from protocol.messages import AgentState


@dataclass
class QueryResult:
    """What a state query returned."""

    states: list[AgentState] = field(default_factory=list)
    """Decoded agent states, by node id."""
    errors: list[str] = field(default_factory=list)
    """Replies that were errors or did not decode, as messages."""


def wait_for_peers(session: zenoh.Session, timeout_s: float, settle_s: float = 0.3) -> bool:
    """Wait until the session reaches some peer or router, then until gossip stops adding peers for
    ``settle_s`` (peers answer queries only over a direct link); blocking. False when none is reached."""
    deadline = time.monotonic() + timeout_s
    count = 0
    stable_since = None
    while time.monotonic() < deadline:
        info = session.info
        now_count = len(list(info.peers_zid())) + len(list(info.routers_zid()))
        if now_count != count:
            count, stable_since = now_count, time.monotonic()
        elif count and time.monotonic() - stable_since >= settle_s:
            return True
        time.sleep(0.01)
    return count > 0


def query_states(
    session: zenoh.Session, keys: SwarmKeys, node: str | None = None, timeout_s: float = 2.0
) -> QueryResult:
    """Query one agent (``node``) or every agent of the swarm; blocking until the replies are in."""
    selector = keys.state(node) if node is not None else keys.all_states()
    result = QueryResult()
    replies = session.get(selector, consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout_s)
    for reply in replies:
        if reply.ok is None:
            result.errors.append(f"error reply: {reply.err.payload.to_string()}")
            continue
        key = str(reply.ok.key_expr)
        try:
            state = decode(reply.ok.payload.to_bytes(), AgentState)
        except ProtocolError as exc:
            result.errors.append(f"{key}: {exc}")
            continue
        if keys.node_of(key) != state.node:
            result.errors.append(f"{key}: reply names node {state.node!r}")
            continue
        result.states.append(state)
    result.states.sort(key=lambda s: natural_key(s.node))
    return result


def state_to_dict(state: AgentState) -> dict:
    """A JSON-ready dict of one agent's state."""
    return {
        "node": state.node,
        "t": state.t,
        "epoch": state.epoch,
        "members": list(state.members),
        "excluded": list(state.excluded),
        "positions": {k: list(v) for k, v in state.positions.items()},
        "scores": state.scores,
        "ballots": {k: list(v) for k, v in state.ballots.items()},
        "counters": state.counters,
        "frame_ms": state.frame_ms,
    }


def format_json(states: Sequence[AgentState]) -> str:
    """A JSON list, one object per agent."""
    return json.dumps([state_to_dict(s) for s in states], indent=2, sort_keys=True)


def format_table(states: Sequence[AgentState]) -> str:
    """One line per agent: members, verdict, frames, compute time, rejected messages."""
    header = (
        f"{'node':>6} {'epoch':>10} {'members':>7} {'excluded':>10} {'placed':>6} {'frames':>7} "
        f"{'missed':>6} {'med ms':>6} {'p99 ms':>6} {'rejected':>8}"
    )
    lines = [header]
    for s in states:
        c = s.counters
        rejected = sum(v for k, v in c.items() if k.startswith("invalid."))
        lines.append(
            f"{s.node:>6} {s.epoch:>10} {len(s.members):>7} {','.join(s.excluded) or '-':>10} "
            f"{len(s.positions):>6} {c.get('frames', 0):>7} {c.get('frames.missed', 0):>6} "
            f"{s.frame_ms.get('median', 0.0):>6.1f} {s.frame_ms.get('p99', 0.0):>6.1f} {rejected:>8}"
        )
    return "\n".join(lines)
