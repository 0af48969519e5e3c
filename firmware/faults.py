"""Faults injected into the simulated radio: what makes a node's or a link's ranging anomalous.

Each fault is a frozen value with a time window ``[start_s, end_s)``; :meth:`active` tells whether it is
in force at a time. Faults live only in the radio model (:mod:`firmware.radio`); nothing downstream sees
them except through the ranges they distort, and through :func:`fault_labels` for scoring.

Sign convention: a positive ``bias_m`` lengthens ranges.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum, unique

import numpy as np
from numpy.typing import ArrayLike, NDArray

from firmware.twr import SPEED_OF_LIGHT, TICK_S, FirmwareError
from protocol.types import is_valid_node_id


class FaultConfigError(FirmwareError, ValueError):
    """A fault was built with invalid parameters."""


@unique
class ReplyTimingMode(Enum):
    """How a :class:`ReplyTimingFault`'s error evolves over its window."""

    CONSTANT = "constant"
    """The full bias for the whole window."""
    DRIFTING = "drifting"
    """The bias ramps linearly from zero at ``start_s`` to ``bias_m`` at ``start_s + ramp_s``, then holds:
    a rate of ``|bias_m| / ramp_s`` metres per second (:meth:`ReplyTimingFault.ramping` builds one from a
    rate)."""
    INTERMITTENT = "intermittent"
    """The window is cut into slots of ``period_s``; each slot is on (full bias) with probability
    ``duty_cycle``, decided by a seeded hash of the slot index, and off (no bias) otherwise."""


def _check_node(kind: str, field: str, node: object) -> None:
    if not is_valid_node_id(node):
        raise FaultConfigError(f"{kind}.{field} must be a valid node id, got {node!r}")


def _check_window(kind: str, start_s: float, end_s: float) -> None:
    if math.isnan(start_s) or math.isnan(end_s) or not start_s < end_s:
        raise FaultConfigError(f"{kind} window must satisfy start_s < end_s, got [{start_s}, {end_s})")


def _check_finite(kind: str, field: str, value: float) -> None:
    if not math.isfinite(value):
        raise FaultConfigError(f"{kind}.{field} must be finite, got {value}")


def _in_window(start_s: float, end_s: float, times: ArrayLike) -> NDArray[np.bool_]:
    t = np.asarray(times, dtype=np.float64)
    return (t >= start_s) & (t < end_s)


_MASK64 = np.uint64(0xFFFFFFFFFFFFFFFF)


def _unit_hash(seed: int, keys: NDArray[np.int64]) -> NDArray[np.float64]:
    """Deterministic uniform numbers in [0, 1) from ``(seed, key)`` pairs (splitmix64). Shape of ``keys``."""
    with np.errstate(over="ignore"):
        z = keys.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(seed & 0xFFFFFFFFFFFFFFFF)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = (z ^ (z >> np.uint64(31))) & _MASK64
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


@dataclass(frozen=True)
class ReplyTimingFault:
    """A node misreports its turnaround (reply) time, so every range it takes part in is biased.

    The node's receive timestamps are reported ``delta = 2 * bias_m / c`` late relative to its transmit
    timestamps. As a responder its reported reply time is ``delta`` too short; as an initiator its round
    time is ``delta`` too long. Either way the time of flight grows by ``delta / 2`` and the range by
    ``c * delta / 2 = bias_m``, in single- and double-sided ranging alike. A link between two faulty
    nodes carries the sum of their biases.
    """

    node: str
    """Id of the faulty node."""
    bias_m: float
    """Range bias at full strength, metres; positive lengthens ranges."""
    mode: ReplyTimingMode = ReplyTimingMode.CONSTANT
    """How the bias evolves over the window."""
    start_s: float = 0.0
    """Start of the window (inclusive), seconds."""
    end_s: float = math.inf
    """End of the window (exclusive), seconds."""
    ramp_s: float = 10.0
    """``DRIFTING`` only: seconds from zero to full bias."""
    period_s: float = 1.0
    """``INTERMITTENT`` only: length of one on/off slot, seconds."""
    duty_cycle: float = 0.5
    """``INTERMITTENT`` only: probability that a slot is on, in [0, 1]."""
    seed: int = 0
    """``INTERMITTENT`` only: seed of the on/off pattern."""

    def __post_init__(self) -> None:
        kind = type(self).__name__
        _check_node(kind, "node", self.node)
        _check_finite(kind, "bias_m", self.bias_m)
        _check_window(kind, self.start_s, self.end_s)
        if not isinstance(self.mode, ReplyTimingMode):
            raise FaultConfigError(f"{kind}.mode must be a ReplyTimingMode, got {self.mode!r}")
        if not (self.ramp_s > 0 and math.isfinite(self.ramp_s)):
            raise FaultConfigError(f"{kind}.ramp_s must be positive and finite, got {self.ramp_s}")
        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            raise FaultConfigError(f"{kind}.period_s must be positive and finite, got {self.period_s}")
        if not 0.0 <= self.duty_cycle <= 1.0:
            raise FaultConfigError(f"{kind}.duty_cycle must be in [0, 1], got {self.duty_cycle}")

    @classmethod
    def from_error_s(cls, node: str, error_s: float, **kwargs: object) -> ReplyTimingFault:
        """The fault whose reply time is misreported by ``error_s`` seconds (positive: reads short)."""
        return cls(node=node, bias_m=error_s * SPEED_OF_LIGHT / 2.0, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def ramping(cls, node: str, rate_m_s: float, bias_m: float, **kwargs: object) -> ReplyTimingFault:
        """A ``DRIFTING`` fault whose bias grows by ``rate_m_s`` metres per second (in the direction of
        ``bias_m``) from ``start_s`` until it reaches ``bias_m``: ``ramp_s = |bias_m| / rate_m_s``. A window
        shorter than that ends the ramp early, at ``rate_m_s * (end_s - start_s)``.

        Raises:
            FaultConfigError: a rate that is not positive and finite, or a zero bias.
        """
        if not (math.isfinite(rate_m_s) and rate_m_s > 0):
            raise FaultConfigError(f"ReplyTimingFault.ramping needs a positive finite rate, got {rate_m_s}")
        if not (math.isfinite(bias_m) and bias_m != 0):
            raise FaultConfigError(f"ReplyTimingFault.ramping needs a non-zero finite bias, got {bias_m}")
        return cls(
            node=node,
            bias_m=bias_m,
            mode=ReplyTimingMode.DRIFTING,
            ramp_s=abs(bias_m) / rate_m_s,
            **kwargs,  # type: ignore[arg-type]
        )

    @property
    def ramp_rate_m_s(self) -> float | None:
        """``DRIFTING``: how fast the bias grows, metres per second (``|bias_m| / ramp_s``); else None."""
        return abs(self.bias_m) / self.ramp_s if self.mode is ReplyTimingMode.DRIFTING else None

    @property
    def error_s(self) -> float:
        """The turnaround timing error at full strength, seconds: ``2 * bias_m / c``."""
        return 2.0 * self.bias_m / SPEED_OF_LIGHT

    @property
    def error_ticks(self) -> float:
        """The turnaround timing error at full strength, ticks."""
        return self.error_s / TICK_S

    def active(self, t: float) -> bool:
        """True when ``t`` is inside the window (an intermittent fault may still be off there)."""
        return self.start_s <= t < self.end_s

    def bias_at(self, t: float) -> float:
        """Range bias in metres the fault adds at time ``t`` (0 outside the window or in an off slot)."""
        return float(self.bias_at_times(np.asarray([t], dtype=np.float64))[0])

    def bias_at_times(self, times: ArrayLike) -> NDArray[np.float64]:
        """Vectorised :meth:`bias_at`: ``(M,)`` times in, ``(M,)`` biases in metres out."""
        t = np.atleast_1d(np.asarray(times, dtype=np.float64))
        inside = _in_window(self.start_s, self.end_s, t)
        elapsed = np.where(inside, t - self.start_s, 0.0)
        if self.mode is ReplyTimingMode.CONSTANT:
            strength = inside.astype(np.float64)
        elif self.mode is ReplyTimingMode.DRIFTING:
            strength = np.where(inside, np.clip(elapsed / self.ramp_s, 0.0, 1.0), 0.0)
        else:
            slots = np.floor(elapsed / self.period_s).astype(np.int64)
            on = _unit_hash(self.seed, slots) < self.duty_cycle
            strength = (inside & on).astype(np.float64)
        return strength * self.bias_m

    def is_anomalous(self, t: float) -> bool:
        """True when the fault distorts ranges at ``t``."""
        return self.bias_at(t) != 0.0


@dataclass(frozen=True)
class LinkFault:
    """One link's ranges are biased (an extra propagation delay on that link only, both directions)."""

    a: str
    """Id of one end of the link."""
    b: str
    """Id of the other end."""
    bias_m: float
    """Range bias in metres; positive lengthens ranges."""
    start_s: float = 0.0
    """Start of the window (inclusive), seconds."""
    end_s: float = math.inf
    """End of the window (exclusive), seconds."""

    def __post_init__(self) -> None:
        kind = type(self).__name__
        _check_node(kind, "a", self.a)
        _check_node(kind, "b", self.b)
        if self.a == self.b:
            raise FaultConfigError(f"{kind} needs two different nodes, got {self.a!r} twice")
        _check_finite(kind, "bias_m", self.bias_m)
        _check_window(kind, self.start_s, self.end_s)

    @property
    def pair(self) -> tuple[str, str]:
        """The link as a sorted pair."""
        return (self.a, self.b) if self.a <= self.b else (self.b, self.a)

    def active(self, t: float) -> bool:
        """True when ``t`` is inside the window."""
        return self.start_s <= t < self.end_s

    def bias_at_times(self, times: ArrayLike) -> NDArray[np.float64]:
        """``(M,)`` times in, ``(M,)`` range biases in metres out (0 outside the window)."""
        return _in_window(self.start_s, self.end_s, np.atleast_1d(times)) * self.bias_m


@dataclass(frozen=True)
class SilentNode:
    """A node produces no measurements at all (neither as initiator nor as responder)."""

    node: str
    """Id of the silent node."""
    start_s: float = 0.0
    """Start of the window (inclusive), seconds."""
    end_s: float = math.inf
    """End of the window (exclusive), seconds."""

    def __post_init__(self) -> None:
        kind = type(self).__name__
        _check_node(kind, "node", self.node)
        _check_window(kind, self.start_s, self.end_s)

    def active(self, t: float) -> bool:
        """True when ``t`` is inside the window."""
        return self.start_s <= t < self.end_s

    def active_at_times(self, times: ArrayLike) -> NDArray[np.bool_]:
        """``(M,)`` times in, ``(M,)`` booleans out."""
        return _in_window(self.start_s, self.end_s, np.atleast_1d(times))


@dataclass(frozen=True)
class GarbageOutput:
    """A node's measurements are, with some probability each, replaced by garbage.

    Garbage is one of NaN, a negative range, or a huge range (above :data:`protocol.types.MAX_RANGE_M`),
    chosen at random; the radio still returns those values, and readers must reject them. The draws come
    from the radio's seeded generator.
    """

    node: str
    """Id of the node whose output is corrupted."""
    probability: float = 0.5
    """Probability that one of its measurements is garbage, in [0, 1]."""
    start_s: float = 0.0
    """Start of the window (inclusive), seconds."""
    end_s: float = math.inf
    """End of the window (exclusive), seconds."""

    def __post_init__(self) -> None:
        kind = type(self).__name__
        _check_node(kind, "node", self.node)
        if not 0.0 <= self.probability <= 1.0:
            raise FaultConfigError(f"{kind}.probability must be in [0, 1], got {self.probability}")
        _check_window(kind, self.start_s, self.end_s)

    def active(self, t: float) -> bool:
        """True when ``t`` is inside the window."""
        return self.start_s <= t < self.end_s

    def active_at_times(self, times: ArrayLike) -> NDArray[np.bool_]:
        """``(M,)`` times in, ``(M,)`` booleans out."""
        return _in_window(self.start_s, self.end_s, np.atleast_1d(times))


Fault = ReplyTimingFault | LinkFault | SilentNode | GarbageOutput
"""Any fault the simulated radio understands."""


def fault_nodes(fault: Fault) -> tuple[str, ...]:
    """The node ids a fault refers to."""
    if isinstance(fault, LinkFault):
        return (fault.a, fault.b)
    return (fault.node,)


def fault_labels(faults: Iterable[Fault], t: float) -> frozenset[str]:
    """Ids of the nodes whose ranging is anomalous at time ``t``: the truth labels for scoring.

    A node counts when a :class:`ReplyTimingFault` on it adds a non-zero bias at ``t`` (an intermittent
    one only in its on slots) or a :class:`GarbageOutput` on it is active with non-zero probability.
    Link faults (a property of a link, not a node) and silent nodes (no ranges at all) do not count.
    """
    labels: set[str] = set()
    for fault in faults:
        if isinstance(fault, ReplyTimingFault):
            if fault.is_anomalous(t):
                labels.add(fault.node)
        elif isinstance(fault, GarbageOutput) and fault.active(t) and fault.probability > 0.0:
            labels.add(fault.node)
    return frozenset(labels)
