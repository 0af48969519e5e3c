"""The outputs of an in-process swarm's agents: what they publish (:class:`OutputSpec`) and their sinks,
sharing one :class:`agent.outputs.Offload` thread (:class:`OutputSet`).

A swarm in one process (:class:`sim_harness.swarm.Swarm`) takes an :class:`OutputSpec` (picklable for
worker processes) and builds each agent's sinks through one :class:`OutputSet`. A robot's agent builds its
own sinks (``uwb-swarm agent --ros-out``, ``--foxglove``).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

from agent.foxglove import FoxgloveAddress, FoxgloveSink
from agent.outputs import FrameSink, Offload, Truth
from agent.ros2.messages import DIAGNOSTIC_ARRAY, POSE_ARRAY
from agent.ros2.sink import Ros2Options, Ros2Sink, warm_up


@dataclass(frozen=True)
class OutputSpec:
    """What the agents of a swarm publish besides their Zenoh messages (picklable: worker processes
    build their agents' sinks from it)."""

    ros2: Ros2Options | None = None
    """Publish every agent's poses and diagnostics as ROS 2 topics over rmw_zenoh (None: no)."""
    foxglove: FoxgloveAddress | None = None
    """Serve the reference agent's view on this Foxglove WebSocket address (None: no)."""

    def __bool__(self) -> bool:
        return self.ros2 is not None or self.foxglove is not None

    def describe(self) -> str:
        """``ros2``, ``foxglove``, ``ros2+foxglove`` or ``-``."""
        return "+".join(n for n, v in (("ros2", self.ros2), ("foxglove", self.foxglove)) if v) or "-"


class OutputSet:
    """The sinks of a swarm's agents, built from an :class:`OutputSpec`, sharing one :class:`Offload`.

    Args:
        spec: what to publish.
        reference: the agent whose view the Foxglove server shows.
        truth: the simulated world's latest true positions and faulty nodes (shown in Foxglove).
    """

    def __init__(self, spec: OutputSpec, *, reference: str, truth: Truth | None = None) -> None:
        self.spec = spec
        self.reference = reference
        self.truth = truth
        self.offload = Offload()
        self.sinks: dict[str, tuple[FrameSink, ...]] = {}
        """The sinks built, by agent."""
        if spec.ros2 is not None:
            # load the message definitions and build the serialisers now, before any agent runs: the first
            # sink to start would otherwise stall the agents already running for a quarter of a second
            for name in (POSE_ARRAY, DIAGNOSTIC_ARRAY):
                spec.ros2.distro.ros_type(name)
            warm_up(spec.ros2.distro)

    def sinks_for(self, node: str) -> tuple[FrameSink, ...]:
        """New sinks for agent ``node``."""
        sinks: list[FrameSink] = []
        if self.spec.ros2 is not None:
            sinks.append(Ros2Sink(self.spec.ros2, offload=self.offload))
        if self.spec.foxglove is not None and node == self.reference:
            sinks.append(FoxgloveSink(self.spec.foxglove, offload=self.offload, truth=self.truth))
        self.sinks[node] = tuple(sinks)
        return self.sinks[node]

    def close(self) -> None:
        """Stop the shared thread (after the agents closed their sinks)."""
        with contextlib.suppress(Exception):
            self.offload.close()
