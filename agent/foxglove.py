"""A live view of an agent's swarm in Foxglove (``--foxglove [HOST:PORT]`` on ``agent``, ``sim``, ``demo``).

:class:`FoxgloveSink` serves the Foxglove WebSocket protocol with ``foxglove-sdk`` and publishes, for every
frame of one agent (in ``sim`` and ``demo``: the reference agent):

- ``/uwb/scene`` (``foxglove.SceneUpdate``): the swarm seen from above in frame ``uwb``: a sphere and a
  label per node, blue when fine, orange when suspected, **red when excluded by the swarm**; every link the
  estimator reported (non-line-of-sight) as a **dashed** line; in a simulation also the true positions
  (small grey spheres, each joined to its estimate by a thin line), the estimate turned, moved and, when
  needed, mirrored onto them (rigid alignment on the nodes neither excluded nor faulty).
- ``/uwb/score/n_<id>`` (JSON, one topic per node): ``score`` (the node's anomaly score), ``status``
  (``ok``, ``suspected``, ``excluded``), ``excluded`` (0 or 1), ``votes`` and ``voters`` of the last closed
  epoch, ``x``, ``y`` and, in a simulation, ``error_m`` against the truth and ``faulty`` (0 or 1): plot
  ``/uwb/score/n_3.score`` in a Plot panel.
- ``/uwb/verdict`` (JSON): the frame's time, epoch, the swarm's exclusions, the suspects, the reported
  links and, in a simulation, the nodes faulty then.

Open Foxglove (the desktop app or app.foxglove.dev), choose *Open connection*, *Foxglove WebSocket*, and
enter ``ws://HOST:PORT`` (default ``ws://127.0.0.1:8765``); add a 3D panel (its 2D view, display frame
``uwb``) and a Plot panel. Building and logging the messages happens on the output thread
(:class:`agent.outputs.Offload`); ``foxglove-sdk`` sends them from its own threads.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.errors import AgentError
from agent.outputs import FrameOutput, NodeStatus, Offload, OffloadedSink, OutputError, Truth

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
"""Foxglove's usual WebSocket port."""

SCENE_TOPIC = "/uwb/scene"
VERDICT_TOPIC = "/uwb/verdict"
SCORE_TOPIC = "/uwb/score/n_{node}"
FRAME_ID = "uwb"
"""Frame of every scene entity (choose it as the 3D panel's display frame)."""

COLORS: dict[NodeStatus | str, tuple[float, float, float, float]] = {
    NodeStatus.OK: (0.20, 0.55, 1.00, 1.0),
    NodeStatus.SUSPECTED: (1.00, 0.60, 0.00, 1.0),
    NodeStatus.EXCLUDED: (0.90, 0.10, 0.10, 1.0),
    "truth": (0.60, 0.60, 0.60, 0.8),
    "link": (0.95, 0.75, 0.10, 1.0),
    "label": (1.0, 1.0, 1.0, 1.0),
}
"""RGBA colours of the scene."""

NODE_SIZE_M = 0.35
TRUTH_SIZE_M = 0.18
DASH_M, GAP_M = 0.15, 0.10
"""Dash and gap lengths of a reported link."""

SCORE_SCHEMA = {
    "type": "object",
    "title": "uwb node score",
    "properties": {
        "t": {"type": "number", "description": "frame time, s (the agent's clock)"},
        "score": {"type": "number", "description": "anomaly score (higher is more suspicious)"},
        "status": {"type": "string", "enum": [s.value for s in NodeStatus]},
        "excluded": {"type": "integer", "description": "1 when excluded by the swarm"},
        "votes": {"type": "integer", "description": "ballots naming the node in the last closed epoch"},
        "voters": {"type": "integer", "description": "eligible voters of the last closed epoch"},
        "x": {"type": "number"},
        "y": {"type": "number"},
        "error_m": {"type": "number", "description": "distance to the true position (simulation)"},
        "faulty": {"type": "integer", "description": "1 when the node is faulty now (simulation)"},
    },
}
VERDICT_SCHEMA = {
    "type": "object",
    "title": "uwb swarm verdict",
    "properties": {
        "t": {"type": "number"},
        "agent": {"type": "string"},
        "epoch": {"type": "integer"},
        "excluded": {"type": "array", "items": {"type": "string"}},
        "suspected": {"type": "array", "items": {"type": "string"}},
        "links": {"type": "array", "items": {"type": "array", "items": {"type": "string"}}},
        "faulty": {"type": "array", "items": {"type": "string"}},
    },
}


class FoxgloveError(AgentError, ValueError):
    """A bad ``HOST:PORT``."""


@dataclass(frozen=True)
class FoxgloveAddress:
    """Where the Foxglove WebSocket server listens."""

    host: str = DEFAULT_HOST
    """Interface to bind (``0.0.0.0`` for every interface)."""
    port: int = DEFAULT_PORT
    """TCP port (0: any free port)."""

    @classmethod
    def parse(cls, text: str) -> FoxgloveAddress:
        """``HOST:PORT``, ``HOST``, ``:PORT`` or ``PORT``.

        Raises:
            FoxgloveError: not of that form, or a port outside 0-65535.
        """
        text = text.strip()
        host, sep, port_text = text.rpartition(":")
        if not sep:
            host, port_text = (text, "") if not text.isdigit() else ("", text)
        try:
            port = int(port_text) if port_text else DEFAULT_PORT
        except ValueError as exc:
            raise FoxgloveError(f"expected HOST:PORT for --foxglove, got {text!r}") from exc
        if not 0 <= port <= 65535 or (host and not all(c.isalnum() or c in ".-_[]:" for c in host)):
            raise FoxgloveError(f"expected HOST:PORT with a port in 0-65535 for --foxglove, got {text!r}")
        return cls(host or DEFAULT_HOST, port)

    def url(self, port: int | None = None) -> str:
        """``ws://host:port`` (with the port actually bound, when given)."""
        return f"ws://{self.host}:{self.port if port is None else port}"


# ------------------------------------------------------------------------------------- the view (pure)


@dataclass(frozen=True)
class NodeView:
    """One node as the scene shows it."""

    node: str
    """Node id."""
    xy: tuple[float, float] | None
    """Shown position (None: not placed)."""
    status: NodeStatus
    """OK, suspected or excluded."""
    truth: tuple[float, float] | None = None
    """True position (simulation)."""


@dataclass(frozen=True)
class SceneView:
    """What one frame's scene shows."""

    nodes: tuple[NodeView, ...]
    """Every node of the frame, in natural id order."""
    links: tuple[tuple[str, str], ...]
    """Reported links, drawn dashed between the two nodes."""
    faulty: frozenset[str] = frozenset()
    """Nodes faulty at the time of the truth shown (simulation)."""

    def position(self, node: str) -> tuple[float, float] | None:
        """The shown position of ``node``."""
        return next((v.xy for v in self.nodes if v.node == node), None)


def _rigid(est: np.ndarray, tru: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (or reflection) and translation taking ``est`` (K, 2) onto ``tru`` (K, 2) in least squares."""
    from agent.estimation import align_rigid

    return align_rigid(est, tru)


def scene_view(
    frame: FrameOutput,
    truth: Mapping[str, tuple[float, float]] | None = None,
    faulty: frozenset[str] = frozenset(),
) -> SceneView:
    """The scene of a frame; with ``truth``, the estimate aligned onto it (rotation, translation and
    reflection fitted on the placed nodes that are neither excluded nor faulty, when there are three)."""
    positions = {n: (float(p[0]), float(p[1])) for n, p in frame.record.positions.items()}
    truth = dict(truth or {})
    if truth:
        anchors = [
            n
            for n in frame.nodes
            if n in positions and n in truth and n not in frame.record.excluded and n not in faulty
        ]
        if len(anchors) >= 3:
            try:
                rot, trans = _rigid(
                    np.array([positions[n] for n in anchors]), np.array([truth[n] for n in anchors])
                )
            except Exception:  # degenerate geometry: show the estimate as it is
                rot, trans = None, None
            if rot is not None:
                names = list(positions)
                moved = np.array([positions[n] for n in names]) @ np.asarray(rot).T + np.asarray(trans)
                positions = {n: (float(x), float(y)) for n, (x, y) in zip(names, moved.tolist(), strict=True)}
    nodes = tuple(
        NodeView(n, positions.get(n), frame.status(n), truth.get(n) if truth else None) for n in frame.nodes
    )
    return SceneView(nodes, frame.record.links, frozenset(faulty))


def dashes(a: tuple[float, float], b: tuple[float, float], dash: float = DASH_M, gap: float = GAP_M):
    """The segments ``[(start, end), ...]`` of a dashed line from ``a`` to ``b``."""
    ax, ay = a
    dx, dy = b[0] - ax, b[1] - ay
    length = math.hypot(dx, dy)
    if not math.isfinite(length) or length == 0.0:
        return []
    ux, uy = dx / length, dy / length
    out, s = [], 0.0
    while s < length:
        e = min(s + dash, length)
        out.append(((ax + ux * s, ay + uy * s), (ax + ux * e, ay + uy * e)))
        s = e + gap
    return out


def score_message(
    frame: FrameOutput, node: str, view: SceneView | None = None, truth_xy: tuple[float, float] | None = None
) -> dict[str, Any]:
    """The JSON message of ``/uwb/score/n_<node>`` for one frame."""
    status = frame.status(node)
    votes, voters = frame.votes(node)
    msg: dict[str, Any] = {
        "t": frame.t,
        "status": status.value,
        "excluded": int(status is NodeStatus.EXCLUDED),
        "votes": votes,
        "voters": voters,
    }
    score = frame.record.scores.get(node)
    if score is not None and math.isfinite(score):
        msg["score"] = score
    xy = view.position(node) if view is not None else frame.record.positions.get(node)
    if xy is not None:
        msg["x"], msg["y"] = float(xy[0]), float(xy[1])
    if truth_xy is not None and view is not None:
        msg["faulty"] = int(node in view.faulty)
        if xy is not None:
            msg["error_m"] = math.hypot(xy[0] - truth_xy[0], xy[1] - truth_xy[1])
    return msg


def verdict_message(frame: FrameOutput, faulty: Sequence[str] | None = None) -> dict[str, Any]:
    """The JSON message of ``/uwb/verdict`` for one frame."""
    msg: dict[str, Any] = {
        "t": frame.t,
        "agent": frame.agent,
        "epoch": frame.epoch,
        "excluded": list(frame.record.excluded),
        "suspected": [n for n in frame.nodes if frame.status(n) is NodeStatus.SUSPECTED],
        "links": [list(link) for link in frame.record.links],
    }
    if faulty is not None:
        msg["faulty"] = list(faulty)
    return msg


# -------------------------------------------------------------------------------------- the server (shell)


def _scene_update(view: SceneView, stamp_ns: int) -> Any:
    from foxglove.messages import (
        Color,
        LinePrimitive,
        LinePrimitiveLineType,
        Point3,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        SpherePrimitive,
        TextPrimitive,
        Timestamp,
        Vector3,
    )

    def color(key) -> Color:
        r, g, b, a = COLORS[key]
        return Color(r=r, g=g, b=b, a=a)

    def pose(x: float, y: float, z: float = 0.0) -> Pose:
        return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))

    stamp = Timestamp(stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000)
    spheres, texts, truth, errors = [], [], [], []
    for v in view.nodes:
        if v.xy is not None:
            x, y = v.xy
            spheres.append(
                SpherePrimitive(
                    pose=pose(x, y),
                    size=Vector3(x=NODE_SIZE_M, y=NODE_SIZE_M, z=NODE_SIZE_M),
                    color=color(v.status),
                )
            )
            texts.append(
                TextPrimitive(
                    pose=pose(x, y + 0.35, 0.3),
                    billboard=True,
                    font_size=14.0,
                    scale_invariant=True,
                    color=color("label"),
                    text=v.node if v.status is NodeStatus.OK else f"{v.node} ({v.status.value})",
                )
            )
        if v.truth is not None:
            tx, ty = v.truth
            truth.append(
                SpherePrimitive(
                    pose=pose(tx, ty),
                    size=Vector3(x=TRUTH_SIZE_M, y=TRUTH_SIZE_M, z=TRUTH_SIZE_M),
                    color=color("truth"),
                )
            )
            if v.xy is not None:
                errors += [Point3(x=v.xy[0], y=v.xy[1]), Point3(x=tx, y=ty)]
    dash_points = []
    for a, b in view.links:
        pa, pb = view.position(a), view.position(b)
        if pa is None or pb is None:
            continue
        for s, e in dashes(pa, pb):
            dash_points += [Point3(x=s[0], y=s[1]), Point3(x=e[0], y=e[1])]
    lines = []
    if dash_points:
        lines.append(
            LinePrimitive(
                type=LinePrimitiveLineType.LineList,
                pose=pose(0.0, 0.0),
                thickness=0.05,
                points=dash_points,
                color=color("link"),
            )
        )
    entities = [
        SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id="nodes", spheres=spheres, texts=texts, lines=lines)
    ]
    if truth:
        truth_lines = []
        if errors:
            truth_lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineList,
                    pose=pose(0.0, 0.0),
                    thickness=0.02,
                    points=errors,
                    color=color("truth"),
                )
            )
        entities.append(
            SceneEntity(timestamp=stamp, frame_id=FRAME_ID, id="truth", spheres=truth, lines=truth_lines)
        )
    return SceneUpdate(entities=entities)


class FoxgloveSink(OffloadedSink):
    """Serves one agent's view of the swarm over the Foxglove WebSocket protocol.

    Args:
        address: where to listen.
        offload: the output thread (default: one of its own).
        truth: the simulated world's latest true positions and faulty nodes (None outside a simulation).
        name: the server's name shown in Foxglove.
    """

    def __init__(
        self,
        address: FoxgloveAddress | None = None,
        *,
        offload: Offload | None = None,
        truth: Truth | None = None,
        name: str = "uwb-swarm",
    ) -> None:
        super().__init__(offload)
        self.address = address if address is not None else FoxgloveAddress()
        self.truth = truth
        self.name = name
        self.server: Any = None
        self.port: int | None = None
        """The port bound (known once started)."""
        self._context: Any = None
        self._scene: Any = None
        self._verdict: Any = None
        self._scores: dict[str, Any] = {}

    @property
    def url(self) -> str:
        """``ws://host:port`` of the server."""
        return self.address.url(self.port)

    def start(self, agent: Any) -> None:
        """Start the server and declare the scene and verdict channels."""
        try:
            import foxglove
            from foxglove.channels import SceneUpdateChannel
        except ImportError as exc:  # pragma: no cover - foxglove-sdk is a dependency
            raise OutputError(f"foxglove-sdk is not installed: {exc}") from exc
        self._context = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name=f"{self.name} (agent {agent.node})",
                host=self.address.host,
                port=self.address.port,
                context=self._context,
            )
        except Exception as exc:
            raise OutputError(f"cannot serve Foxglove on {self.address.url()}: {exc}") from exc
        self.port = int(self.server.port)
        self._scene = SceneUpdateChannel(SCENE_TOPIC, context=self._context)
        self._verdict = self._json_channel(VERDICT_TOPIC, "uwb.Verdict", VERDICT_SCHEMA)
        # import and build once now, not on the output thread during the first frames
        _scene_update(SceneView((NodeView("a", (0.0, 0.0), NodeStatus.OK, (0.0, 0.0)),), (("a", "a"),)), 0)

    def _json_channel(self, topic: str, name: str, schema: dict[str, Any]) -> Any:
        import foxglove

        return foxglove.Channel(
            topic,
            schema=foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(schema).encode()),
            message_encoding="json",
            context=self._context,
        )

    def handle(self, frame: FrameOutput) -> None:
        """Build and log the frame's scene, scores and verdict."""
        if self._scene is None:
            return
        truth_now = self.truth() if self.truth is not None else None
        truth, faulty = truth_now if truth_now is not None else (None, frozenset())
        view = scene_view(frame, truth, faulty)
        stamp = frame.wall_ns
        self._scene.log(_scene_update(view, stamp), log_time=stamp)
        for node in frame.nodes:
            channel = self._scores.get(node)
            if channel is None:
                channel = self._json_channel(SCORE_TOPIC.format(node=node), "uwb.NodeScore", SCORE_SCHEMA)
                self._scores[node] = channel
            truth_xy = truth.get(node) if truth else None
            channel.log(score_message(frame, node, view, truth_xy), log_time=stamp)
        faulty_list = sorted(faulty) if truth is not None else None
        self._verdict.log(verdict_message(frame, faulty_list), log_time=stamp)

    def stop(self) -> None:
        """Stop the server."""
        server, self.server = self.server, None
        self._scene = self._verdict = None
        self._scores = {}
        if server is not None:
            server.stop()
