"""The ROS 2 messages the agents read and write, in CDR (serialised with :mod:`rosbags`).

- In: ``sensor_msgs/msg/Range`` (:func:`decode_range`). Jazzy added a ``variance`` field, so a Humble
  publisher's messages are four bytes shorter; the decoder picks the definition by the type hash in the
  message's key and falls back to the other one.
- Out, per frame (:func:`pose_array`, :func:`diagnostics`):

  - ``geometry_msgs/msg/PoseArray``: one pose per node of the frame, **in natural id order** (``2`` before
    ``10``; :attr:`agent.outputs.FrameOutput.nodes`); position ``(x, y, 0)`` in metres in the agent's
    relative frame, identity orientation; a node the frame could not place has NaN coordinates.
    ``header.frame_id`` is ``uwb_<agent id>`` (:func:`frame_id`): each agent estimates in a relative frame
    of its own (kept from frame to frame, each frame starting from the previous solution), so two agents'
    poses agree up to a rotation, translation and reflection. ``header.stamp`` is the frame's time.
  - ``diagnostic_msgs/msg/DiagnosticArray``: one ``DiagnosticStatus`` per node, in the same order as the
    poses; ``level`` OK, WARN when the node is suspected (this agent's estimator excluded it in the frame,
    or a counted ballot of the last closed epoch named it) and ERROR when the swarm excluded it;
    ``name`` ``uwb_swarm: node <id>``, ``hardware_id`` the node id, ``message`` what the level means, and
    ``values``: ``agent``, ``swarm``, ``epoch``, ``index`` (into the poses), ``placed``, ``x``, ``y``,
    ``score``, ``votes`` (``k/n`` of the last closed epoch), ``bias_m`` (an excluded node's fitted bias),
    ``links`` (reported links of the node, e.g. ``3-6 4-3``).
"""

from __future__ import annotations

import functools
import math
from enum import Enum, unique
from typing import Any

import numpy as np

from agent.errors import AgentError
from agent.outputs import FrameOutput, NodeStatus
from agent.ros2.rmw import NO_TYPE_HASH, RosType
from agent.ros2.typehash import type_hash

RANGE = "sensor_msgs/msg/Range"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

LEVELS = {NodeStatus.OK: 0, NodeStatus.SUSPECTED: 1, NodeStatus.EXCLUDED: 2}
"""``DiagnosticStatus.level`` (OK, WARN, ERROR) of each node status."""
MESSAGES = {
    NodeStatus.OK: "ok",
    NodeStatus.SUSPECTED: "suspected of anomalous ranging",
    NodeStatus.EXCLUDED: "excluded by the swarm",
}
"""``DiagnosticStatus.message`` of each node status."""


@unique
class RosDistro(Enum):
    """ROS 2 releases whose message definitions and type hashes the agents speak."""

    HUMBLE = "humble"
    """No type hashes (keys carry ``TypeHashNotSupported``); ``Range`` without ``variance``."""
    JAZZY = "jazzy"
    """The current long-term release (the default)."""
    KILTED = "kilted"

    @property
    def typestore(self) -> Any:
        """The :mod:`rosbags` type store of the release's message definitions."""
        return _typestore(self)

    @property
    def hashes(self) -> bool:
        """Whether the release names types by RIHS01 hash."""
        return self is not RosDistro.HUMBLE

    def ros_type(self, name: str) -> RosType:
        """``name`` as rmw_zenoh of this release names it (with its type hash)."""
        return _ros_type(self, name)


@functools.cache
def _typestore(distro: RosDistro) -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores[f"ROS2_{distro.name}"])


@functools.cache
def _ros_type(distro: RosDistro, name: str) -> RosType:
    return RosType(name, type_hash(distro.typestore, name) if distro.hashes else NO_TYPE_HASH)


class RosMessageError(AgentError, ValueError):
    """A payload is not a message of the expected type."""


def _range_distros(hash_chunk: str) -> tuple[RosDistro, ...]:
    """The releases to try, in order, for a Range message whose key carries ``hash_chunk``."""
    if hash_chunk == NO_TYPE_HASH:
        return (RosDistro.HUMBLE, RosDistro.JAZZY)
    return (RosDistro.JAZZY, RosDistro.HUMBLE)


def decode_range(payload: bytes, hash_chunk: str = "") -> tuple[float, float, float, float]:
    """``(stamp seconds, range, min_range, max_range)`` of a CDR ``sensor_msgs/msg/Range``.

    The float32 range is returned as the shortest decimal that rounds to it (a 3.18 m reading stays
    3.18, as when a bag is read).

    Raises:
        RosMessageError: the payload is no Range message of any release.
    """
    error: Exception | None = None
    for distro in _range_distros(hash_chunk):
        try:
            msg = distro.typestore.deserialize_cdr(payload, RANGE)
        except Exception as exc:  # rosbags raises several kinds of error on malformed data
            error = exc
            continue
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        return stamp, float32_decimal(msg.range), float(msg.min_range), float(msg.max_range)
    raise RosMessageError(f"not a {RANGE} message ({len(payload)} bytes): {error}") from error


def encode_range(
    range_m: float, stamp_s: float, distro: RosDistro = RosDistro.JAZZY, frame_id: str = ""
) -> bytes:
    """A CDR ``sensor_msgs/msg/Range`` (radiation type ultrasound, no limits), as a ranging node sends."""
    store = distro.typestore
    types = store.types
    fields: dict[str, Any] = {
        "header": _header(store, stamp_s, frame_id),
        "radiation_type": 0,
        "field_of_view": 0.0,
        "min_range": 0.0,
        "max_range": 0.0,
        "range": float(range_m),
    }
    if distro is not RosDistro.HUMBLE:
        fields["variance"] = 0.0
    return bytes(store.serialize_cdr(types[RANGE](**fields), RANGE))


def float32_decimal(value: float) -> float:
    """A float32 value as the shortest decimal that rounds to it (3.180000066757202 -> 3.18)."""
    value = float(value)
    return float(str(np.float32(value))) if math.isfinite(value) else value


def frame_id(agent: str) -> str:
    """``header.frame_id`` of an agent's outputs: its relative frame."""
    return f"uwb_{agent}"


def _header(store: Any, t: float, frame: str) -> Any:
    types = store.types
    sec = math.floor(t) if math.isfinite(t) else 0
    nanosec = min(round((t - sec) * 1e9), 999_999_999) if math.isfinite(t) else 0
    stamp = types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=nanosec)
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def pose_array(frame: FrameOutput, distro: RosDistro = RosDistro.JAZZY) -> bytes:
    """The frame's poses as a CDR ``geometry_msgs/msg/PoseArray`` (see the module docstring)."""
    store = distro.typestore
    types = store.types
    pose_t, point_t, quat_t = (
        types["geometry_msgs/msg/Pose"],
        types["geometry_msgs/msg/Point"],
        types["geometry_msgs/msg/Quaternion"],
    )
    positions = frame.record.positions
    poses = []
    for node in frame.nodes:
        p = positions.get(node)
        x, y = (float(p[0]), float(p[1])) if p is not None else (math.nan, math.nan)
        z = 0.0 if p is not None else math.nan
        poses.append(pose_t(position=point_t(x=x, y=y, z=z), orientation=quat_t(x=0.0, y=0.0, z=0.0, w=1.0)))
    msg = types[POSE_ARRAY](header=_header(store, frame.t, frame_id(frame.agent)), poses=poses)
    return bytes(store.serialize_cdr(msg, POSE_ARRAY))


def _fmt(value: float | None, digits: int = 4) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def node_values(frame: FrameOutput, node: str, index: int) -> list[tuple[str, str]]:
    """The ``values`` of a node's ``DiagnosticStatus`` as ``(key, value)`` pairs."""
    record = frame.record
    p = record.positions.get(node)
    votes = frame.votes(node)
    bias = (record.biases or {}).get(node)
    return [
        ("agent", frame.agent),
        ("swarm", frame.swarm),
        ("epoch", str(frame.epoch)),
        ("index", str(index)),
        ("placed", "true" if p is not None else "false"),
        ("x", _fmt(p[0] if p is not None else None)),
        ("y", _fmt(p[1] if p is not None else None)),
        ("score", _fmt(record.scores.get(node), 3)),
        ("votes", f"{votes[0]}/{votes[1]}"),
        ("bias_m", _fmt(bias, 3)),
        ("links", " ".join(f"{a}-{b}" for a, b in frame.links_of(node))),
    ]


def diagnostics(frame: FrameOutput, distro: RosDistro = RosDistro.JAZZY) -> bytes:
    """The swarm's verdict, scores and reported links as a CDR ``diagnostic_msgs/msg/DiagnosticArray``,
    one status per node (see the module docstring)."""
    store = distro.typestore
    types = store.types
    status_t, kv_t = types["diagnostic_msgs/msg/DiagnosticStatus"], types["diagnostic_msgs/msg/KeyValue"]
    statuses = []
    for index, node in enumerate(frame.nodes):
        status = frame.status(node)
        statuses.append(
            status_t(
                level=LEVELS[status],
                name=f"uwb_swarm: node {node}",
                message=MESSAGES[status],
                hardware_id=node,
                values=[kv_t(key=k, value=v) for k, v in node_values(frame, node, index)],
            )
        )
    msg = types[DIAGNOSTIC_ARRAY](header=_header(store, frame.t, frame_id(frame.agent)), status=statuses)
    return bytes(store.serialize_cdr(msg, DIAGNOSTIC_ARRAY))
