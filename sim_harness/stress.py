"""The detection stress matrix: ``uwb-swarm experiment stress``.

A measuring instrument for the fault detector on conditions it was not tuned to. A :class:`Cell` is one
combination of conditions (simulator, swarm size, fault size and sign, ramp, onset, episode lengths, the
faulty node's mobility and place in the swarm, NLOS model, common range offset, dropouts), named readably,
e.g. ``plain/N8/+2m/mid/moving-hull/nlos-exp/off0``. :func:`matrix` builds the cells from a base condition
(:data:`BASE`: the firmware simulator, 8 robots, +1 m steps in 4-8 s episodes with 4-8 s gaps on a moving
node, today's narrow-gamma NLOS on node 5's links, no offset) by varying a few axes at a time: one-axis
sweeps, plus the interactions that matter (size x sign x onset, size x NLOS model, N x simulator), each
on both simulators, and a nominal cell (no fault) for every NLOS model and every N, since false exclusions
are budgeted per cell.

Each cell runs :attr:`StressSettings.seeds` seeded runs (the seed derived from the cell's name, the
repetition and the base seed, :func:`run_seed`), replays each with the configuration ``uwb-swarm replay``
uses by default (:func:`agent.cli.default_frame_config`; :func:`run_stress` takes another to compare
detectors), scores it with :func:`sim_harness.score.score_frames`, and pools the runs
(:class:`CellResult`):

- **FE**: false exclusions, nominal frames with any node excluded, % of the nominal frames (the first
  metric: excluding an honest robot is the worst outcome); **wrong**: fault frames with an honest node
  excluded, % of the fault frames;
- **right**: fault frames in which only faulty nodes are excluded, % of the fault frames, of the
  observable ones (>= 5 sigma) and of the clearly observable ones (>= 10 sigma);
- **onset**: median latency in frames from each fault interval's first observable frame to the first
  frame that excludes its faulty nodes, over the intervals that become observable (an interval never
  detected counts as infinitely late, so a median over mostly missed onsets is ``inf``);
- **RMSE/CRB** of the honest nodes over all frames, and the release latency when the score gives one.

Targets (:data:`TARGETS`): FE <= 1 %, right >= 95 % on clearly observable and >= 90 % on observable
frames, onset <= 2 frames. The table lists the worst cell first (most false exclusions, then lowest right
on observable frames) and flags every missed target. Files written to the output directory:
``stress.csv``, ``stress.json``, ``stress.md`` and ``stress.png`` (cells x metrics, coloured by the margin
to each target); with ``keep_runs`` every run directory and its ``frames.jsonl`` under ``runs/``.

Cells run in worker processes (started with ``spawn``, one BLAS thread each); a script that calls
:func:`run_stress` with more than one process guards its entry point (``if __name__ == "__main__":``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from enum import Enum, unique
from pathlib import Path
from typing import Any

import numpy as np

from agent.estimation.temporal import max_alarms
from firmware.radio import NlosBias, NlosModel, RadioConfig
from protocol import logs
from sim_harness.scenarios import NLOS_RADIO, BiasSign, FaultPlan, Placement, Scenario
from sim_harness.score import CLEARLY_OBSERVABLE_SIGMA, OBSERVABLE_SIGMA, Score, score_frames

__all__ = [
    "BASE",
    "FULL_DURATION_S",
    "FULL_SEEDS",
    "QUICK_DURATION_S",
    "QUICK_SEEDS",
    "TARGETS",
    "Cell",
    "CellResult",
    "Mobility",
    "NlosCase",
    "Onset",
    "RunNumbers",
    "Simulator",
    "StressError",
    "StressResult",
    "StressSettings",
    "firmware_scenario",
    "format_table",
    "matrix",
    "nlos_nodes",
    "onset_latencies",
    "plain_config",
    "pool",
    "run_cli",
    "run_numbers",
    "run_seed",
    "run_stress",
    "select_cells",
    "simulate_cell",
    "worst_first",
    "write_outputs",
]


class StressError(Exception):
    """The stress matrix could not run (bad arguments, no cell selected, a failed run or file)."""


# -- axes ------------------------------------------------------------------------------------------------


@unique
class Simulator(Enum):
    """Which simulator produces a cell's runs."""

    FIRMWARE = "firmware"
    """:mod:`sim_harness.simulate`: DW1000-style two-way ranging in synchronous rounds, waypoint robots."""
    PLAIN = "plain"
    """:mod:`sim_harness.plain_sim`: distances plus noise and biases, asynchronous pairs, random walks."""


@unique
class Onset(Enum):
    """When the faults of a cell start."""

    MID = "mid"
    """Episodes alternate with nominal gaps, a gap first: every onset is seen from a clean state."""
    START = "start"
    """One fault present from the first frame and lasting the whole run (no onset to see)."""


@unique
class Mobility(Enum):
    """Whether the faulty node moves."""

    MOVING = "moving"
    """One of the moving robots."""
    STATIC = "static"
    """One of the two static robots (``"1"``, ``"2"``)."""


@unique
class NlosCase(Enum):
    """Non-line-of-sight model of a cell, on the links of the NLOS robots (:func:`nlos_nodes`)."""

    NONE = "none"
    """Line of sight everywhere."""
    GAMMA = "gamma"
    """Today's model: narrow gamma biases (mean 0.33 m, sd 0.07 m), about 30 % of the time per link."""
    EXP = "exp"
    """Heavy-tailed exponential biases (mean :attr:`Cell.nlos_mean_m`) in per-link episodes (NLOS
    1-5 s, line of sight 3-10 s)."""
    BLOCKED = "blocked"
    """A robot behind an obstacle: periods (1-5 s, clear 3-10 s) in which 60-100 % of its links are NLOS
    together, each with its own exponential bias (mean :attr:`Cell.nlos_mean_m`)."""


STATIC_NODES = ("1", "2")
"""Robots that never move, in both simulators."""
NLOS_DWELL_S = (1.0, 5.0)
"""Length of an NLOS episode (or blocked period) of the EXP and BLOCKED models, seconds."""
LOS_DWELL_S = (3.0, 10.0)
"""Line of sight between episodes of the EXP and BLOCKED models, seconds."""
BLOCKED_SHARE = (0.6, 1.0)
"""Share of a blocked robot's links in NLOS together."""
GAMMA_MEAN_M, GAMMA_STD_M = NLOS_RADIO.nlos_bias_mean_m, NLOS_RADIO.nlos_bias_std_m
"""Bias of today's narrow-gamma NLOS model, metres."""
PLAIN_GAMMA_LOS_DWELL_S = (4.0, 10.0)
"""The plain simulator's version of the gamma model: uniform dwells, NLOS 1-5 s and line of sight 4-10 s
(about 30 % of the time in NLOS, as the firmware simulator's exponential dwells give)."""


def nlos_nodes(n_nodes: int) -> tuple[str, ...]:
    """The robots whose links suffer NLOS in a swarm of ``n_nodes``: node 5 and every eighth after it
    (5, 13, 21, 29), so that a bigger swarm has as large a share of NLOS robots. They are never the
    faulty node (see :attr:`Cell.nlos_on_faulty` for a faulty node with NLOS links of its own)."""
    return tuple(str(k) for k in range(5, n_nodes + 1, 8))


def _num(value: float) -> str:
    return f"{value:g}"


@dataclass(frozen=True)
class Cell:
    """One combination of conditions of the stress matrix."""

    simulator: Simulator = Simulator.FIRMWARE
    """Which simulator produces the runs."""
    n_nodes: int = 8
    """Robots in the swarm."""
    fault_m: float | None = 1.0
    """Size of each node fault, metres (its full size for a ramp); None: a nominal cell (no fault)."""
    sign: int = 1
    """+1: faults lengthen ranges; -1: they shorten them."""
    ramp_m_s: float | None = None
    """A fault ramps up at this rate, m/s, until it reaches :attr:`fault_m`; None: a step."""
    onset: Onset = Onset.MID
    """When faults start."""
    fault_s: tuple[float, float] = (4.0, 8.0)
    """``MID``: length of each fault episode, uniform (low, high) seconds."""
    gap_s: tuple[float, float] = (4.0, 8.0)
    """``MID``: length of the nominal gap before each fault episode, uniform (low, high) seconds."""
    mobility: Mobility = Mobility.MOVING
    """Whether the faulty node moves."""
    placement: Placement = Placement.ANY
    """Where the faulty node stands at each onset: anywhere, on the swarm's convex hull, or inside it."""
    nlos: NlosCase = NlosCase.GAMMA
    """NLOS model on the NLOS robots' links."""
    nlos_mean_m: float = 0.35
    """Mean bias of the EXP and BLOCKED models, metres."""
    nlos_on_faulty: bool = False
    """The faulty node's links suffer the same NLOS too (for the whole run)."""
    offset_m: float = 0.0
    """Common offset added to every range, metres (uncalibrated antenna delays)."""
    uncalibrated: bool = False
    """``FIRMWARE`` only: every module corrects its timestamps with the DW1000's nominal antenna delay, not
    its own (:attr:`firmware.radio.RadioConfig.antenna_delays_calibrated` False): ranges read about
    :attr:`~firmware.radio.RadioConfig.uncalibrated_offset_m` long, and each node's links by its own
    unit-to-unit spread more (:attr:`~firmware.radio.RadioConfig.antenna_delay_spread_ticks`, about 7 cm
    a node), a node offset from the first frame that no fault label covers."""
    signal_level: bool = False
    """``FIRMWARE`` only: ranges carry the DW1000's bias by received signal level, uncorrected
    (:attr:`firmware.radio.RadioConfig.signal_level_bias`: short links read up to 0.2 m short, long ones
    a little long)."""
    noise_per_m: float = 0.0
    """``FIRMWARE`` only: range noise growing with the link's length, metres per metre
    (:attr:`firmware.radio.RadioConfig.range_noise_per_m`)."""
    raised_m: float = 0.0
    """``FIRMWARE`` only: static node 1's antenna stands this much above the others' (a module on a tripod
    beside ground robots, :attr:`sim_harness.scenarios.Scenario.antenna_heights`): its links read
    ``sqrt(d^2 + h^2) - d`` long, from the first frame and with no fault label, more on short links."""
    dwell_s: float = 0.0
    """``FIRMWARE`` only: the moving robots stop at each waypoint for up to this many seconds and set off
    again from standing (:attr:`sim_harness.world.WorldConfig.dwell_s`); 0: they drive on at once."""
    dropout: float = 0.0
    """Probability that a measurement is lost."""
    faulty: int = 1
    """Nodes faulty together in each fault episode (each with its own fault of the cell's size)."""
    noise_m: float | None = None
    """``PLAIN`` only: standard deviation of the line-of-sight range noise, metres; None: the simulator's
    (:attr:`sim_harness.plain_sim.PlainConfig.sigma_m`, 0.07 m)."""
    heavy_tails: bool = False
    """``PLAIN`` only: Student's t range noise (:attr:`sim_harness.plain_sim.Noise.STUDENT_T`) instead of
    normal noise, of the same standard deviation."""
    link_error_m: float = 0.0
    """``PLAIN`` only: standard deviation of each link's own error, metres
    (:attr:`sim_harness.plain_sim.PlainConfig.link_error_m`)."""
    link_error_tau_s: float | None = None
    """``PLAIN`` only: correlation time of the link errors, seconds; None: constant over the run."""
    pair_rate_hz: tuple[float, float] | None = None
    """``PLAIN`` only: each pair ranges at a rate uniform in (low, high), Hz; None: the simulator's (5-15
    Hz)."""
    speed_m_s: float | None = None
    """Top speed of the moving robots, m/s; None: the simulator's (0.3 m/s). On the plain simulator the
    random walk's acceleration grows with it (:data:`FAST_ACCELERATION_PER_SPEED`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.simulator, Simulator):
            raise StressError(f"Cell.simulator must be a Simulator, got {self.simulator!r}")
        if isinstance(self.n_nodes, bool) or not isinstance(self.n_nodes, int) or self.n_nodes < 5:
            raise StressError(f"Cell.n_nodes must be an integer >= 5, got {self.n_nodes!r}")
        if self.fault_m is not None and not (math.isfinite(self.fault_m) and self.fault_m > 0):
            raise StressError(f"Cell.fault_m must be positive metres or None, got {self.fault_m!r}")
        if self.sign not in (1, -1):
            raise StressError(f"Cell.sign must be +1 or -1, got {self.sign!r}")
        if self.ramp_m_s is not None and not (math.isfinite(self.ramp_m_s) and self.ramp_m_s > 0):
            raise StressError(f"Cell.ramp_m_s must be a positive rate or None, got {self.ramp_m_s!r}")
        for name, kind in (
            ("onset", Onset),
            ("mobility", Mobility),
            ("placement", Placement),
            ("nlos", NlosCase),
        ):
            if not isinstance(getattr(self, name), kind):
                raise StressError(f"Cell.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")
        if not (math.isfinite(self.offset_m) and math.isfinite(self.nlos_mean_m) and self.nlos_mean_m >= 0):
            raise StressError(
                f"Cell offset {self.offset_m!r} and NLOS mean {self.nlos_mean_m!r} must be finite"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise StressError(f"Cell.dropout must be in [0, 1), got {self.dropout!r}")
        if isinstance(self.faulty, bool) or not isinstance(self.faulty, int) or self.faulty < 1:
            raise StressError(f"Cell.faulty must be a positive integer, got {self.faulty!r}")
        if self.noise_m is not None and not (math.isfinite(self.noise_m) and self.noise_m > 0):
            raise StressError(f"Cell.noise_m must be positive metres or None, got {self.noise_m!r}")
        if not (math.isfinite(self.link_error_m) and self.link_error_m >= 0):
            raise StressError(f"Cell.link_error_m must be finite metres >= 0, got {self.link_error_m!r}")
        tau = self.link_error_tau_s
        if tau is not None and not (math.isfinite(tau) and tau > 0 and self.link_error_m > 0):
            raise StressError(
                f"Cell.link_error_tau_s must be positive, with link errors, or None, got {tau!r}"
            )
        if self.speed_m_s is not None and not (math.isfinite(self.speed_m_s) and self.speed_m_s > 0):
            raise StressError(f"Cell.speed_m_s must be a positive speed or None, got {self.speed_m_s!r}")
        if self.pair_rate_hz is not None:
            rates = tuple(float(v) for v in self.pair_rate_hz)
            if len(rates) != 2 or not (math.isfinite(rates[1]) and 0 < rates[0] <= rates[1]):
                raise StressError(f"Cell.pair_rate_hz must be (low, high) > 0 Hz or None, got {rates!r}")
            object.__setattr__(self, "pair_rate_hz", rates)
        plain_only = (
            self.noise_m is not None
            or self.heavy_tails
            or self.link_error_m > 0
            or self.pair_rate_hz is not None
        )
        for name in ("noise_per_m", "raised_m", "dwell_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise StressError(f"Cell.{name} must be finite and >= 0, got {value!r}")
        firmware_only = any(
            (self.uncalibrated, self.signal_level, self.noise_per_m, self.raised_m, self.dwell_s)
        )
        if firmware_only and self.simulator is not Simulator.FIRMWARE:
            raise StressError(
                "Cell.uncalibrated, Cell.signal_level, Cell.noise_per_m, Cell.raised_m and Cell.dwell_s "
                "apply to the firmware simulator only"
            )
        if self.simulator is not Simulator.PLAIN and plain_only:
            raise StressError(
                "Cell.noise_m, Cell.heavy_tails, Cell.link_error_m and Cell.pair_rate_hz apply to the plain "
                "simulator only"
            )
        if self.faulty > max(1, max_alarms(self.n_nodes)):
            raise StressError(
                f"Cell.faulty: {self.faulty} faulty nodes of {self.n_nodes} are beyond what a swarm can "
                f"isolate (agent.estimation.temporal.max_alarms: {max_alarms(self.n_nodes)})"
            )
        object.__setattr__(self, "fault_s", tuple(float(v) for v in self.fault_s))
        object.__setattr__(self, "gap_s", tuple(float(v) for v in self.gap_s))

    @property
    def nominal(self) -> bool:
        """True for a cell without faults."""
        return self.fault_m is None

    @property
    def name(self) -> str:
        """A readable unique name: ``simulator/N/fault/onset/mobility[-placement]/nlos/offset`` and, where
        they differ from the base, ``drop``, ``noise``, ``t-noise``, ``fault`` and ``gap`` lengths."""
        parts = [self.simulator.value, f"N{self.n_nodes}"]
        if self.fault_m is None:
            parts.append("nominal")
        else:
            size = f"{'+' if self.sign > 0 else '-'}{_num(self.fault_m)}m"
            if self.ramp_m_s is not None:
                size += f"@{_num(self.ramp_m_s)}m/s"
            if self.faulty > 1:
                size = f"{self.faulty}x{size}"
            parts += [size, self.onset.value]
            where = self.mobility.value
            if self.placement is not Placement.ANY:
                where += f"-{self.placement.value}"
            parts.append(where)
        nlos = f"nlos-{self.nlos.value}"
        if self.nlos in (NlosCase.EXP, NlosCase.BLOCKED) and self.nlos_mean_m != BASE_NLOS_MEAN_M:
            nlos += _num(self.nlos_mean_m)
        if self.nlos_on_faulty and not self.nominal:
            nlos += "+faulty"
        parts += [nlos, f"off{_num(self.offset_m)}"]
        if self.uncalibrated:
            parts.append("uncal")
        if self.signal_level:
            parts.append("rsl")
        if self.noise_per_m:
            parts.append(f"far{_num(self.noise_per_m)}")
        if self.raised_m:
            parts.append(f"raised{_num(self.raised_m)}")
        if self.dwell_s:
            parts.append(f"dwell{_num(self.dwell_s)}")
        if self.speed_m_s is not None:
            parts.append(f"speed{_num(self.speed_m_s)}")
        if self.dropout:
            parts.append(f"drop{_num(self.dropout)}")
        if self.noise_m is not None:
            parts.append(f"noise{_num(self.noise_m)}")
        if self.heavy_tails:
            parts.append("t-noise")
        if self.pair_rate_hz is not None:
            parts.append(f"rate{_num(self.pair_rate_hz[0])}-{_num(self.pair_rate_hz[1])}Hz")
        if self.link_error_m:
            link = f"link{_num(self.link_error_m)}"
            if self.link_error_tau_s is not None:
                link += f"~{_num(self.link_error_tau_s)}s"
            parts.append(link)
        if not self.nominal and self.onset is Onset.MID:
            if self.fault_s != BASE_FAULT_S:
                parts.append(f"fault{_num(self.fault_s[0])}-{_num(self.fault_s[1])}s")
            if self.gap_s != BASE_GAP_S:
                parts.append(f"gap{_num(self.gap_s[0])}-{_num(self.gap_s[1])}s")
        return "/".join(parts)

    def axes(self) -> dict[str, Any]:
        """The cell's axis values as plain data (for the CSV and JSON files)."""
        data = asdict(self)
        return {
            k: (v.value if isinstance(v, Enum) else list(v) if isinstance(v, tuple) else v)
            for k, v in data.items()
        }

    def fault_plan(self, duration_s: float, exclude: Sequence[str]) -> FaultPlan | None:
        """The fault episodes of a run of ``duration_s`` seconds; ``exclude``: nodes never faulty."""
        if self.fault_m is None:
            return None
        from firmware.faults import ReplyTimingMode

        whole = (float(duration_s) + 1.0, float(duration_s) + 1.0)
        return FaultPlan(
            bias_m=(self.fault_m, self.fault_m),
            sign=BiasSign.POSITIVE if self.sign > 0 else BiasSign.NEGATIVE,
            nominal_s=self.gap_s,
            fault_s=whole if self.onset is Onset.START else self.fault_s,
            mode=ReplyTimingMode.CONSTANT if self.ramp_m_s is None else ReplyTimingMode.DRIFTING,
            ramp_rate_m_s=None if self.ramp_m_s is None else (self.ramp_m_s, self.ramp_m_s),
            candidates=STATIC_NODES if self.mobility is Mobility.STATIC else None,
            exclude=tuple(exclude),
            starts_faulty=self.onset is Onset.START,
            n_faulty=self.faulty,
            placement=self.placement,
        )


BASE_FAULT_S = (4.0, 8.0)
"""Fault episodes of the base condition, seconds (as the paper-like scenario)."""
BASE_GAP_S = (4.0, 8.0)
"""Nominal gaps of the base condition, seconds."""
BASE_NLOS_MEAN_M = 0.35
"""Mean bias of the exponential NLOS models in the base condition, metres."""
BASE = Cell()
"""The base condition every sweep varies: firmware simulator, 8 robots, +1 m steps on a moving node in
4-8 s episodes after 4-8 s gaps, narrow-gamma NLOS on node 5's links, no offset, no dropouts."""

SIZES_M = (0.1, 0.3, 0.6, 1.0, 2.0, 3.0)
"""Fault sizes of the size sweeps, metres."""
RAMPS_M_S = (0.05, 0.1, 0.3)
"""Ramp rates, m/s (ramp cells: 1 m faults in 10-20 s episodes)."""
RAMP_FAULT_S = (10.0, 20.0)
"""Episode length of the ramp cells, seconds: long enough for the slowest ramp to reach 0.5 m."""
OFFSETS_M = (0.1, 0.2, 0.4)
"""Common range offsets, metres."""
DROPOUTS = (0.1, 0.3)
"""Dropout probabilities."""
SWARM_SIZES = (6, 16, 32)
"""Swarm sizes besides the base 8."""
NOISES_M = (0.03, 0.15)
"""Range noise of the plain simulator's noise cells besides its 0.07 m, metres (a well-calibrated module in
line of sight reads within a few centimetres; a poor one, or a fast-moving robot, within decimetres)."""
NOISE_CELLS: tuple[dict[str, Any], ...] = (
    {"fault_m": None},
    {},
    {"fault_m": None, "nlos": NlosCase.EXP},
    {"fault_m": None, "nlos": NlosCase.BLOCKED},
    {"fault_m": 0.3},
)
"""The conditions (beside the base) of each noise level; the first two also with Student's t noise."""
LINK_ERROR_CELLS: tuple[dict[str, Any], ...] = (
    {"fault_m": None},
    {"fault_m": None, "nlos": NlosCase.NONE},
    {"fault_m": None, "n_nodes": 16},
    {},
    {"fault_m": 0.3},
    {"sign": -1},
    {"fault_m": 0.4, "onset": Onset.START},
    {"fault_m": 1.0, "onset": Onset.START},
)
"""The plain simulator's cells with link errors (:data:`LINK_ERROR_M` each, constant, at
:data:`LINK_ERROR_NOISE_M` of noise), as the bundled TIERS recording reads; the first, second and fourth
also with link errors that vary (correlation time :data:`LINK_ERROR_TAU_S`) at the simulator's noise."""
SPEED_CELLS: tuple[dict[str, Any], ...] = (
    {"fault_m": None},
    {"fault_m": None, "nlos": NlosCase.NONE},
    {},
    {"fault_m": 0.3},
    {"sign": -1},
    {"onset": Onset.START},
)
"""The conditions of each simulator with robots as fast as :data:`FAST_SPEED_M_S`."""
FAST_SPEED_M_S = 1.0
"""Top speed of the fast robots' cells, m/s (a wheeled research robot or a drone indoors; the base is a
TurtleBot's 0.3 m/s). A robot that turns or bounces at this speed changes its ranges' rates by up to
2 m/s."""
FAST_ACCELERATION_PER_SPEED = 2.0
"""On the plain simulator, the random walk's acceleration (standard deviation, m/s^2) per m/s of top speed
(1/s), at least the simulator's own: the fast robots reach their top speed in about half a second."""
SLOW_RANGING_HZ = (2.0, 5.0)
"""Pair rates of the plain simulator's slow-ranging cells, Hz (a bigger swarm's schedule, or modules
ranging for other tags too, gives each pair a few ranges a second)."""
SLOW_RANGING_CELLS: tuple[dict[str, Any], ...] = (
    {"fault_m": None},
    {"fault_m": None, "nlos": NlosCase.EXP},
    {"fault_m": None, "nlos": NlosCase.BLOCKED},
    {},
    {"fault_m": 0.3},
    {"onset": Onset.START},
)
"""The conditions of the plain simulator's cells with pairs ranging at :data:`SLOW_RANGING_HZ`."""
LINK_ERROR_M = 0.1
"""Standard deviation of the link errors of :data:`LINK_ERROR_CELLS`, metres (TIERS test1: 0.13 m from
link to link, less a common offset)."""
LINK_ERROR_NOISE_M = 0.03
"""Range noise of the constant-link-error cells, metres (TIERS test1: 0.027 m at the median link)."""
LINK_ERROR_TAU_S = 5.0
"""Correlation time of the varying link errors, seconds: a moving robot's multipath changes as it goes."""
BIG_SWARM_CELLS: dict[int, tuple[dict[str, Any], ...]] = {
    16: (
        {"nlos": NlosCase.EXP},
        {"nlos": NlosCase.BLOCKED},
        {"onset": Onset.START},
        {"fault_m": 0.3},
        {"sign": -1},
        {"fault_m": None, "nlos": NlosCase.EXP},
        {"fault_m": None, "nlos": NlosCase.BLOCKED},
    ),
    32: (
        {"onset": Onset.START},
        {"fault_m": None, "nlos": NlosCase.EXP},
        {"fault_m": None, "nlos": NlosCase.BLOCKED},
    ),
}
"""The conditions (beside the base) of the bigger swarms: NLOS models, an onset not seen, a small fault and
a negative one, and their nominal cells (a bigger swarm has as large a share of NLOS robots,
:func:`nlos_nodes`)."""


def _firmware_condition_cells(nominal_nlos: NlosCase) -> tuple[dict[str, Any], ...]:
    """The cells of a firmware-only condition: nominal with gamma NLOS, with ``nominal_nlos`` and with
    N = 16, the base, a small fault and one from the first frame."""
    return (
        {"fault_m": None},
        {"fault_m": None, "nlos": nominal_nlos},
        {"fault_m": None, "n_nodes": 16},
        {},
        {"fault_m": 0.3},
        {"onset": Onset.START},
    )


UNCALIBRATED_CELLS = _firmware_condition_cells(NlosCase.EXP)
"""The firmware simulator's cells with uncalibrated antenna delays (:attr:`Cell.uncalibrated`): modules
used as they come, whose per-node offsets (TIERS test1: +0.12 to +0.27 m per node) are no fault."""
SIGNAL_LEVEL_CELLS = UNCALIBRATED_CELLS
"""The firmware simulator's cells with the signal-level range bias left uncorrected
(:attr:`Cell.signal_level`): the same conditions as the uncalibrated ones."""
FAR_NOISE_PER_M = 0.01
"""Range noise growing with the link's length in the far-noise cells, metres per metre: 0.1 m more at 10 m
(:attr:`Cell.noise_per_m`)."""
FAR_NOISE_CELLS = _firmware_condition_cells(NlosCase.BLOCKED)
"""The firmware simulator's cells with range noise growing with the link's length (:data:`FAR_NOISE_PER_M`):
the base, its nominal cells (gamma and blocked NLOS, N = 16), a small fault and one from the first frame."""
RAISED_M = 1.5
"""How far static node 1's antenna stands above the others' in the raised cells (:attr:`Cell.raised_m`):
a tripod at a person's chest beside robots on the floor; its links read 0.14 m long at 8 m, 0.35 m at 3 m and
0.62 m at 1.5 m."""
RAISED_CELLS = UNCALIBRATED_CELLS
"""The firmware simulator's cells with one antenna raised (:data:`RAISED_M`): the same conditions as the
uncalibrated ones."""
DWELL_S = 3.0
"""Longest stop of a moving robot at each waypoint in the dwelling cells (:attr:`Cell.dwell_s`): robots that
stop and go, each start from standing a change of all its ranges' rates at once."""
DWELL_CELLS = (*_firmware_condition_cells(NlosCase.EXP), {"fault_m": None, "n_nodes": 32})
"""The firmware simulator's cells with robots that stop and go (:data:`DWELL_S`): the uncalibrated cells'
conditions, and nominal with 32 robots (in a big swarm some robot sets off in most seconds)."""
TWO_FAULTS = ((0.3, 1), (0.6, 1), (1.0, 1), (3.0, 1), (1.0, -1))
"""Sizes and signs of the cells with two nodes faulty together, in swarms of 10 (and at 1 m, with the
exponential and blocked NLOS models and from the first frame)."""


def matrix(quick: bool = False) -> tuple[Cell, ...]:
    """The cells of the stress matrix, without duplicates, in a fixed order.

    Full: for each simulator, size x sign x onset (6 x 2 x 2), size x NLOS model (6 x 4 besides gamma,
    the last one with NLOS on the faulty node's links too), ramps, short and long episodes and gaps, the
    faulty node static or on the hull or inside it, offsets, dropouts, on the firmware simulator modules used
    uncalibrated, the signal-level bias, noise growing with range, one antenna raised and robots that stop
    and go (:data:`UNCALIBRATED_CELLS`, :data:`SIGNAL_LEVEL_CELLS`, :data:`FAR_NOISE_CELLS`,
    :data:`RAISED_CELLS`, :data:`DWELL_CELLS`),
    swarm sizes, NLOS means, two nodes faulty together
    in a swarm of 10 (:data:`TWO_FAULTS`), bigger swarms under other conditions (:data:`BIG_SWARM_CELLS`),
    on the plain simulator range noise of other levels and Student's t noise (:data:`NOISES_M`,
    :data:`NOISE_CELLS`), links with errors of their own (:data:`LINK_ERROR_CELLS`) and pairs ranging a few
    times a second (:data:`SLOW_RANGING_CELLS`), robots faster than the base (:data:`SPEED_CELLS`), and the
    nominal cells (each NLOS model, each N, offsets, dropouts). Quick: ten cells per simulator.
    """
    cells: list[Cell] = []
    for sim in Simulator:
        base = replace(BASE, simulator=sim)
        if quick:
            cells += [
                base,
                replace(base, fault_m=3.0),
                replace(base, fault_m=0.3, sign=-1),
                replace(base, onset=Onset.START),
                replace(base, nlos=NlosCase.BLOCKED),
                replace(base, ramp_m_s=0.1, fault_s=RAMP_FAULT_S),
                replace(base, n_nodes=16),
                replace(base, fault_m=None),
                replace(base, fault_m=None, nlos=NlosCase.BLOCKED),
                replace(base, fault_m=None, offset_m=0.4),
            ]
            continue
        for size in SIZES_M:
            for sign in (1, -1):
                for onset in Onset:
                    cells.append(replace(base, fault_m=size, sign=sign, onset=onset))
        for size in SIZES_M:
            for nlos, on_faulty in (
                (NlosCase.NONE, False),
                (NlosCase.EXP, False),
                (NlosCase.BLOCKED, False),
                (NlosCase.EXP, True),
            ):
                cells.append(replace(base, fault_m=size, nlos=nlos, nlos_on_faulty=on_faulty))
        for rate in RAMPS_M_S:
            cells.append(replace(base, ramp_m_s=rate, fault_s=RAMP_FAULT_S))
        cells.append(replace(base, sign=-1, ramp_m_s=0.1, fault_s=RAMP_FAULT_S))
        cells += [
            replace(base, fault_s=(2.0, 3.0)),
            replace(base, fault_s=(15.0, 20.0)),
            replace(base, gap_s=(1.0, 2.0)),
            replace(base, gap_s=(8.0, 10.0)),
            replace(base, mobility=Mobility.STATIC),
        ]
        for placement in (Placement.HULL, Placement.INSIDE):
            for size in (0.3, 1.0):
                cells.append(replace(base, fault_m=size, placement=placement))
        cells += [replace(base, offset_m=o) for o in OFFSETS_M]
        cells += [replace(base, dropout=d) for d in DROPOUTS]
        if sim is Simulator.FIRMWARE:
            cells += [replace(base, uncalibrated=True, **axes) for axes in UNCALIBRATED_CELLS]
            cells += [replace(base, signal_level=True, **axes) for axes in SIGNAL_LEVEL_CELLS]
            cells += [replace(base, noise_per_m=FAR_NOISE_PER_M, **axes) for axes in FAR_NOISE_CELLS]
            cells += [replace(base, raised_m=RAISED_M, **axes) for axes in RAISED_CELLS]
            cells += [replace(base, dwell_s=DWELL_S, **axes) for axes in DWELL_CELLS]
        cells += [replace(base, n_nodes=n) for n in SWARM_SIZES]
        for n, conditions in BIG_SWARM_CELLS.items():
            cells += [replace(base, n_nodes=n, **axes) for axes in conditions]
        two = replace(base, n_nodes=10, faulty=2)
        cells += [replace(two, fault_m=size, sign=sign) for size, sign in TWO_FAULTS]
        cells += [replace(two, nlos=NlosCase.EXP), replace(two, nlos=NlosCase.BLOCKED)]
        cells.append(replace(two, onset=Onset.START))
        if sim is Simulator.PLAIN:
            for noise in NOISES_M:
                cells += [replace(base, noise_m=noise, **axes) for axes in NOISE_CELLS]
            cells += [replace(base, heavy_tails=True, **axes) for axes in NOISE_CELLS[:2]]
            linked = replace(base, noise_m=LINK_ERROR_NOISE_M, link_error_m=LINK_ERROR_M)
            cells += [replace(linked, **axes) for axes in LINK_ERROR_CELLS]
            varying = replace(base, link_error_m=LINK_ERROR_M, link_error_tau_s=LINK_ERROR_TAU_S)
            cells += [replace(varying, **LINK_ERROR_CELLS[k]) for k in (0, 1, 3)]
            cells += [replace(base, pair_rate_hz=SLOW_RANGING_HZ, **axes) for axes in SLOW_RANGING_CELLS]
        cells += [replace(base, nlos=NlosCase.EXP, nlos_mean_m=m) for m in (0.2, 0.5)]
        cells += [replace(base, speed_m_s=FAST_SPEED_M_S, **axes) for axes in SPEED_CELLS]
        nominal = replace(base, fault_m=None)
        cells += [replace(nominal, nlos=nlos) for nlos in NlosCase]
        cells += [replace(nominal, n_nodes=n) for n in SWARM_SIZES]
        cells += [replace(nominal, offset_m=o) for o in (0.2, 0.4)]
        cells += [replace(nominal, dropout=0.3), replace(nominal, nlos=NlosCase.EXP, nlos_mean_m=0.5)]
    unique: dict[str, Cell] = {}
    for cell in cells:
        unique.setdefault(cell.name, cell)
    return tuple(unique.values())


def select_cells(cells: Iterable[Cell], pattern: str | None) -> tuple[Cell, ...]:
    """The cells whose name matches the regular expression ``pattern`` (``re.search``); all for None.

    Raises:
        StressError: an invalid expression, or one that matches no cell.
    """
    cells = tuple(cells)
    if pattern is None:
        return cells
    try:
        rx = re.compile(pattern)
    except re.error as exc:
        raise StressError(f"--cells: invalid regular expression {pattern!r}: {exc}") from exc
    chosen = tuple(c for c in cells if rx.search(c.name))
    if not chosen:
        raise StressError(
            f"--cells {pattern!r} matches none of the {len(cells)} cells (e.g. {cells[0].name})"
        )
    return chosen


# -- one run ---------------------------------------------------------------------------------------------


def run_seed(cell: Cell, repetition: int, base_seed: int = 0) -> int:
    """The seed of repetition ``repetition`` of ``cell``: fixed by the cell's name, the repetition and the
    base seed (stable across processes and Python versions)."""
    entropy = [zlib.crc32(cell.name.encode("utf-8")), int(repetition), int(base_seed)]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


def firmware_scenario(cell: Cell, duration_s: float) -> Scenario:
    """The :class:`sim_harness.scenarios.Scenario` of a firmware cell."""
    n = cell.n_nodes
    marked = nlos_nodes(n)
    if cell.nlos is NlosCase.NONE:
        radio = RadioConfig()
    elif cell.nlos is NlosCase.GAMMA:
        radio = replace(NLOS_RADIO, nlos_nodes=frozenset(marked))
    else:
        radio = RadioConfig(
            nlos_model=NlosModel.EPISODES if cell.nlos is NlosCase.EXP else NlosModel.BLOCKED,
            nlos_bias_distribution=NlosBias.EXPONENTIAL,
            nlos_bias_mean_m=cell.nlos_mean_m,
            nlos_dwell_s=NLOS_DWELL_S,
            los_dwell_s=LOS_DWELL_S,
            nlos_blocked_share=BLOCKED_SHARE,
            nlos_nodes=frozenset(marked),
        )
    radio = replace(
        radio,
        range_offset_m=cell.offset_m,
        dropout_probability=cell.dropout,
        antenna_delays_calibrated=not cell.uncalibrated,
        signal_level_bias=cell.signal_level,
        range_noise_per_m=cell.noise_per_m,
    )
    raised = ((STATIC_NODES[0], cell.raised_m),) if cell.raised_m else ()
    return Scenario(
        name=cell.name,
        description=f"stress cell {cell.name}",
        n_nodes=n,
        duration_s=float(duration_s),
        radio=radio,
        fault_plan=cell.fault_plan(duration_s, marked),
        static_nodes=STATIC_NODES,
        nlos_on_faulty=cell.nlos_on_faulty and cell.nlos is not NlosCase.NONE,
        antenna_heights=raised,
        dwell_s=cell.dwell_s,
        **({} if cell.speed_m_s is None else {"max_speed": cell.speed_m_s}),
    )


def plain_config(cell: Cell, duration_s: float) -> Any:
    """The :class:`sim_harness.plain_sim.PlainConfig` of a plain cell."""
    from sim_harness.plain_sim import Noise, PlainConfig, PlainNlos

    marked = nlos_nodes(cell.n_nodes)
    motion: dict[str, float] = {}
    if cell.speed_m_s is not None:
        acceleration = max(PlainConfig.acceleration_sd_m_s2, FAST_ACCELERATION_PER_SPEED * cell.speed_m_s)
        motion = {"max_speed": cell.speed_m_s, "acceleration_sd_m_s2": acceleration}
    nlos = {
        NlosCase.NONE: PlainNlos.NONE,
        NlosCase.GAMMA: PlainNlos.EPISODES,
        NlosCase.EXP: PlainNlos.EPISODES,
        NlosCase.BLOCKED: PlainNlos.BLOCKED,
    }[cell.nlos]
    gamma = cell.nlos is NlosCase.GAMMA
    return PlainConfig(
        name=cell.name,
        description=f"stress cell {cell.name}",
        n_nodes=cell.n_nodes,
        duration_s=float(duration_s),
        static_nodes=STATIC_NODES,
        range_offset_m=cell.offset_m,
        dropout_probability=cell.dropout,
        **({} if cell.noise_m is None else {"sigma_m": cell.noise_m}),
        noise=Noise.STUDENT_T if cell.heavy_tails else Noise.GAUSSIAN,
        link_error_m=cell.link_error_m,
        link_error_tau_s=cell.link_error_tau_s,
        **({} if cell.pair_rate_hz is None else {"pair_rate_hz": cell.pair_rate_hz}),
        **motion,
        nlos=nlos,
        nlos_nodes=marked,
        nlos_on_faulty=cell.nlos_on_faulty and cell.nlos is not NlosCase.NONE,
        nlos_bias=NlosBias.GAMMA if gamma else NlosBias.EXPONENTIAL,
        nlos_bias_mean_m=GAMMA_MEAN_M if gamma else cell.nlos_mean_m,
        nlos_bias_std_m=GAMMA_STD_M,
        nlos_dwell_s=NLOS_DWELL_S,
        los_dwell_s=PLAIN_GAMMA_LOS_DWELL_S if gamma else LOS_DWELL_S,
        nlos_blocked_share=BLOCKED_SHARE,
        fault_plan=cell.fault_plan(duration_s, marked),
    )


def simulate_cell(cell: Cell, seed: int, duration_s: float) -> Any:
    """Simulate one run of ``cell``: a :class:`sim_harness.simulate.SimulationResult` or a
    :class:`sim_harness.plain_sim.PlainResult` (both have ``measurements``, ``truth_rows()``,
    ``label_rows()``, ``observability`` and ``sigma``)."""
    if cell.simulator is Simulator.FIRMWARE:
        from sim_harness.simulate import simulate

        return simulate(firmware_scenario(cell, duration_s), seed)
    from sim_harness import plain_sim

    return plain_sim.simulate(plain_config(cell, duration_s), seed)


def _write_result(cell: Cell, result: Any, directory: Path) -> None:
    if cell.simulator is Simulator.FIRMWARE:
        from sim_harness.simulate import write_run
    else:
        from sim_harness.plain_sim import write_run
    write_run(result, directory)


@dataclass(frozen=True)
class RunNumbers:
    """What one run of a cell contributes to the cell's numbers (counts, so that runs pool exactly)."""

    cell: str
    """Cell name."""
    repetition: int
    """Repetition index."""
    seed: int
    """Run seed."""
    frames: int
    """Frames scored."""
    fault_frames: int
    """Frames with a labelled fault."""
    nominal_frames: int
    """Frames without one."""
    false_exclusions: int
    """Nominal frames with any exclusion."""
    right: int
    """Fault frames excluding only faulty nodes (and some)."""
    wrong: int
    """Fault frames excluding an honest node."""
    observable_frames: int
    """Fault frames at >= OBSERVABLE_SIGMA."""
    right_observable: int
    """Of those, right."""
    clear_frames: int
    """Fault frames at >= CLEARLY_OBSERVABLE_SIGMA."""
    right_clear: int
    """Of those, right."""
    observable_onsets: int
    """Fault intervals with an observable frame."""
    onset_latencies: tuple[float, ...]
    """Frames from each such interval's first observable frame to the first frame excluding its faulty
    nodes (``inf``: never in the interval)."""
    rmse_m: float | None
    """RMSE of the honest nodes over all frames, metres."""
    rmse_samples: int
    """Its samples."""
    crb_rms_m: float | None
    """RMS Cramer-Rao bound of those frames, metres."""
    crb_frames: int
    """Frames behind it."""
    release_frames: float | None
    """Median release latency in frames, when the score gives one."""
    seconds: float
    """Wall time of the run (simulation, replay and scoring)."""
    cpu_seconds: float = 0.0
    """Processor time of the run in its process, seconds (unlike the wall time, not stretched by other
    work on the machine)."""


def _count(pct: float | None, n: int) -> int:
    return 0 if pct is None or n == 0 else round(pct * n / 100.0)


def _release_frames(score: Score) -> float | None:
    """The score's median release latency in frames, if this version of the score computes one
    (``score.release.median_frames`` or ``score.latency.release_median_frames``)."""
    release = getattr(score, "release", None)
    if release is not None:
        value = getattr(release, "median_frames", None)
    else:
        value = getattr(score.latency, "release_median_frames", None)
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def onset_latencies(
    times: Sequence[float],
    faulty: Sequence[frozenset[str]],
    excluded: Sequence[frozenset[str]],
    observability: Sequence[float | None],
) -> list[float]:
    """Onset latency in frames of every fault interval that becomes observable.

    An interval is a maximal run of consecutive frames with the same non-empty faulty set; its observable
    onset is its first frame at >= OBSERVABLE_SIGMA. The latency is the number of frames from there to the
    first frame of the interval whose excluded set holds the faulty set (0 when one at or before the
    onset does), ``inf`` when none does.
    """
    out: list[float] = []
    k, n = 0, len(times)
    while k < n:
        if not faulty[k]:
            k += 1
            continue
        start = k
        while k < n and faulty[k] == faulty[start]:
            k += 1
        seen = next((j for j in range(start, k) if (observability[j] or 0.0) >= OBSERVABLE_SIGMA), None)
        if seen is None:
            continue
        hit = next((j for j in range(start, k) if faulty[start] <= excluded[j]), None)
        out.append(math.inf if hit is None else float(max(0, hit - seen)))
    return out


def _nearest(times: Sequence[float], table: Mapping[float, float], tolerance: float) -> list[float | None]:
    if not table:
        return [None] * len(times)
    keys = np.array(sorted(table))
    values = [table[k] for k in keys.tolist()]
    ts = np.asarray(times, dtype=float)
    right = np.clip(np.searchsorted(keys, ts), 0, keys.size - 1)
    left = np.clip(right - 1, 0, keys.size - 1)
    near = np.where(np.abs(keys[left] - ts) <= np.abs(keys[right] - ts), left, right)
    return [
        values[j] if abs(keys[j] - t) <= tolerance else None for j, t in zip(near.tolist(), ts, strict=True)
    ]


def run_numbers(
    cell: Cell,
    repetition: int,
    seed: int,
    result: Any,
    frames: Sequence[logs.FrameRecord],
    seconds: float,
    cpu_seconds: float = 0.0,
) -> RunNumbers:
    """Score one replayed run with :func:`sim_harness.score.score_frames` and keep its counts."""
    truth = logs.Truth.from_rows(result.truth_rows())
    labels = logs.Labels.from_rows(result.label_rows())
    observability = dict(result.observability)
    # Both simulators label their rounds (the plain one its grid) by the faults at the start, so a change
    # is recorded up to one round late, as ``score`` takes it from meta.json.
    firmware = cell.simulator is Simulator.FIRMWARE
    rate = result.scenario.round_rate_hz if firmware else result.config.grid_rate_hz
    lag = 1.0 / float(rate)
    score = score_frames(frames, truth, labels, result.sigma, observability=observability, label_lag_s=lag)
    ordered = sorted(frames, key=lambda f: f.t)
    times = [float(f.t) for f in ordered]
    period = score.latency.frame_period_s or 0.1
    latencies = onset_latencies(
        times,
        [labels.faulty_at(t) for t in times],
        [frozenset(f.excluded) for f in ordered],
        _nearest(times, observability, 0.5 * period + 1e-9),
    )
    ob = score.observability
    overall = score.position.overall
    return RunNumbers(
        cell=cell.name,
        repetition=repetition,
        seed=seed,
        frames=score.frames,
        fault_frames=score.fault.frames,
        nominal_frames=score.nominal.frames,
        false_exclusions=score.nominal.false_alarms,
        right=score.fault.right,
        wrong=score.fault.other,
        observable_frames=0 if ob is None else ob.observable_frames,
        right_observable=0 if ob is None else _count(ob.right_pct_observable, ob.observable_frames),
        clear_frames=0 if ob is None else ob.clear_frames,
        right_clear=0 if ob is None else _count(ob.right_pct_clear, ob.clear_frames),
        observable_onsets=len(latencies),
        onset_latencies=tuple(latencies),
        rmse_m=overall.rmse_m,
        rmse_samples=overall.samples,
        crb_rms_m=overall.crb_rms_m,
        crb_frames=overall.frames,
        release_frames=_release_frames(score),
        seconds=seconds,
        cpu_seconds=cpu_seconds,
    )


@dataclass(frozen=True)
class _Job:
    cell: Cell
    repetition: int
    seed: int
    duration_s: float
    frame_config: Any
    keep_dir: str | None


def _run_job(job: _Job) -> RunNumbers:
    """Simulate, replay and score one run (in a worker process, or in this one)."""
    from agent.replay import replay

    started, cpu = time.perf_counter(), time.process_time()
    result = simulate_cell(job.cell, job.seed, job.duration_s)
    # Ranges as ranges.csv holds them (to 1e-6 m), so that replaying a kept run gives the same frames.
    measurements = [replace(m, range_m=float(f"{m.range_m:.6f}")) for m in result.measurements]
    log = logs.RangeLog(tuple(measurements), source=f"{job.cell.name} seed {job.seed}")
    frames = list(replay(log, job.frame_config))
    if job.keep_dir is not None:
        directory = Path(job.keep_dir)
        _write_result(job.cell, result, directory)
        logs.write_frames(directory / "frames.jsonl", frames)
    return run_numbers(
        job.cell,
        job.repetition,
        job.seed,
        result,
        frames,
        time.perf_counter() - started,
        time.process_time() - cpu,
    )


def _init_worker() -> None:
    from agent.threads import limit_blas_threads

    limit_blas_threads()


# -- pooling ---------------------------------------------------------------------------------------------


TARGETS: Mapping[str, tuple[str, float]] = {
    "fe_pct": ("<=", 1.0),
    "right_clear_pct": (">=", 95.0),
    "right_observable_pct": (">=", 90.0),
    "onset_frames": ("<=", 2.0),
}
"""Target of each metric: ``(direction, value)``; a cell misses it when its value is on the wrong side."""
_MARGIN_SCALE = {"fe_pct": 5.0, "right_clear_pct": 20.0, "right_observable_pct": 20.0, "onset_frames": 5.0}
"""How far from the target (in the metric's unit) the heat map's colour saturates."""


def _pct(part: int, whole: int) -> float | None:
    return 100.0 * part / whole if whole else None


@dataclass(frozen=True)
class CellResult:
    """The pooled numbers of one cell (percentages None when their denominator is 0)."""

    cell: Cell
    """The cell."""
    name: str
    """Its name."""
    runs: tuple[RunNumbers, ...]
    """Every run of the cell."""
    frames: int
    """Frames scored."""
    fault_frames: int
    """Fault frames."""
    nominal_frames: int
    """Nominal frames."""
    fe_pct: float | None
    """False exclusions: nominal frames with an exclusion, % of the nominal frames."""
    wrong_pct: float | None
    """Fault frames with an honest node excluded, % of the fault frames."""
    right_pct: float | None
    """Right, % of the fault frames."""
    observable_frames: int
    """Fault frames at >= OBSERVABLE_SIGMA."""
    right_observable_pct: float | None
    """Right, % of those."""
    clear_frames: int
    """Fault frames at >= CLEARLY_OBSERVABLE_SIGMA."""
    right_clear_pct: float | None
    """Right, % of those."""
    observable_onsets: int
    """Fault intervals that became observable."""
    onsets_detected: int
    """Of those, detected within the interval."""
    onset_frames: float | None
    """Median onset latency over the observable onsets, frames (``inf`` when most were missed)."""
    rmse_over_crb: float | None
    """Pooled RMSE of the honest nodes over the pooled RMS Cramer-Rao bound."""
    release_frames: float | None
    """Median of the runs' median release latencies, frames (when the score gives them)."""
    misses: tuple[str, ...]
    """Metrics whose target the cell misses (keys of :data:`TARGETS`)."""
    seconds: float
    """Wall time of all the cell's runs, seconds."""
    cpu_seconds: float = 0.0
    """Processor time of all the cell's runs, seconds."""

    def metric(self, key: str) -> float | None:
        """The value of a metric by its key (``fe_pct``, ``right_clear_pct``, ...)."""
        return getattr(self, key)


def _misses(values: Mapping[str, float | None]) -> tuple[str, ...]:
    out = []
    for key, (direction, target) in TARGETS.items():
        value = values.get(key)
        if value is None:
            continue
        if (direction == "<=" and value > target) or (direction == ">=" and value < target):
            out.append(key)
    return tuple(out)


def pool(cell: Cell, runs: Sequence[RunNumbers]) -> CellResult:
    """Pool the runs of one cell."""
    total = {f: sum(getattr(r, f) for r in runs) for f in (
        "frames", "fault_frames", "nominal_frames", "false_exclusions", "right", "wrong",
        "observable_frames", "right_observable", "clear_frames", "right_clear", "observable_onsets",
    )}  # fmt: skip
    latencies = [x for r in runs for x in r.onset_latencies]
    onset = float(np.median(latencies)) if latencies else None
    mse = [(r.rmse_m**2, r.rmse_samples) for r in runs if r.rmse_m is not None and r.rmse_samples]
    crb = [(r.crb_rms_m**2, r.crb_frames) for r in runs if r.crb_rms_m is not None and r.crb_frames]
    ratio = None
    if mse and crb:
        rmse = math.sqrt(sum(v * n for v, n in mse) / sum(n for _, n in mse))
        bound = math.sqrt(sum(v * n for v, n in crb) / sum(n for _, n in crb))
        ratio = rmse / bound if bound > 0 else None
    releases = [r.release_frames for r in runs if r.release_frames is not None]
    values = {
        "fe_pct": _pct(total["false_exclusions"], total["nominal_frames"]),
        "wrong_pct": _pct(total["wrong"], total["fault_frames"]),
        "right_pct": _pct(total["right"], total["fault_frames"]),
        "right_observable_pct": _pct(total["right_observable"], total["observable_frames"]),
        "right_clear_pct": _pct(total["right_clear"], total["clear_frames"]),
        "onset_frames": onset,
    }
    return CellResult(
        cell=cell,
        name=cell.name,
        runs=tuple(sorted(runs, key=lambda r: r.repetition)),
        frames=total["frames"],
        fault_frames=total["fault_frames"],
        nominal_frames=total["nominal_frames"],
        observable_frames=total["observable_frames"],
        clear_frames=total["clear_frames"],
        observable_onsets=total["observable_onsets"],
        onsets_detected=sum(1 for x in latencies if math.isfinite(x)),
        rmse_over_crb=ratio,
        release_frames=float(np.median(releases)) if releases else None,
        misses=_misses(values),
        seconds=sum(r.seconds for r in runs),
        cpu_seconds=sum(r.cpu_seconds for r in runs),
        **values,
    )


def worst_first(results: Iterable[CellResult]) -> list[CellResult]:
    """Cells ordered worst first: most false exclusions (% of nominal frames; none counts as 0), then the
    lowest right on observable frames (none counts as best), then by name."""

    def key(r: CellResult) -> tuple[float, float, str]:
        fe = r.fe_pct if r.fe_pct is not None else 0.0
        obs = r.right_observable_pct if r.right_observable_pct is not None else math.inf
        return (-fe, obs, r.name)

    return sorted(results, key=key)


# -- table, files, figure --------------------------------------------------------------------------------


_LABELS = {
    "fe_pct": "FE %",
    "wrong_pct": "wrong %",
    "right_pct": "right %",
    "right_observable_pct": "right obs %",
    "right_clear_pct": "right clear %",
    "onset_frames": "onset [frames]",
    "rmse_over_crb": "RMSE/CRB",
    "release_frames": "release [frames]",
}
"""Column label of each metric."""


def _fmt(value: float | None, digits: int = 1) -> str:
    if value is None:
        return "-"
    if math.isinf(value):
        return "miss"
    return f"{value:.{digits}f}"


def format_table(results: Sequence[CellResult]) -> str:
    """The cells (in the given order) as a Markdown table; missed targets are marked ``!``."""
    lines = [
        "| # | cell | runs | FE % (nominal frames) | wrong % | right % | right obs % (frames) | "
        "right clear % (frames) | onset [frames] (detected/onsets) | RMSE/CRB | release [frames] | misses |",
        "|" + "---|" * 12,
    ]

    def mark(r: CellResult, key: str, text: str) -> str:
        return f"**{text}!**" if key in r.misses else text

    for k, r in enumerate(results, 1):
        fe = mark(r, "fe_pct", _fmt(r.fe_pct)) + f" ({r.nominal_frames})"
        obs = mark(r, "right_observable_pct", _fmt(r.right_observable_pct, 0)) + f" ({r.observable_frames})"
        clear = mark(r, "right_clear_pct", _fmt(r.right_clear_pct, 0)) + f" ({r.clear_frames})"
        onset = (
            mark(r, "onset_frames", _fmt(r.onset_frames)) + f" ({r.onsets_detected}/{r.observable_onsets})"
        )
        misses = ", ".join(_LABELS[m].split(" [")[0] for m in r.misses) or "-"
        lines.append(
            f"| {k} | {r.name} | {len(r.runs)} | {fe} | {_fmt(r.wrong_pct)} | {_fmt(r.right_pct, 0)} | "
            f"{obs} | {clear} | {onset} | {_fmt(r.rmse_over_crb, 2)} | {_fmt(r.release_frames)} | {misses} |"
        )
    return "\n".join(lines)


def _targets_text() -> str:
    return (
        f"Targets: false exclusions <= {TARGETS['fe_pct'][1]:g} % of nominal frames; right >= "
        f"{TARGETS['right_clear_pct'][1]:g} % on clearly observable (>= {CLEARLY_OBSERVABLE_SIGMA:g} sigma) "
        f"and >= {TARGETS['right_observable_pct'][1]:g} % on observable (>= {OBSERVABLE_SIGMA:g} sigma) "
        f"frames; median onset latency <= {TARGETS['onset_frames'][1]:g} frames. Worst cell first (most "
        "false exclusions, then lowest right on observable frames); **bold!** marks a missed target. wrong = "
        "fault frames with an honest node excluded."
    )


def margin(key: str, value: float | None) -> float:
    """Signed distance of a metric to its target, scaled to [-1, 1] (positive: target met; NaN: no target
    or no value)."""
    if value is None or key not in TARGETS:
        return math.nan
    direction, target = TARGETS[key]
    if math.isinf(value):
        return -1.0
    delta = (value - target) if direction == ">=" else (target - value)
    return float(np.clip(delta / _MARGIN_SCALE[key], -1.0, 1.0))


def plot_heatmap(results: Sequence[CellResult], path: str | Path) -> Path:
    """``stress.png``: one row per cell (in the given order), one column per metric, coloured by the
    margin to the metric's target (green met, red missed, grey no target), values written in."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(_LABELS)
    grid = np.array([[margin(k, r.metric(k)) for k in keys] for r in results]).reshape(
        len(results), len(keys)
    )
    height = max(2.5, 0.22 * len(results) + 1.4)
    fig, ax = plt.subplots(figsize=(11.5, height))
    cmap = matplotlib.colormaps["RdYlGn"].with_extremes(bad="#dddddd")
    ax.imshow(
        np.ma.masked_invalid(grid), cmap=cmap, vmin=-1.0, vmax=1.0, aspect="auto", interpolation="nearest"
    )
    for i, r in enumerate(results):
        for j, k in enumerate(keys):
            digits = 2 if k == "rmse_over_crb" else 0 if k.startswith("right") else 1
            ax.text(j, i, _fmt(r.metric(k), digits), ha="center", va="center", fontsize=6.5)
    ax.set_xticks(range(len(keys)), [_LABELS[k] for k in keys], fontsize=8)
    ax.xaxis.tick_top()
    ax.set_yticks(range(len(results)), [r.name for r in results], fontsize=6.5)
    ax.set_title("Detection stress matrix, worst cell first (colour: margin to target)", fontsize=10, pad=22)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _csv_row(rank: int, r: CellResult) -> dict[str, Any]:
    row: dict[str, Any] = {"rank": rank, "cell": r.name, "runs": len(r.runs)}
    row.update({k: r.metric(k) for k in _LABELS})
    row.update(
        frames=r.frames,
        fault_frames=r.fault_frames,
        nominal_frames=r.nominal_frames,
        observable_frames=r.observable_frames,
        clear_frames=r.clear_frames,
        observable_onsets=r.observable_onsets,
        onsets_detected=r.onsets_detected,
        misses=";".join(r.misses),
        seconds=round(r.seconds, 2),
        cpu_seconds=round(r.cpu_seconds, 2),
    )
    row.update({f"axis_{k}": v for k, v in r.cell.axes().items()})
    return row


def _json_value(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_value(v) for v in value]
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


@dataclass(frozen=True)
class StressSettings:
    """How the matrix was run."""

    seeds: int
    """Runs per cell."""
    duration_s: float
    """Length of each run, seconds."""
    base_seed: int
    """Base seed of :func:`run_seed`."""
    processes: int
    """Worker processes."""
    quick: bool = False
    """The quick matrix."""
    frame_config: str = ""
    """The replay configuration, as text."""


@dataclass(frozen=True)
class StressResult:
    """Every cell's numbers, worst first, and what was written."""

    results: tuple[CellResult, ...]
    """The cells, worst first."""
    settings: StressSettings
    """How they were run."""
    table: str
    """The Markdown table (worst first)."""
    elapsed_s: float
    """Wall time of the runs, seconds."""
    cpu_s: float = 0.0
    """Processor time of every run together, seconds (the wall time on K free cores is about this over
    K)."""
    files: tuple[Path, ...] = field(default_factory=tuple)
    """Files written (empty until :func:`write_outputs`)."""


def write_outputs(result: StressResult, out_dir: str | Path) -> StressResult:
    """Write ``stress.csv``, ``stress.json``, ``stress.md`` and ``stress.png`` into ``out_dir``.

    Raises:
        StressError: a file cannot be written.
    """
    out = Path(out_dir)
    paths = (out / "stress.csv", out / "stress.json", out / "stress.md", out / "stress.png")
    rows = [_csv_row(k, r) for k, r in enumerate(result.results, 1)]
    s = result.settings
    header = (
        f"# Detection stress matrix: {len(result.results)} cells, {s.seeds} run(s) of {s.duration_s:g} s "
        f"each, base seed {s.base_seed}; {result.elapsed_s:.0f} s on {s.processes} process(es), "
        f"{result.cpu_s:.0f} s of processor time"
    )
    data = {
        "settings": asdict(s),
        "targets": {k: {"direction": d, "value": v} for k, (d, v) in TARGETS.items()},
        "elapsed_s": result.elapsed_s,
        "cpu_s": result.cpu_s,
        "cells": [
            {**row, "axes": r.cell.axes(), "run_numbers": [asdict(x) for x in r.runs]}
            for row, r in zip(rows, result.results, strict=True)
        ],
    }
    try:
        out.mkdir(parents=True, exist_ok=True)
        with paths[0].open("w", encoding="utf-8", newline="") as stream:
            writer = csv.DictWriter(
                stream, fieldnames=list(rows[0]) if rows else ["rank"], lineterminator="\n"
            )
            writer.writeheader()
            writer.writerows(
                {k: ("inf" if isinstance(v, float) and math.isinf(v) else v) for k, v in row.items()}
                for row in rows
            )
        paths[1].write_text(json.dumps(_json_value(data), indent=1) + "\n", encoding="utf-8")
        paths[2].write_text(f"{header}\n\n{_targets_text()}\n\n{result.table}\n", encoding="utf-8")
        plot_heatmap(result.results, paths[3])
    except OSError as exc:
        raise StressError(f"cannot write the stress files to {out}: {exc}") from exc
    return replace(result, files=paths)


# -- running ---------------------------------------------------------------------------------------------


FULL_SEEDS = 3
"""Runs per cell of the full matrix."""
FULL_DURATION_S = 40.0
"""Length of each run of the full matrix, seconds."""
QUICK_SEEDS = 2
"""Runs per cell with ``--quick``."""
QUICK_DURATION_S = 20.0
"""Length of each run with ``--quick``, seconds."""
DEFAULT_PROCESSES = 2
"""Worker processes unless told."""


def _cost(job: _Job) -> float:
    return job.cell.n_nodes**2 * job.duration_s


def run_stress(
    cells: Sequence[Cell],
    frame_config: Any = None,
    *,
    seeds: int = FULL_SEEDS,
    duration_s: float = FULL_DURATION_S,
    base_seed: int = 0,
    processes: int = DEFAULT_PROCESSES,
    progress: bool = True,
    out_dir: str | Path | None = None,
    keep_runs: bool = False,
    quick: bool = False,
) -> StressResult:
    """Run every cell ``seeds`` times, score and pool them; write the files when ``out_dir`` is given.

    Args:
        cells: the cells (e.g. :func:`matrix`).
        frame_config: the :class:`agent.tracker.FrameConfig` to replay with; default the one ``uwb-swarm
            replay`` uses (:func:`agent.cli.default_frame_config`).
        seeds: runs per cell.
        duration_s: length of each run, seconds.
        base_seed: base seed of every run seed (:func:`run_seed`).
        processes: worker processes (1: all in this process).
        progress: a progress bar on stderr.
        out_dir: where to write the files (None: nothing is written).
        keep_runs: also write every run directory and its frames under ``out_dir/runs/``.
        quick: recorded in the settings.

    Raises:
        StressError: bad arguments, or a run that failed (naming the cell and seed).
    """
    from agent.cli import default_frame_config

    cells = tuple(cells)
    if not cells:
        raise StressError("no cells to run")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise StressError(f"seeds must be a positive integer, got {seeds!r}")
    if isinstance(processes, bool) or not isinstance(processes, int) or processes < 1:
        raise StressError(f"processes must be a positive integer, got {processes!r}")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise StressError(f"duration must be a positive number of seconds, got {duration_s!r}")
    if keep_runs and out_dir is None:
        raise StressError("keep_runs needs an output directory")
    config = default_frame_config() if frame_config is None else frame_config
    runs_dir = None if out_dir is None else Path(out_dir) / "runs"
    jobs = [
        _Job(
            cell,
            rep,
            run_seed(cell, rep, base_seed),
            float(duration_s),
            config,
            None
            if not keep_runs or runs_dir is None
            else str(runs_dir / cell.name.replace("/", "_") / str(rep)),
        )
        for cell in cells
        for rep in range(seeds)
    ]
    jobs.sort(key=_cost, reverse=True)  # the longest first, so that no worker is left with one at the end
    started = time.perf_counter()
    numbers: dict[str, list[RunNumbers]] = {c.name: [] for c in cells}
    with _bar(progress, len(jobs)) as advance:
        if processes == 1:
            for job in jobs:
                numbers[job.cell.name].append(_checked(job, lambda job=job: _run_job(job)))
                advance()
        else:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(
                max_workers=processes,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
            ) as executor:
                futures = {executor.submit(_run_job, job): job for job in jobs}
                for future in as_completed(futures):
                    job = futures[future]
                    numbers[job.cell.name].append(_checked(job, future.result))
                    advance()
    elapsed = time.perf_counter() - started
    results = tuple(worst_first(pool(c, numbers[c.name]) for c in cells))
    settings = StressSettings(
        seeds=seeds,
        duration_s=float(duration_s),
        base_seed=base_seed,
        processes=processes,
        quick=quick,
        frame_config=repr(config),
    )
    result = StressResult(
        results=results,
        settings=settings,
        table=format_table(results),
        elapsed_s=elapsed,
        cpu_s=sum(r.cpu_seconds for r in results),
    )
    return result if out_dir is None else write_outputs(result, out_dir)


def run_repetition(
    name: str,
    repetition: int,
    base_seed: int = 0,
    duration_s: float = FULL_DURATION_S,
    frame_config: Any = None,
) -> RunNumbers:
    """Simulate, replay and score repetition ``repetition`` of the cell named ``name`` alone, in this
    process, as :func:`run_stress` runs it (the same seed, default frame configuration ``replay``'s).

    Raises:
        StressError: no cell of the matrix has that name.
    """
    chosen = [c for c in matrix() if c.name == name]
    if not chosen:
        raise StressError(f"no stress cell named {name!r}")
    from agent.cli import default_frame_config

    config = default_frame_config() if frame_config is None else frame_config
    cell = chosen[0]
    seed = run_seed(cell, repetition, base_seed)
    return _run_job(_Job(cell, repetition, seed, float(duration_s), config, None))


def _checked(job: _Job, call: Callable[[], RunNumbers]) -> RunNumbers:
    try:
        return call()
    except StressError:
        raise
    except Exception as exc:
        raise StressError(
            f"run {job.repetition} of cell {job.cell.name} (seed {job.seed}) failed: {exc}"
        ) from exc


class _bar:
    """A tqdm progress bar over the runs on stderr (a no-op when disabled)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self._enabled, self._total, self._bar = enabled, total, None

    def __enter__(self) -> Callable[[], None]:
        if not self._enabled:
            return lambda: None
        from tqdm import tqdm

        self._bar = tqdm(total=self._total, desc="stress", unit="run", leave=False, file=sys.stderr)
        return lambda: self._bar.update(1)

    def __exit__(self, *exc: object) -> None:
        if self._bar is not None:
            self._bar.close()


# -- command line ----------------------------------------------------------------------------------------


DEFAULT_OUT = "experiment-stress"
"""Output directory of ``uwb-swarm experiment stress`` unless told."""


def run_cli(args: argparse.Namespace) -> int:
    """Runner of ``uwb-swarm experiment stress`` (the arguments of
    :func:`sim_harness.experiment.add_experiment`)."""
    from agent.cli import CliError

    out = DEFAULT_OUT if args.out in (None, "experiment-paper") else args.out
    quick = bool(args.quick)
    seeds = args.seeds if args.seeds is not None else (QUICK_SEEDS if quick else FULL_SEEDS)
    duration = (
        args.duration if args.duration is not None else (QUICK_DURATION_S if quick else FULL_DURATION_S)
    )
    try:
        cells = select_cells(matrix(quick), args.cells)
        result = run_stress(
            cells,
            seeds=seeds,
            duration_s=duration,
            base_seed=args.seed,
            processes=args.processes,
            progress=not args.quiet,
            out_dir=out,
            keep_runs=bool(getattr(args, "keep_runs", False)),
            quick=quick,
        )
    except StressError as exc:
        raise CliError(str(exc)) from exc
    print(_targets_text())
    print()
    print(result.table)
    print()
    missed = sum(1 for r in result.results if r.misses)
    print(
        f"{len(result.results)} cells ({missed} missing a target), {seeds} run(s) of {duration:g} s each, "
        f"in {result.elapsed_s:.0f} s on {args.processes} process(es) ({result.cpu_s:.0f} s of processor "
        "time); wrote "
        f"{', '.join(p.name for p in result.files)} to {out}"
    )
    return 0
