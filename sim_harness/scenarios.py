"""Named simulation scenarios: a world, a radio model and the faults injected into it, as plain data.

A :class:`Scenario` is a frozen value. It names the number of robots, the run length and round rate, the
radio behaviour (:class:`firmware.radio.RadioConfig`: noise, non-line-of-sight, dropouts), fixed faults
(:mod:`firmware.faults`), an optional :class:`FaultPlan` that draws random fault episodes from the seed, and
the share of malformed rows the runner writes into ``ranges.csv``. :func:`build` turns a scenario and a
seed into a :class:`sim_harness.world.World`, a :class:`firmware.radio.SimulatedRadio` and the concrete
faults; the same ``(scenario, seed)`` always gives the same run, and every random part (world, radio,
fault episodes, malformed rows) draws from its own stream derived from the seed (:func:`derive_seed`).

The registry :data:`SCENARIOS` holds the named scenarios; :func:`get_scenario` looks one up. Range noise is
7 cm in all of them. Where NLOS is on, it is restricted to the links of node ``"5"`` (:data:`NLOS_NODE`, as
in the paper's experiments), at a rate that keeps about two of its links (1-3) in NLOS at any time, each
with a positive bias of mostly 0.2-0.5 m.

Writing a scenario of your own: build a :class:`Scenario` (or derive one from a named scenario with
:func:`dataclasses.replace`) and hand it to the runner::

    from dataclasses import replace
    from firmware.faults import ReplyTimingFault
    from firmware.radio import RadioConfig
    from sim_harness.scenarios import BiasSign, FaultPlan, Scenario, get_scenario
    from sim_harness.simulate import simulate, write_run

    mine = Scenario(
        name="big-bias-on-3",
        description="node 3 ranges 1 m long from 10 s to 20 s, 12 cm noise",
        n_nodes=6,
        duration_s=30.0,
        radio=RadioConfig(range_noise_m=0.12),
        faults=(ReplyTimingFault("3", 1.0, start_s=10.0, end_s=20.0),),
    )
    write_run(simulate(mine, seed=1), "runs/big-bias")

    longer = replace(get_scenario("paper-like"), name="paper-like-5min", duration_s=300.0)
    plan = FaultPlan(bias_m=(0.5, 0.8), sign=BiasSign.EITHER, n_faulty=2)
    two = replace(get_scenario("paper-like"), name="two-random", n_nodes=12, fault_plan=plan)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum, unique
from typing import NamedTuple

import numpy as np

from firmware.faults import (
    Fault,
    GarbageOutput,
    LinkFault,
    ReplyTimingFault,
    ReplyTimingMode,
    SilentNode,
    fault_nodes,
)
from firmware.radio import RadioConfig, SimulatedRadio
from protocol.types import is_valid_node_id
from protocol.types import node_heights as checked_heights
from sim_harness.errors import HarnessError
from sim_harness.world import World, WorldConfig, hull_depth

__all__ = [
    "NLOS_NODE",
    "NLOS_RADIO",
    "SCENARIOS",
    "BiasSign",
    "BuiltScenario",
    "FaultKind",
    "FaultPlan",
    "Placement",
    "Scenario",
    "ScenarioError",
    "SeedStream",
    "UnknownScenarioError",
    "build",
    "check_seed",
    "derive_seed",
    "describe_scenarios",
    "get_scenario",
    "scenario_names",
]


class ScenarioError(HarnessError, ValueError):
    """A scenario, fault plan or seed is invalid."""


class UnknownScenarioError(ScenarioError, LookupError):
    """A scenario name that is not in the registry."""


@unique
class BiasSign(Enum):
    """Sign policy of the biases a :class:`FaultPlan` draws."""

    POSITIVE = "positive"
    """Every bias lengthens ranges."""
    NEGATIVE = "negative"
    """Every bias shortens ranges."""
    EITHER = "either"
    """Each bias is positive or negative with equal probability."""


@unique
class FaultKind(Enum):
    """What a :class:`FaultPlan` episode makes faulty."""

    NODE = "node"
    """Nodes: a :class:`firmware.faults.ReplyTimingFault` on each chosen node (biases all its links)."""
    LINK = "link"
    """Links: a :class:`firmware.faults.LinkFault` on each chosen pair (biases that link only)."""


@unique
class Placement(Enum):
    """Where a :class:`FaultPlan` node fault's node stands at the onset of its episode, relative to the
    convex hull of the whole swarm's true positions then (:func:`sim_harness.world.hull_depth`)."""

    ANY = "any"
    """Any candidate."""
    HULL = "hull"
    """A candidate on the hull (a node at the edge of the swarm, which can absorb much of a bias by
    appearing farther out); if none is, the candidate nearest to it."""
    INSIDE = "inside"
    """A candidate strictly inside the hull; if none is, the deepest candidate."""

    def choices(
        self, pool: Sequence[str], ids: Sequence[str], positions: np.ndarray, count: int
    ) -> tuple[str, ...]:
        """The candidates of ``pool`` this placement allows, in pool order (at least ``count`` of them,
        the nearest to the wanted side when too few are on it); ``positions`` (N, 2) are those of ``ids``."""
        if self is Placement.ANY:
            return tuple(pool)
        depth = hull_depth(positions)
        index = {node: k for k, node in enumerate(ids)}
        d = {node: float(depth[index[node]]) for node in pool}
        on_hull = {node: d[node] <= _HULL_TOLERANCE_M for node in pool}
        wanted = [n for n in pool if on_hull[n] == (self is Placement.HULL)]
        if len(wanted) >= count:
            return tuple(wanted)
        ranked = sorted(pool, key=lambda n: d[n] if self is Placement.HULL else -d[n])
        keep = set(ranked[:count])
        return tuple(n for n in pool if n in keep)


_HULL_TOLERANCE_M = 1e-6
"""A node within this distance of the hull's boundary is on the hull."""


@unique
class SeedStream(Enum):
    """Independent random streams derived from one run seed (see :func:`derive_seed`)."""

    WORLD = 0
    """Layout and robot paths."""
    RADIO = 1
    """Node clocks, antenna delays, noise, NLOS, dropouts and garbage values."""
    FAULT_PLAN = 2
    """Fault episodes."""
    DIRTY_ROWS = 3
    """Malformed rows written into ``ranges.csv``."""


def derive_seed(seed: int, stream: SeedStream) -> int:
    """A 32-bit seed for one random stream of a run, fixed by ``(seed, stream)``."""
    return int(np.random.SeedSequence([seed, stream.value]).generate_state(1)[0])


def _check_interval(owner: str, name: str, value: tuple[float, float], *, lower: float) -> None:
    """``value`` must be a pair ``lo <= hi`` of finite numbers with ``lo >= lower``."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ScenarioError(f"{owner}.{name} must be a pair (low, high), got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lower <= lo <= hi):
        raise ScenarioError(f"{owner}.{name} must satisfy {lower} <= low <= high (finite), got {value!r}")


@dataclass(frozen=True)
class FaultPlan:
    """Random fault episodes, drawn reproducibly from the run seed.

    From :attr:`start_s` on, nominal and fault episodes alternate (nominal first), their lengths drawn
    uniformly from :attr:`nominal_s` and :attr:`fault_s`, until the end of the run. Each fault episode
    picks :attr:`n_faulty` distinct nodes (or links) at random, and for each a bias whose magnitude is
    uniform in :attr:`bias_m` and whose sign follows :attr:`sign`. With equal episode ranges, about half
    of the run is faulty.
    """

    bias_m: tuple[float, float] = (0.3, 1.5)
    """Range of the bias magnitude in metres, ``(low, high)``."""
    sign: BiasSign = BiasSign.POSITIVE
    """Sign policy of the biases."""
    nominal_s: tuple[float, float] = (4.0, 8.0)
    """Range of the length of a nominal episode, seconds."""
    fault_s: tuple[float, float] = (4.0, 8.0)
    """Range of the length of a fault episode, seconds."""
    n_faulty: int = 1
    """Simultaneously faulty nodes (or links) in each fault episode."""
    kind: FaultKind = FaultKind.NODE
    """Whether episodes make nodes or links faulty."""
    mode: ReplyTimingMode = ReplyTimingMode.CONSTANT
    """``NODE`` only: how each node fault's bias evolves within its episode."""
    ramp_s: float = 5.0
    """``NODE`` with ``DRIFTING`` only: seconds from zero to the full bias."""
    period_s: float = 1.0
    """``NODE`` with ``INTERMITTENT`` only: length of one on/off slot, seconds."""
    duty_cycle: float = 0.5
    """``NODE`` with ``INTERMITTENT`` only: probability that a slot is on."""
    candidates: tuple[str, ...] | None = None
    """Nodes that may become faulty (``NODE``) or may end a faulty link (``LINK``). ``None``: every node
    that does not stand still for ``NODE`` plans, every node for ``LINK`` plans."""
    exclude: tuple[str, ...] = ()
    """Nodes never chosen (e.g. a node that has another fault of its own)."""
    start_s: float = 0.0
    """Time the first (nominal) episode starts, seconds."""
    starts_faulty: bool = False
    """True: the first fault episode starts at :attr:`start_s` without a nominal episode before it (a
    fault already there at the first frame); later episodes alternate as usual."""
    ramp_rate_m_s: tuple[float, float] | None = None
    """``NODE`` with ``DRIFTING`` only: each fault's ramp rate is drawn uniformly from (low, high) m/s and
    its ramp lasts ``|bias| / rate`` (:meth:`firmware.faults.ReplyTimingFault.ramping`); None: every ramp
    lasts :attr:`ramp_s`."""
    placement: Placement = Placement.ANY
    """``NODE`` only: where each faulty node stands at the onset of its episode (:class:`Placement`),
    judged from the true positions; needs the positions (:meth:`generate`)."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        _check_interval(owner, "bias_m", self.bias_m, lower=0.0)
        _check_interval(owner, "nominal_s", self.nominal_s, lower=0.0)
        _check_interval(owner, "fault_s", self.fault_s, lower=0.0)
        if not (float(self.fault_s[1]) > 0 and float(self.nominal_s[0]) + float(self.fault_s[0]) > 0):
            raise ScenarioError(
                f"{owner}: fault_s must allow positive lengths and nominal_s[0] + fault_s[0] must be "
                f"positive, got nominal_s={self.nominal_s}, fault_s={self.fault_s}"
            )
        if not isinstance(self.sign, BiasSign):
            raise ScenarioError(f"{owner}.sign must be a BiasSign, got {self.sign!r}")
        if not isinstance(self.kind, FaultKind):
            raise ScenarioError(f"{owner}.kind must be a FaultKind, got {self.kind!r}")
        if not isinstance(self.mode, ReplyTimingMode):
            raise ScenarioError(f"{owner}.mode must be a ReplyTimingMode, got {self.mode!r}")
        if isinstance(self.n_faulty, bool) or not isinstance(self.n_faulty, int) or self.n_faulty < 1:
            raise ScenarioError(f"{owner}.n_faulty must be a positive integer, got {self.n_faulty!r}")
        for name in ("ramp_s", "period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ScenarioError(f"{owner}.{name} must be positive and finite, got {value!r}")
        if not 0.0 <= self.duty_cycle <= 1.0:
            raise ScenarioError(f"{owner}.duty_cycle must be in [0, 1], got {self.duty_cycle!r}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0):
            raise ScenarioError(f"{owner}.start_s must be finite and >= 0, got {self.start_s!r}")
        if not isinstance(self.starts_faulty, bool):
            raise ScenarioError(f"{owner}.starts_faulty must be a bool, got {self.starts_faulty!r}")
        if self.ramp_rate_m_s is not None:
            _check_interval(owner, "ramp_rate_m_s", self.ramp_rate_m_s, lower=0.0)
            if not float(self.ramp_rate_m_s[0]) > 0:
                raise ScenarioError(f"{owner}.ramp_rate_m_s must be positive, got {self.ramp_rate_m_s!r}")
            object.__setattr__(self, "ramp_rate_m_s", tuple(float(v) for v in self.ramp_rate_m_s))
        if not isinstance(self.placement, Placement):
            raise ScenarioError(f"{owner}.placement must be a Placement, got {self.placement!r}")
        for name in ("candidates", "exclude"):
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, str):
                raise ScenarioError(f"{owner}.{name} must be a tuple of node ids, got the string {value!r}")
            bad = [repr(v) for v in value if not is_valid_node_id(v)]
            if bad:
                raise ScenarioError(f"{owner}.{name} has invalid node ids: {', '.join(bad)}")
            object.__setattr__(self, name, tuple(value))

    def choices(self, ids: Sequence[str], static_ids: Sequence[str]) -> tuple[str, ...]:
        """The nodes this plan may pick from, among ``ids``.

        Raises:
            ScenarioError: a candidate is not in ``ids``, or too few remain for :attr:`n_faulty`.
        """
        if self.candidates is not None:
            missing = [c for c in self.candidates if c not in ids]
            if missing:
                raise ScenarioError(f"FaultPlan.candidates names nodes not in the run: {missing}")
            pool = self.candidates
        elif self.kind is FaultKind.NODE:
            pool = tuple(i for i in ids if i not in static_ids)
        else:
            pool = tuple(ids)
        pool = tuple(i for i in pool if i not in self.exclude)
        needed = self.n_faulty if self.kind is FaultKind.NODE else 2
        n_links = len(pool) * (len(pool) - 1) // 2
        if len(pool) < needed or (self.kind is FaultKind.LINK and n_links < self.n_faulty):
            raise ScenarioError(
                f"FaultPlan needs {self.n_faulty} faulty {self.kind.value}(s) but can only choose from "
                f"{list(pool)}"
            )
        return pool

    def episodes(self, duration_s: float, rng: np.random.Generator) -> list[tuple[float, float]]:
        """The ``[start, end)`` windows of the fault episodes within ``[0, duration_s)``, in time order."""
        windows: list[tuple[float, float]] = []
        t = self.start_s
        first = self.starts_faulty
        while t < duration_s:
            if first:
                first = False
            else:
                t += rng.uniform(*self.nominal_s)
            length = rng.uniform(*self.fault_s)
            end = min(t + length, duration_s)
            if t < end:
                windows.append((t, end))
            t += length
        return windows

    def generate(
        self,
        ids: Sequence[str],
        static_ids: Sequence[str],
        duration_s: float,
        seed: int,
        positions: Callable[[float], np.ndarray] | None = None,
    ) -> tuple[Fault, ...]:
        """The faults of every episode for a run of ``duration_s`` seconds, reproducibly from ``seed``.

        ``positions(t)`` gives the (N, 2) true positions of ``ids`` at time ``t``; it is needed for a
        :attr:`placement` other than ``ANY``.

        Raises:
            ScenarioError: the plan cannot be realised for these nodes.
        """
        pool = self.choices(ids, static_ids)
        if self.placement is not Placement.ANY and self.kind is FaultKind.NODE and positions is None:
            raise ScenarioError(f"FaultPlan with placement {self.placement.value!r} needs the positions")
        rng = np.random.default_rng(seed)
        faults: list[Fault] = []
        for start, end in self.episodes(duration_s, rng):
            magnitudes = rng.uniform(*self.bias_m, size=self.n_faulty)
            if self.sign is BiasSign.POSITIVE:
                signs = np.ones(self.n_faulty)
            elif self.sign is BiasSign.NEGATIVE:
                signs = -np.ones(self.n_faulty)
            else:
                signs = np.where(rng.random(self.n_faulty) < 0.5, -1.0, 1.0)
            biases = [float(b) for b in magnitudes * signs]
            if self.kind is FaultKind.NODE:
                placed = pool
                if self.placement is not Placement.ANY:
                    assert positions is not None
                    placed = self.placement.choices(pool, ids, positions(start), self.n_faulty)
                nodes = rng.choice(len(placed), size=self.n_faulty, replace=False)
                pattern_seeds = rng.integers(0, 2**31, size=self.n_faulty)
                ramps = [self.ramp_s] * self.n_faulty
                if self.ramp_rate_m_s is not None and self.mode is ReplyTimingMode.DRIFTING:
                    rates = rng.uniform(*self.ramp_rate_m_s, size=self.n_faulty)
                    ramps = [max(abs(b), 1e-9) / float(r) for b, r in zip(biases, rates, strict=True)]
                for k, bias, pattern, ramp in zip(
                    nodes.tolist(), biases, pattern_seeds.tolist(), ramps, strict=True
                ):
                    faults.append(
                        ReplyTimingFault(
                            placed[k],
                            bias,
                            mode=self.mode,
                            start_s=start,
                            end_s=end,
                            ramp_s=ramp,
                            period_s=self.period_s,
                            duty_cycle=self.duty_cycle,
                            seed=int(pattern),
                        )
                    )
            else:
                iu, ju = np.triu_indices(len(pool), k=1)
                links = rng.choice(iu.size, size=self.n_faulty, replace=False)
                for p, bias in zip(links.tolist(), biases, strict=True):
                    faults.append(LinkFault(pool[iu[p]], pool[ju[p]], bias, start_s=start, end_s=end))
        return tuple(faults)


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a simulated run except its seed."""

    name: str
    """Registry name, e.g. ``"paper-like"``; also written to ``meta.json``."""
    description: str
    """One sentence on what the scenario exercises."""
    n_nodes: int = 8
    """Number of robots, ids ``"1"`` .. ``str(n_nodes)``."""
    duration_s: float = 60.0
    """Length of the run, seconds."""
    round_rate_hz: float = 10.0
    """Ranging rounds per second (every pair ranges once per round); overrides ``radio.round_rate_hz``."""
    radio: RadioConfig = field(default_factory=RadioConfig)
    """Radio behaviour: noise, NLOS, dropouts, antenna calibration."""
    faults: tuple[Fault, ...] = ()
    """Faults with fixed windows, applied in every run."""
    fault_plan: FaultPlan | None = None
    """Random fault episodes drawn from the seed, added to :attr:`faults`; ``None`` for none."""
    dirty_rows: float = 0.0
    """Malformed rows the runner writes into ``ranges.csv``, as a fraction of the good rows, in [0, 1)."""
    static_nodes: tuple[str, ...] = ("1", "2")
    """Robots that never move."""
    max_speed: float = 0.3
    """Top speed of the moving robots, m/s."""
    dwell_s: float = 0.0
    """The moving robots stop at each waypoint for up to this many seconds (:attr:`WorldConfig.dwell_s`)."""
    nlos_on_faulty: bool = False
    """True: the links of every node with a reply-timing fault (fixed or from the plan) are eligible for
    NLOS as well, for the whole run, on top of ``radio.nlos_nodes`` (no effect when every link is)."""
    antenna_heights: tuple[tuple[str, float], ...] = ()
    """``(node, height)``: the antenna of each listed robot stands ``height`` metres above those of the
    others (a module on a tripod or a mast beside ground robots). The radios range in 3-D, so each of its
    links reads ``sqrt(d^2 + height^2) - d`` longer than the plane's distance ``d`` (more on short links);
    the world and the ground truth stay in the plane. Unlisted robots are at height 0."""

    def __post_init__(self) -> None:
        owner = f"Scenario {self.name!r}"
        if not isinstance(self.name, str) or not self.name:
            raise ScenarioError(f"Scenario.name must be a non-empty string, got {self.name!r}")
        if isinstance(self.n_nodes, bool) or not isinstance(self.n_nodes, int) or self.n_nodes < 3:
            raise ScenarioError(f"{owner}: n_nodes must be an integer >= 3, got {self.n_nodes!r}")
        for name in ("duration_s", "round_rate_hz", "max_speed"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ScenarioError(f"{owner}: {name} must be positive and finite, got {value!r}")
        if not isinstance(self.radio, RadioConfig):
            raise ScenarioError(f"{owner}: radio must be a RadioConfig, got {type(self.radio).__name__}")
        if self.fault_plan is not None and not isinstance(self.fault_plan, FaultPlan):
            raise ScenarioError(f"{owner}: fault_plan must be a FaultPlan or None, got {self.fault_plan!r}")
        if not (isinstance(self.dirty_rows, int | float) and 0.0 <= self.dirty_rows < 1.0):
            raise ScenarioError(f"{owner}: dirty_rows must be in [0, 1), got {self.dirty_rows!r}")
        if not (isinstance(self.dwell_s, int | float) and math.isfinite(self.dwell_s) and self.dwell_s >= 0):
            raise ScenarioError(f"{owner}: dwell_s must be finite seconds >= 0, got {self.dwell_s!r}")
        if not isinstance(self.nlos_on_faulty, bool):
            raise ScenarioError(f"{owner}: nlos_on_faulty must be a bool, got {self.nlos_on_faulty!r}")
        object.__setattr__(self, "faults", tuple(self.faults))
        object.__setattr__(self, "static_nodes", tuple(self.static_nodes))
        ids = set(self.ids)
        try:
            heights = checked_heights(self.antenna_heights)
        except ValueError as exc:
            raise ScenarioError(f"{owner}: antenna_heights: {exc}") from None
        outside = [node for node, _ in heights if node not in ids]
        if outside:
            raise ScenarioError(f"{owner}: antenna_heights names nodes outside the run: {outside}")
        object.__setattr__(self, "antenna_heights", heights)
        for fault in self.faults:
            if not isinstance(fault, ReplyTimingFault | LinkFault | SilentNode | GarbageOutput):
                raise ScenarioError(f"{owner}: unknown fault {fault!r}")
            missing = [n for n in fault_nodes(fault) if n not in ids]
            if missing:
                raise ScenarioError(
                    f"{owner}: {fault!r} names nodes outside '1'..'{self.n_nodes}': {missing}"
                )
        missing = [n for n in self.static_nodes if n not in ids]
        if missing:
            raise ScenarioError(f"{owner}: static_nodes names nodes outside '1'..'{self.n_nodes}': {missing}")
        if self.radio.nlos_nodes is not None:
            missing = sorted(n for n in self.radio.nlos_nodes if n not in ids)
            if missing:
                raise ScenarioError(f"{owner}: radio.nlos_nodes names nodes not in the run: {missing}")

    @property
    def ids(self) -> tuple[str, ...]:
        """Node ids ``("1", ..., str(n_nodes))``."""
        return tuple(str(i) for i in range(1, self.n_nodes + 1))

    @property
    def n_rounds(self) -> int:
        """Number of ranging rounds: ``round(duration_s * round_rate_hz)``, at least one."""
        return max(1, round(self.duration_s * self.round_rate_hz))

    @property
    def sigma(self) -> float:
        """Line-of-sight range noise in metres."""
        return self.radio.range_noise_m

    def round_times(self) -> np.ndarray:
        """(R,) start times of the ranging rounds, seconds: ``k / round_rate_hz``."""
        return np.arange(self.n_rounds, dtype=np.float64) / self.round_rate_hz


class BuiltScenario(NamedTuple):
    """The parts of one run, as :func:`build` returns them (unpacks as ``world, radio, faults``)."""

    world: World
    """Ground truth of the robots' motion."""
    radio: SimulatedRadio
    """The radio network, with every fault injected."""
    faults: tuple[Fault, ...]
    """Every fault of the run: the scenario's fixed faults, then the plan's episodes."""


def check_seed(seed: object) -> int:
    """``seed`` as an int; it must be a non-negative integer (not a bool).

    Raises:
        ScenarioError: otherwise.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ScenarioError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def build(scenario: Scenario, seed: int) -> BuiltScenario:
    """The world, radio and faults of one run of ``scenario`` with ``seed``.

    Raises:
        ScenarioError: an invalid seed, or a fault plan that cannot be realised.
    """
    seed = check_seed(seed)
    world_config = WorldConfig(
        n_nodes=scenario.n_nodes,
        static_nodes=scenario.static_nodes,
        max_speed=scenario.max_speed,
        dwell_s=float(scenario.dwell_s),
        horizon=max(3600.0, scenario.duration_s + 1.0),
    )
    world = World(world_config, seed=derive_seed(seed, SeedStream.WORLD))
    faults = scenario.faults
    if scenario.fault_plan is not None:
        faults = faults + scenario.fault_plan.generate(
            world.ids,
            world.static_ids,
            scenario.duration_s,
            derive_seed(seed, SeedStream.FAULT_PLAN),
            positions=world.position_array,
        )
    radio_config = replace(scenario.radio, round_rate_hz=scenario.round_rate_hz)
    if scenario.nlos_on_faulty and radio_config.nlos_nodes is not None:
        faulty = {f.node for f in faults if isinstance(f, ReplyTimingFault)}
        radio_config = replace(radio_config, nlos_nodes=radio_config.nlos_nodes | faulty)
    radio = SimulatedRadio(world.ids, radio_config, faults, seed=derive_seed(seed, SeedStream.RADIO))
    return BuiltScenario(world, radio, faults)


# -- the named scenarios ------------------------------------------------------------------------------------

NLOS_NODE = "5"
"""The node whose links suffer non-line-of-sight in the NLOS scenarios (node 5 in the paper)."""

NLOS_RADIO = RadioConfig(
    nlos_nodes=frozenset({NLOS_NODE}),
    nlos_rate_hz=0.14,
    nlos_mean_duration_s=3.0,
    nlos_bias_mean_m=0.33,
    nlos_bias_std_m=0.07,
)
"""Radio with NLOS on the links of :data:`NLOS_NODE`: each link is in NLOS about 30% of the time
(0.14 Hz entry rate, 3 s mean dwell), so about 2 of node 5's 7 links in an 8-node run; bias mostly
0.2-0.5 m."""

_PAPER_PLAN = FaultPlan()
"""Half of the time one faulty moving node with a positive bias of 0.3-1.5 m, episodes of 4-8 s."""

_SILENT_NODE = "8"
_GARBAGE_NODE = "4"


def _registry(*scenarios: Scenario) -> dict[str, Scenario]:
    return {s.name: s for s in scenarios}


SCENARIOS: dict[str, Scenario] = _registry(
    Scenario(
        name="paper-like",
        description=(
            "8 robots for 60 s; half of the time one moving node has a reply-timing bias of +0.3-1.5 m "
            "(episodes of 4-8 s); node 5's links suffer NLOS"
        ),
        radio=NLOS_RADIO,
        fault_plan=_PAPER_PLAN,
    ),
    Scenario(name="nominal", description="8 robots for 60 s; no faults, no NLOS"),
    Scenario(
        name="nominal-nlos",
        description="8 robots for 60 s; no faults; node 5's links suffer NLOS",
        radio=NLOS_RADIO,
    ),
    Scenario(
        name="subtle-bias",
        description="as paper-like, but the fault biases are only +0.1-0.3 m",
        radio=NLOS_RADIO,
        fault_plan=replace(_PAPER_PLAN, bias_m=(0.1, 0.3)),
    ),
    Scenario(
        name="negative-bias",
        description="as paper-like, but the faults shorten ranges by 0.3-1.5 m",
        radio=NLOS_RADIO,
        fault_plan=replace(_PAPER_PLAN, sign=BiasSign.NEGATIVE),
    ),
    Scenario(
        name="drifting",
        description=(
            "as paper-like, but each fault's bias ramps from 0 to its full +0.3-1.5 m over 5 s "
            "(fault episodes of 6-12 s)"
        ),
        radio=NLOS_RADIO,
        fault_plan=replace(_PAPER_PLAN, mode=ReplyTimingMode.DRIFTING, ramp_s=5.0, fault_s=(6.0, 12.0)),
    ),
    Scenario(
        name="two-faults",
        description="10 robots; half of the time two moving nodes are faulty at once (+0.3-1.5 m each); NLOS",
        n_nodes=10,
        radio=NLOS_RADIO,
        fault_plan=replace(_PAPER_PLAN, n_faulty=2),
    ),
    Scenario(
        name="single-link",
        description=(
            "8 robots; half of the time one random link (not a node) is biased by +0.3-1.0 m; no NLOS"
        ),
        fault_plan=FaultPlan(bias_m=(0.3, 1.0), kind=FaultKind.LINK),
    ),
    Scenario(
        name="dropouts",
        description=(
            "paper-like faults without NLOS, 20% of exchanges lost, and node 8 silent from 20 s to 35 s"
        ),
        radio=RadioConfig(dropout_probability=0.2),
        faults=(SilentNode(_SILENT_NODE, start_s=20.0, end_s=35.0),),
        fault_plan=replace(_PAPER_PLAN, exclude=(_SILENT_NODE,)),
    ),
    Scenario(
        name="swarm-16",
        description="16 robots for 20 s with paper-like faults and NLOS on node 5",
        n_nodes=16,
        duration_s=20.0,
        radio=NLOS_RADIO,
        fault_plan=_PAPER_PLAN,
    ),
    Scenario(
        name="swarm-32",
        description="32 robots for 20 s with paper-like faults and NLOS on node 5",
        n_nodes=32,
        duration_s=20.0,
        radio=NLOS_RADIO,
        fault_plan=_PAPER_PLAN,
    ),
    Scenario(
        name="dirty",
        description=(
            "paper-like, plus 2% malformed rows in ranges.csv and node 4 emitting garbage ranges "
            "(NaN, negative, huge) with probability 0.3 from 10 s to 16 s"
        ),
        radio=NLOS_RADIO,
        faults=(GarbageOutput(_GARBAGE_NODE, probability=0.3, start_s=10.0, end_s=16.0),),
        fault_plan=replace(_PAPER_PLAN, exclude=(_GARBAGE_NODE,)),
        dirty_rows=0.02,
    ),
)
"""The named scenarios, by name."""


def scenario_names() -> tuple[str, ...]:
    """The registered names, in registry order."""
    return tuple(SCENARIOS)


def get_scenario(name: str) -> Scenario:
    """The registered scenario called ``name``.

    Raises:
        UnknownScenarioError: no such scenario; the message lists the valid names.
    """
    try:
        return SCENARIOS[name]
    except (KeyError, TypeError):
        raise UnknownScenarioError(
            f"unknown scenario {name!r}; valid names: {', '.join(scenario_names())}"
        ) from None


def describe_scenarios() -> str:
    """One line per registered scenario, ``name: description``, for listings."""
    width = max(len(n) for n in SCENARIOS)
    return "\n".join(f"{name:<{width}}  {s.description}" for name, s in SCENARIOS.items())
