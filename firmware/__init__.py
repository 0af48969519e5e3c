"""The ranging layer: DW1000-style two-way-ranging arithmetic and a simulated radio with fault injection.

- :mod:`firmware.twr`: timestamps, wrap-around, antenna delays, clock drift; SS-TWR and DS-TWR (pure).
- :mod:`firmware.radio`: :class:`SimulatedRadio`, which turns true positions into range measurements.
- :mod:`firmware.faults`: the faults the simulated radio can inject, and the truth labels they imply.
"""

from firmware.faults import (
    Fault,
    FaultConfigError,
    GarbageOutput,
    LinkFault,
    ReplyTimingFault,
    ReplyTimingMode,
    SilentNode,
    fault_labels,
)
from firmware.radio import NlosBias, NlosModel, RadioConfig, RadioConfigError, RadioError, SimulatedRadio
from firmware.twr import (
    COUNTER_BITS,
    METRES_PER_TICK,
    SPEED_OF_LIGHT,
    TICK_S,
    AntennaDelay,
    FirmwareError,
    NodeClock,
    TimestampError,
    TwrScheme,
    TwrTimestamps,
    ds_twr_distance,
    ss_twr_distance,
    synthesize_exchange,
    twr_distance,
    wrap_diff,
)

__all__ = [
    "COUNTER_BITS",
    "METRES_PER_TICK",
    "SPEED_OF_LIGHT",
    "TICK_S",
    "AntennaDelay",
    "Fault",
    "FaultConfigError",
    "FirmwareError",
    "GarbageOutput",
    "LinkFault",
    "NlosBias",
    "NlosModel",
    "NodeClock",
    "RadioConfig",
    "RadioConfigError",
    "RadioError",
    "ReplyTimingFault",
    "ReplyTimingMode",
    "SilentNode",
    "SimulatedRadio",
    "TimestampError",
    "TwrScheme",
    "TwrTimestamps",
    "ds_twr_distance",
    "fault_labels",
    "ss_twr_distance",
    "synthesize_exchange",
    "twr_distance",
    "wrap_diff",
]
