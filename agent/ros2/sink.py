"""An agent's frames as ROS 2 topics over rmw_zenoh: its poses and the swarm's diagnostics.

Every agent with ROS 2 output (``uwb-swarm agent --ros-out``, on by default with ``--source ros2``) is a
ROS 2 node ``uwb_swarm_agent`` in namespace ``/uwb/n_<id>`` (:func:`agent_namespace`; characters a ROS name
does not allow become ``_``) and publishes every frame

- ``/uwb/n_<id>/poses``: ``geometry_msgs/msg/PoseArray``,
- ``/uwb/n_<id>/diagnostics``: ``diagnostic_msgs/msg/DiagnosticArray``,

as :mod:`agent.ros2.messages` describes them, with rmw_zenoh's keys, attachments and graph tokens
(:mod:`agent.ros2.rmw`), so ``ros2 topic echo /uwb/n_3/diagnostics`` on a machine running rmw_zenoh in the
same domain shows them. Serialising and putting happen on the output thread (:class:`agent.outputs.Offload`),
not on the agents' event loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from agent.outputs import FrameOutput, Offload, OffloadedSink, OutputError
from agent.ros2.graph import RosNode, RosPublisher
from agent.ros2.messages import DIAGNOSTIC_ARRAY, POSE_ARRAY, RosDistro, diagnostics, pose_array
from agent.ros2.rmw import check_domain, ros_name

NODE_NAME = "uwb_swarm_agent"
"""ROS node name of every agent (each in its own namespace)."""

DEFAULT_PREFIX = "/uwb"
"""Namespace prefix of the agents' nodes and topics."""


def agent_namespace(agent: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The ROS namespace of an agent's node and topics: ``/uwb/n_<id>``."""
    return f"{prefix.rstrip('/')}/n_{ros_name(agent)}"


@dataclass(frozen=True)
class Ros2Options:
    """How the agents meet a ROS 2 graph over rmw_zenoh."""

    domain: int = 0
    """ROS domain id (``ROS_DOMAIN_ID``), the first chunk of every key."""
    distro: RosDistro = RosDistro.JAZZY
    """The ROS 2 release whose message definitions and type hashes are used."""
    prefix: str = DEFAULT_PREFIX
    """Namespace prefix of the agents' nodes and output topics."""

    def __post_init__(self) -> None:
        check_domain(self.domain)
        if not isinstance(self.distro, RosDistro):
            raise ValueError(f"distro must be a RosDistro, got {self.distro!r}")


class Ros2Sink(OffloadedSink):
    """Publishes an agent's frames as ``PoseArray`` and ``DiagnosticArray`` on rmw_zenoh keys.

    Args:
        options: domain, release and namespace prefix.
        offload: the output thread (default: one of its own).
        node: the agent's ROS node, when the agent already has one (its ROS 2 range source's); default: the
            sink declares its own on the agent's session and withdraws it on close.
    """

    def __init__(
        self,
        options: Ros2Options | None = None,
        *,
        offload: Offload | None = None,
        node: RosNode | None = None,
    ) -> None:
        super().__init__(offload)
        self.options = options if options is not None else Ros2Options()
        self.node = node
        self._own_node = node is None
        self.poses: RosPublisher | None = None
        self.diagnostics: RosPublisher | None = None

    def start(self, agent: Any) -> None:
        """Declare the node (unless given), its two publishers and their tokens on ``agent.session``."""
        opts = self.options
        namespace = agent_namespace(agent.node, opts.prefix)
        try:
            if self.node is None:
                self.node = RosNode(agent.session, NODE_NAME, namespace=namespace, domain=opts.domain)
            self.poses = self.node.publisher(f"{namespace}/poses", opts.distro.ros_type(POSE_ARRAY))
            self.diagnostics = self.node.publisher(
                f"{namespace}/diagnostics", opts.distro.ros_type(DIAGNOSTIC_ARRAY)
            )
        except Exception as exc:
            self.stop()
            raise OutputError(f"agent {agent.node}: cannot declare its ROS 2 publishers: {exc}") from exc
        warm_up(opts.distro)

    def handle(self, frame: FrameOutput) -> None:
        """Serialise and put the frame's two messages."""
        distro = self.options.distro
        if self.poses is not None:
            self.poses.put(pose_array(frame, distro))
        time.sleep(0)  # let the event loop have the interpreter lock between the two (see Offload)
        if self.diagnostics is not None:
            self.diagnostics.put(diagnostics(frame, distro))

    def stop(self) -> None:
        """Withdraw the publishers (and the node, when the sink declared it)."""
        for publisher in (self.poses, self.diagnostics):
            if publisher is not None:
                publisher.undeclare()
        self.poses = self.diagnostics = None
        if self._own_node and self.node is not None:
            self.node.close()
            self.node = None


def warm_up(distro: RosDistro) -> None:
    """Serialise a frame once, so that :mod:`rosbags` builds its serialisers now (on the loop, before a run)
    rather than on the output thread during the first frames, holding the interpreter lock for tens of
    milliseconds."""
    from protocol.logs import FrameRecord

    record = FrameRecord(t=0.0, positions={"a": (0.0, 0.0)}, scores={"a": 0.0}, links=(("a", "b"),))
    frame = FrameOutput("a", "s", 0.0, 0, ("a", "b"), record, (), {}, 0.0)
    pose_array(frame, distro)
    diagnostics(frame, distro)
