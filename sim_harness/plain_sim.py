"""A second, independent simulator with assumptions of its own: geometry, noise, faults and NLOS, plainly.

:mod:`sim_harness.simulate` produces ranges the way DW1000 firmware does (timestamps, clocks, antenna
delays, synchronous TDMA rounds, unicycle robots driving to waypoints). This module makes other choices, so
that a detector tuned on one is judged on data it was not tuned to:

- **No two-way-ranging chain**: a range is the true distance plus noise plus biases, nothing else.
- **Ranging** (:class:`Ranging`): ``ASYNC`` (default) ranges each pair at a rate of its own (uniform in
  :attr:`PlainConfig.pair_rate_hz`, 5-15 Hz) from a random phase, so pairs are measured at unrelated times
  and some more often than others; ``ROUNDS`` measures every pair once per round of
  :attr:`PlainConfig.round_rate_hz`, in a new random order each round. Either way the initiator (``src``)
  of each measurement is drawn at random.
- **Noise** (:class:`Noise`): ``GAUSSIAN`` or ``STUDENT_T`` (4 degrees of freedom, scaled to the same
  standard deviation: more small errors and more large ones).
- **Motion**: every moving robot's velocity is a random walk (normal accelerations of
  :attr:`PlainConfig.acceleration_sd_m_s2`) capped at :attr:`PlainConfig.max_speed`; robots bounce off the
  walls (mirror reflection) and off each other (equal-mass elastic bounce at
  :attr:`PlainConfig.min_separation_m`), instead of driving to waypoints.
- **Link errors** (:attr:`PlainConfig.link_error_m`): each link has an error of its own, drawn
  once per run, constant (:attr:`PlainConfig.link_error_tau_s` None) or varying as a Gauss-Markov process
  of that correlation time: multipath and antenna patterns make real links read consistently off by a
  link-specific amount (0.13 m from link to link on the bundled TIERS recording, against 0.03 m of noise
  from one range to the next), which averaging over time does not remove.
- **Range limit**: with :attr:`PlainConfig.max_range_m`, pairs farther apart than that measure nothing.
- **NLOS** (:class:`PlainNlos`): none; per-link episodes of uniform length (line of sight
  :attr:`PlainConfig.los_dwell_s`, NLOS :attr:`PlainConfig.nlos_dwell_s`), a new bias per episode; or
  blocked robots (a share :attr:`PlainConfig.nlos_blocked_share` of one robot's links NLOS together, each
  with a bias of its own). Biases are exponential (heavy-tailed) or gamma
  (:class:`firmware.radio.NlosBias`).
- **Faults**: the episodes of a :class:`sim_harness.scenarios.FaultPlan` (the same experimental design as
  the firmware simulator: sizes, signs, onsets, ramps, durations, placement on the hull), applied as a bias
  added to every range of the faulty node (both ends of a link add up).
- A common range offset (:attr:`PlainConfig.range_offset_m`) and dropouts.

:func:`simulate` runs a configuration with a seed in memory (every random part from its own stream of the
seed); :func:`write_run` writes the same run directory as :func:`sim_harness.simulate.write_run`:
``ranges.csv``, ``truth.csv`` (every robot at :attr:`PlainConfig.truth_rate_hz`), ``labels.csv`` (a row
wherever the set of nodes with a non-zero fault bias changes), ``observability.csv`` and ``links.csv`` on a
grid of :attr:`PlainConfig.grid_rate_hz` (the grid's rate is the ``round_rate_hz`` of ``meta.json``, so
:func:`sim_harness.simulate.read_links` reads the links back), and ``meta.json`` with ``"simulator":
"plain"``, ``sigma`` and the configuration.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from enum import Enum, unique
from pathlib import Path
from typing import Any

import numpy as np

from agent.estimation import EstimationError, fault_observability, pairwise_distances
from firmware.faults import ReplyTimingFault, fault_labels
from firmware.radio import NlosBias
from protocol.logs import natural_key, write_labels, write_range_log, write_truth
from protocol.types import RangeMeasurement
from sim_harness.scenarios import FaultPlan, ScenarioError, check_seed
from sim_harness.simulate import LINKS_FILE, META_FILE, OBSERVABILITY_FILE, LinkKind, LinkRecord, RunFiles

__all__ = [
    "Noise",
    "PlainConfig",
    "PlainConfigError",
    "PlainNlos",
    "PlainResult",
    "Ranging",
    "simulate",
    "write_run",
]


class PlainConfigError(ScenarioError):
    """A plain-simulator configuration is invalid."""


@unique
class Ranging(Enum):
    """When pairs are measured."""

    ASYNC = "async"
    """Each pair at its own rate (uniform in ``pair_rate_hz``) from a random phase."""
    ROUNDS = "rounds"
    """Every pair once per round of ``round_rate_hz``, spread over the round in a random order."""


@unique
class Noise(Enum):
    """Distribution of the line-of-sight range error."""

    GAUSSIAN = "gaussian"
    """Normal with standard deviation ``sigma_m``."""
    STUDENT_T = "student-t"
    """Student's t with ``t_dof`` degrees of freedom, scaled to standard deviation ``sigma_m``."""


@unique
class PlainNlos(Enum):
    """Non-line-of-sight model of the plain simulator."""

    NONE = "none"
    """Line of sight on every link."""
    EPISODES = "episodes"
    """Each eligible link alternates line-of-sight and NLOS episodes of uniform lengths."""
    BLOCKED = "blocked"
    """Each eligible robot alternates clear and blocked periods; a blocked period puts a share of its
    links in NLOS together, each with its own bias."""


_STREAM_MOTION, _STREAM_TIMING, _STREAM_NOISE, _STREAM_NLOS, _STREAM_FAULTS = 101, 102, 103, 104, 105
"""Random streams of a run, derived from its seed."""
_STREAM_LINKS = 106
"""The link errors' stream (a stream of its own: a run without them draws everything else as before)."""


def _stream(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


def _pair(owner: str, name: str, value: Any, lower: float, upper: float = math.inf) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise PlainConfigError(f"{owner}.{name} must be a pair (low, high), got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lower <= lo <= hi <= upper):
        raise PlainConfigError(
            f"{owner}.{name} must satisfy {lower} <= low <= high <= {upper}, got {value!r}"
        )
    return lo, hi


@dataclass(frozen=True)
class PlainConfig:
    """Everything that defines a plain simulated run except its seed."""

    name: str = "plain"
    """Name written to ``meta.json``."""
    description: str = "plain simulator run"
    """One sentence on what the run exercises."""
    n_nodes: int = 8
    """Number of robots, ids ``"1"`` .. ``str(n_nodes)``."""
    duration_s: float = 60.0
    """Length of the run, seconds."""
    arena_m: tuple[float, float] = (8.0, 9.0)
    """Width and height of the rectangular arena, metres."""
    margin_m: float = 0.3
    """Robot centres stay this far from the walls, metres."""
    static_nodes: tuple[str, ...] = ("1", "2")
    """Robots that never move."""
    max_speed: float = 0.3
    """Speed cap of the moving robots, m/s."""
    acceleration_sd_m_s2: float = 1.0
    """Standard deviation of each component of the random acceleration, m/s^2."""
    min_separation_m: float = 0.4
    """Robots bounce off each other at this distance (centre to centre), metres."""
    truth_rate_hz: float = 20.0
    """Motion steps and ``truth.csv`` rows per second."""
    ranging: Ranging = Ranging.ASYNC
    """When pairs are measured."""
    pair_rate_hz: tuple[float, float] = (5.0, 15.0)
    """``ASYNC``: each pair's rate is uniform in (low, high), Hz."""
    round_rate_hz: float = 10.0
    """``ROUNDS``: rounds per second."""
    sigma_m: float = 0.07
    """Standard deviation of the line-of-sight range error, metres."""
    noise: Noise = Noise.GAUSSIAN
    """Distribution of the range error."""
    t_dof: float = 4.0
    """``STUDENT_T``: degrees of freedom (> 2, so that the standard deviation exists)."""
    link_error_m: float = 0.0
    """Standard deviation of each link's own error, metres: drawn once per link (see
    :attr:`link_error_tau_s`) and added to every range of that link, on top of the noise."""
    link_error_tau_s: float | None = None
    """Correlation time of the link errors, seconds (a Gauss-Markov process per link); None: each link's
    error is constant over the run."""
    max_range_m: float | None = None
    """Pairs farther apart than this measure nothing, metres; None: no limit."""
    range_offset_m: float = 0.0
    """Common offset added to every range, metres (uncalibrated antenna delays)."""
    dropout_probability: float = 0.0
    """Probability that a measurement is lost."""
    nlos: PlainNlos = PlainNlos.NONE
    """Non-line-of-sight model."""
    nlos_nodes: tuple[str, ...] | None = ("5",)
    """``EPISODES``: links touching one of these robots are eligible; ``BLOCKED``: these robots can be
    blocked. None: every link (every robot)."""
    nlos_on_faulty: bool = False
    """The links of every node with a fault (fixed or from the plan) are eligible too, for the whole run."""
    nlos_bias: NlosBias = NlosBias.EXPONENTIAL
    """Distribution of an episode's bias."""
    nlos_bias_mean_m: float = 0.35
    """Mean NLOS bias, metres."""
    nlos_bias_std_m: float = 0.07
    """``GAMMA`` only: standard deviation of the NLOS bias, metres."""
    nlos_dwell_s: tuple[float, float] = (1.0, 5.0)
    """NLOS episodes (blocked periods) last uniformly (low, high) seconds."""
    los_dwell_s: tuple[float, float] = (3.0, 10.0)
    """Line of sight between episodes lasts uniformly (low, high) seconds."""
    nlos_blocked_share: tuple[float, float] = (0.6, 1.0)
    """``BLOCKED``: share of a robot's links in NLOS during one blocked period, uniform (low, high)."""
    faults: tuple[ReplyTimingFault, ...] = ()
    """Faults with fixed windows (their bias is added to every range of their node)."""
    fault_plan: FaultPlan | None = None
    """Random fault episodes (node faults only), as in :class:`sim_harness.scenarios.Scenario`."""
    grid_rate_hz: float = 10.0
    """Rate of the ``observability.csv`` and ``links.csv`` grid, Hz."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        if not isinstance(self.name, str) or not self.name:
            raise PlainConfigError(f"{owner}.name must be a non-empty string, got {self.name!r}")
        if isinstance(self.n_nodes, bool) or not isinstance(self.n_nodes, int) or self.n_nodes < 3:
            raise PlainConfigError(f"{owner}.n_nodes must be an integer >= 3, got {self.n_nodes!r}")
        positive = ("duration_s", "max_speed", "truth_rate_hz", "round_rate_hz", "sigma_m", "grid_rate_hz")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise PlainConfigError(f"{owner}.{name} must be positive and finite, got {value!r}")
        for name in ("acceleration_sd_m_s2", "min_separation_m", "margin_m", "nlos_bias_mean_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise PlainConfigError(f"{owner}.{name} must be finite and >= 0, got {value!r}")
        width, height = _pair(owner, "arena_m", self.arena_m, 0.0)
        if 2 * self.margin_m >= min(width, height):
            raise PlainConfigError(f"{owner}.margin_m {self.margin_m} leaves no room in the arena")
        object.__setattr__(self, "arena_m", (width, height))
        rates = _pair(owner, "pair_rate_hz", self.pair_rate_hz, 0.0)
        if rates[0] <= 0:
            raise PlainConfigError(f"{owner}.pair_rate_hz must be positive, got {self.pair_rate_hz!r}")
        object.__setattr__(self, "pair_rate_hz", rates)
        for name in ("nlos_dwell_s", "los_dwell_s"):
            lo, hi = _pair(owner, name, getattr(self, name), 0.0)
            if hi <= 0:
                raise PlainConfigError(f"{owner}.{name} must allow positive lengths, got {(lo, hi)!r}")
            object.__setattr__(self, name, (lo, hi))
        share = _pair(owner, "nlos_blocked_share", self.nlos_blocked_share, 0.0, 1.0)
        object.__setattr__(self, "nlos_blocked_share", share)
        kinds = {"ranging": Ranging, "noise": Noise, "nlos": PlainNlos, "nlos_bias": NlosBias}
        for name, kind in kinds.items():
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise PlainConfigError(f"{owner}.{name} must be a {kind.__name__}, got {value!r}")
        if not (math.isfinite(self.t_dof) and self.t_dof > 2):
            raise PlainConfigError(f"{owner}.t_dof must be > 2, got {self.t_dof!r}")
        if self.max_range_m is not None and not (math.isfinite(self.max_range_m) and self.max_range_m > 0):
            raise PlainConfigError(f"{owner}.max_range_m must be positive or None, got {self.max_range_m!r}")
        if not (math.isfinite(self.link_error_m) and self.link_error_m >= 0):
            raise PlainConfigError(f"{owner}.link_error_m must be finite and >= 0, got {self.link_error_m!r}")
        tau = self.link_error_tau_s
        if tau is not None and not (math.isfinite(tau) and tau > 0):
            raise PlainConfigError(f"{owner}.link_error_tau_s must be positive or None, got {tau!r}")
        if not math.isfinite(self.range_offset_m):
            raise PlainConfigError(f"{owner}.range_offset_m must be finite, got {self.range_offset_m!r}")
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise PlainConfigError(
                f"{owner}.dropout_probability must be in [0, 1], got {self.dropout_probability!r}"
            )
        if not (math.isfinite(self.nlos_bias_std_m) and self.nlos_bias_std_m >= 0):
            raise PlainConfigError(
                f"{owner}.nlos_bias_std_m must be finite and >= 0, got {self.nlos_bias_std_m!r}"
            )
        ids = set(self.ids)
        object.__setattr__(self, "static_nodes", tuple(self.static_nodes))
        object.__setattr__(self, "faults", tuple(self.faults))
        if self.nlos_nodes is not None:
            object.__setattr__(self, "nlos_nodes", tuple(self.nlos_nodes))
        named = {
            "static_nodes": self.static_nodes,
            "nlos_nodes": self.nlos_nodes or (),
            "faults": tuple(f.node for f in self.faults),
        }
        for name, nodes in named.items():
            missing = sorted(n for n in nodes if n not in ids)
            if missing:
                raise PlainConfigError(f"{owner}.{name} names nodes outside '1'..'{self.n_nodes}': {missing}")
        if any(not isinstance(f, ReplyTimingFault) for f in self.faults):
            raise PlainConfigError(f"{owner}.faults must be ReplyTimingFault values, got {self.faults!r}")
        if self.fault_plan is not None and not isinstance(self.fault_plan, FaultPlan):
            raise PlainConfigError(f"{owner}.fault_plan must be a FaultPlan or None, got {self.fault_plan!r}")

    @property
    def ids(self) -> tuple[str, ...]:
        """Node ids ``("1", ..., str(n_nodes))``."""
        return tuple(str(i) for i in range(1, self.n_nodes + 1))

    @property
    def sigma(self) -> float:
        """Line-of-sight range error in metres (as :attr:`sim_harness.scenarios.Scenario.sigma`): the
        noise and the link errors together, ``sqrt(sigma_m^2 + link_error_m^2)``."""
        return math.hypot(self.sigma_m, self.link_error_m)


# -- motion ----------------------------------------------------------------------------------------------


def _place(n: int, lo: np.ndarray, hi: np.ndarray, separation: float, rng: np.random.Generator) -> np.ndarray:
    placed: list[np.ndarray] = []
    for _ in range(20_000):
        candidate = rng.uniform(lo, hi)
        if all(np.hypot(*(candidate - q)) >= separation for q in placed):
            placed.append(candidate)
            if len(placed) == n:
                return np.array(placed)
    raise PlainConfigError(f"could not place {n} robots {separation} m apart in the arena")


def _trajectory(config: PlainConfig, times: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(T, N, 2) positions at ``times`` (a uniform grid from 0): random-walk velocities, speed cap, mirror
    reflection at the walls, elastic bounces between robots closer than the separation."""
    n = config.n_nodes
    lo = np.full(2, config.margin_m)
    hi = np.array(config.arena_m) - config.margin_m
    moving = np.array([node not in config.static_nodes for node in config.ids])
    pos = _place(n, lo, hi, config.min_separation_m, rng)
    heading = rng.uniform(-np.pi, np.pi, n)
    speed = rng.uniform(0.0, config.max_speed, n)
    vel = np.stack([np.cos(heading), np.sin(heading)], axis=1) * speed[:, None] * moving[:, None]
    dt = 1.0 / config.truth_rate_hz
    out = np.empty((times.size, n, 2))
    sep2 = config.min_separation_m**2
    iu, ju = np.triu_indices(n, k=1)
    shocks = rng.normal(0.0, config.acceleration_sd_m_s2 * dt, (times.size, n, 2)) * moving[None, :, None]
    for k in range(times.size):
        out[k] = pos
        vel = vel + shocks[k]
        norm = np.hypot(vel[:, 0], vel[:, 1])
        cap = np.where(norm > config.max_speed, config.max_speed / np.maximum(norm, 1e-12), 1.0)
        vel = vel * cap[:, None]
        pos = pos + vel * dt
        low, high = pos < lo, pos > hi
        if low.any() or high.any():
            pos = np.where(low, 2 * lo - pos, np.where(high, 2 * hi - pos, pos))
            vel = np.where(low | high, -vel, vel)
            pos = np.clip(pos, lo, hi)
        if sep2 > 0:
            diff = pos[ju] - pos[iu]
            close = np.flatnonzero(np.einsum("pk,pk->p", diff, diff) < sep2)
            for p in close.tolist():
                i, j = int(iu[p]), int(ju[p])
                axis = diff[p] / max(float(np.hypot(*diff[p])), 1e-12)
                if float(np.dot(vel[j] - vel[i], axis)) >= 0:
                    continue
                if moving[i] and moving[j]:
                    vi, vj = float(np.dot(vel[i], axis)), float(np.dot(vel[j], axis))
                    vel[i] += (vj - vi) * axis
                    vel[j] += (vi - vj) * axis
                elif moving[j]:
                    vel[j] -= 2.0 * float(np.dot(vel[j], axis)) * axis
                elif moving[i]:
                    vel[i] -= 2.0 * float(np.dot(vel[i], axis)) * axis
    return out


def _interpolate(grid_t: np.ndarray, traj: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(M, N, 2) positions at times ``t`` by linear interpolation of the (T, N, 2) trajectory on the
    uniform grid ``grid_t`` (from 0; times outside it take its first or last sample)."""
    if grid_t.size == 1:
        return np.repeat(traj[:1], t.size, axis=0)
    u = np.clip(t, grid_t[0], grid_t[-1]) / (grid_t[1] - grid_t[0])
    k = np.minimum(np.floor(u).astype(np.int64), grid_t.size - 2)
    frac = (u - k)[:, None, None]
    return traj[k] + (traj[k + 1] - traj[k]) * frac


# -- NLOS ------------------------------------------------------------------------------------------------


@dataclass
class _Episodes:
    """NLOS episodes of one link: ``[start, end)`` windows and their biases."""

    starts: list[float] = field(default_factory=list)
    ends: list[float] = field(default_factory=list)
    biases: list[float] = field(default_factory=list)

    def bias_at(self, t: np.ndarray) -> np.ndarray:
        out = np.zeros(t.size)
        for s, e, b in zip(self.starts, self.ends, self.biases, strict=True):
            out[(t >= s) & (t < e)] += b
        return out


def _draw_bias(config: PlainConfig, rng: np.random.Generator) -> float:
    mean = config.nlos_bias_mean_m
    if mean == 0:
        return 0.0
    if config.nlos_bias is NlosBias.EXPONENTIAL:
        return float(rng.exponential(mean))
    std = config.nlos_bias_std_m
    if std == 0:
        return mean
    return float(rng.gamma((mean / std) ** 2, std * std / mean))


def _alternation(config: PlainConfig, rng: np.random.Generator) -> list[tuple[float, float]]:
    """NLOS windows of one alternating process over the run: starts in its stationary state."""
    nlos_mean = sum(config.nlos_dwell_s) / 2.0
    share = nlos_mean / (nlos_mean + sum(config.los_dwell_s) / 2.0)
    on = rng.random() < share
    t = -rng.random() * float(rng.uniform(*(config.nlos_dwell_s if on else config.los_dwell_s)))
    windows = []
    while t < config.duration_s:
        length = max(float(rng.uniform(*(config.nlos_dwell_s if on else config.los_dwell_s))), 1e-6)
        if on:
            windows.append((max(t, 0.0), t + length))
        t += length
        on = not on
    return windows


def _nlos_episodes(
    config: PlainConfig, pairs: np.ndarray, faulty: set[str], rng: np.random.Generator
) -> dict[int, _Episodes]:
    """NLOS episodes per pair index (only pairs with some NLOS)."""
    ids = config.ids
    episodes: dict[int, _Episodes] = {}
    if config.nlos is PlainNlos.NONE:
        return episodes
    marked = set(ids) if config.nlos_nodes is None else set(config.nlos_nodes)
    if config.nlos_on_faulty:
        marked |= faulty
    if config.nlos is PlainNlos.EPISODES:
        for p, (i, j) in enumerate(pairs.tolist()):
            if ids[i] in marked or ids[j] in marked:
                ep = _Episodes()
                for s, e in _alternation(config, rng):
                    ep.starts.append(s)
                    ep.ends.append(e)
                    ep.biases.append(_draw_bias(config, rng))
                episodes[p] = ep
        return episodes
    index = {(int(i), int(j)): p for p, (i, j) in enumerate(pairs.tolist())}
    for k, node in enumerate(ids):
        if node not in marked:
            continue
        links = [index[(min(k, o), max(k, o))] for o in range(len(ids)) if o != k]
        for s, e in _alternation(config, rng):
            count = max(1, round(float(rng.uniform(*config.nlos_blocked_share)) * len(links)))
            for p in rng.choice(links, size=count, replace=False).tolist():
                ep = episodes.setdefault(int(p), _Episodes())
                ep.starts.append(s)
                ep.ends.append(e)
                ep.biases.append(_draw_bias(config, rng))
    return episodes


# -- link errors -----------------------------------------------------------------------------------------


def _link_errors(
    config: PlainConfig, n_pairs: int, times: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(T, P) error of every link at the uniform grid ``times``: constant per link, or a Gauss-Markov
    process of correlation time ``link_error_tau_s`` started in its stationary state."""
    sd = config.link_error_m
    if sd == 0.0:
        return np.zeros((times.size, n_pairs))
    start = rng.normal(0.0, sd, n_pairs)
    if config.link_error_tau_s is None or times.size < 2:
        return np.broadcast_to(start, (times.size, n_pairs))
    keep = math.exp(-(times[1] - times[0]) / config.link_error_tau_s)
    shocks = rng.normal(0.0, sd * math.sqrt(1.0 - keep * keep), (times.size, n_pairs))
    out = np.empty((times.size, n_pairs))
    out[0] = start
    for k in range(1, times.size):
        out[k] = keep * out[k - 1] + shocks[k]
    return out


# -- the run ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PlainResult:
    """One plain simulated run, in memory."""

    config: PlainConfig
    """The configuration that was run."""
    seed: int
    """The run seed."""
    ids: tuple[str, ...]
    """Node ids."""
    faults: tuple[ReplyTimingFault, ...]
    """Every fault (fixed ones and the plan's episodes)."""
    truth_times: np.ndarray
    """(T,) times of the ground-truth samples, seconds."""
    positions: np.ndarray
    """(T, N, 2) true positions at those times, metres."""
    measurements: tuple[RangeMeasurement, ...]
    """Every measurement, in time order."""
    labels: tuple[tuple[float, frozenset[str]], ...]
    """``(t, faulty set)`` at 0 and wherever the set of nodes with a non-zero fault bias changes."""
    observability: tuple[tuple[float, float], ...]
    """``(t, observability_sigma)`` on the grid, where some fault bias is non-zero."""
    links: tuple[LinkRecord, ...]
    """NLOS links on the grid (``kind`` NLOS)."""

    @property
    def sigma(self) -> float:
        """Line-of-sight range error in metres (:attr:`PlainConfig.sigma`)."""
        return self.config.sigma

    def truth_rows(self) -> list[tuple[float, str, float, float]]:
        """``(t, node, x, y)`` for every node at every truth sample."""
        return [
            (t, node, float(p[k, 0]), float(p[k, 1]))
            for t, p in zip(self.truth_times.tolist(), self.positions, strict=True)
            for k, node in enumerate(self.ids)
        ]

    def label_rows(self) -> list[tuple[float, frozenset[str]]]:
        """The label rows (as :meth:`sim_harness.simulate.SimulationResult.label_rows`)."""
        return list(self.labels)


def _measurement_times(
    config: PlainConfig, n_pairs: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``(times, pair index)`` of every attempted measurement, unsorted."""
    if config.ranging is Ranging.ASYNC:
        rates = rng.uniform(*config.pair_rate_hz, n_pairs)
        phases = rng.uniform(0.0, 1.0, n_pairs) / rates
        counts = np.maximum(np.ceil((config.duration_s - phases) * rates).astype(np.int64), 0)
        pair = np.repeat(np.arange(n_pairs), counts)
        k = np.arange(pair.size) - np.repeat(np.cumsum(counts) - counts, counts)
        times = phases[pair] + k / rates[pair]
        keep = times < config.duration_s
        return times[keep], pair[keep]
    period = 1.0 / config.round_rate_hz
    n_rounds = max(1, round(config.duration_s * config.round_rate_hz))
    order = np.argsort(rng.random((n_rounds, n_pairs)), axis=1)
    slot = np.empty_like(order)
    np.put_along_axis(slot, order, np.arange(n_pairs)[None, :].repeat(n_rounds, 0), axis=1)
    times = (np.arange(n_rounds)[:, None] + slot / n_pairs) * period
    return times.reshape(-1), np.tile(np.arange(n_pairs), n_rounds)


def _label_rows(
    faults: Sequence[ReplyTimingFault], edges: np.ndarray, duration_s: float
) -> tuple[tuple[float, frozenset[str]], ...]:
    rows: list[tuple[float, frozenset[str]]] = []
    for t in edges.tolist():
        if t >= duration_s:
            break
        nodes = fault_labels(faults, t + 1e-9)
        if not rows or rows[-1][1] != nodes:
            rows.append((t, nodes))
    return tuple(rows)


def simulate(config: PlainConfig, seed: int) -> PlainResult:
    """Run ``config`` with ``seed`` in memory (see the module docstring).

    Raises:
        ScenarioError: an invalid seed or a fault plan that cannot be realised (PlainConfigError for a
            layout that cannot be placed).
    """
    seed = check_seed(seed)
    ids = config.ids
    n = len(ids)
    dt = 1.0 / config.truth_rate_hz
    truth_times = np.arange(math.floor(config.duration_s / dt + 1e-9) + 1) * dt
    traj = _trajectory(config, truth_times, _stream(seed, _STREAM_MOTION))

    def positions_at(t: float) -> np.ndarray:
        return _interpolate(truth_times, traj, np.array([float(t)]))[0]

    faults = tuple(config.faults)
    if config.fault_plan is not None:
        plan_faults = config.fault_plan.generate(
            ids,
            config.static_nodes,
            config.duration_s,
            int(_stream(seed, _STREAM_FAULTS).integers(0, 2**31)),
            positions=positions_at,
        )
        faults += tuple(f for f in plan_faults if isinstance(f, ReplyTimingFault))
    faulty_nodes = {f.node for f in faults}

    iu, ju = np.triu_indices(n, k=1)
    pairs = np.stack([iu, ju], axis=1)
    times, pair = _measurement_times(config, iu.size, _stream(seed, _STREAM_TIMING))
    order = np.argsort(times, kind="stable")
    times, pair = times[order], pair[order]
    rng = _stream(seed, _STREAM_NOISE)
    where = _interpolate(truth_times, traj, times)
    i, j = iu[pair], ju[pair]
    rows = np.arange(times.size)
    distance = np.hypot(*(where[rows, i] - where[rows, j]).T)
    if config.noise is Noise.GAUSSIAN:
        noise = rng.normal(0.0, config.sigma_m, times.size)
    else:
        scale = config.sigma_m / math.sqrt(config.t_dof / (config.t_dof - 2.0))
        noise = rng.standard_t(config.t_dof, times.size) * scale
    keep = rng.random(times.size) >= config.dropout_probability
    flip = rng.random(times.size) < 0.5
    if config.max_range_m is not None:
        keep &= distance <= config.max_range_m

    node_bias = np.zeros((times.size, n))
    index = {node: k for k, node in enumerate(ids)}
    for f in faults:
        node_bias[:, index[f.node]] += f.bias_at_times(times)
    episodes = _nlos_episodes(config, pairs, faulty_nodes, _stream(seed, _STREAM_NLOS))
    nlos = np.zeros(times.size)
    by_pair = np.argsort(pair, kind="stable")
    bounds = np.searchsorted(pair[by_pair], np.arange(iu.size + 1))
    for p, ep in episodes.items():
        sel = by_pair[bounds[p] : bounds[p + 1]]
        nlos[sel] = ep.bias_at(times[sel])
    link_error = _link_errors(config, iu.size, truth_times, _stream(seed, _STREAM_LINKS))
    nearest = np.clip(np.rint(times * config.truth_rate_hz).astype(np.int64), 0, truth_times.size - 1)
    noise = noise + link_error[nearest, pair]
    ranges = distance + noise + config.range_offset_m + nlos + node_bias[rows, i] + node_bias[rows, j]
    ranges = np.maximum(ranges, 0.0)

    src = np.where(flip, j, i)
    dst = np.where(flip, i, j)
    measurements = tuple(
        RangeMeasurement(t, ids[a], ids[b], r)
        for t, a, b, r, k in zip(
            times.tolist(), src.tolist(), dst.tolist(), ranges.tolist(), keep.tolist(), strict=True
        )
        if k
    )

    grid = np.arange(math.floor(config.duration_s * config.grid_rate_hz - 1e-9) + 1) / config.grid_rate_hz
    windows = [f.start_s for f in faults] + [f.end_s for f in faults]
    edges = np.unique(np.concatenate([[0.0], truth_times, windows]))
    labels = _label_rows(faults, edges[np.isfinite(edges)], config.duration_s)
    grid_bias = np.zeros((grid.size, n))
    for f in faults:
        grid_bias[:, index[f.node]] += f.bias_at_times(grid)
    grid_pos = _interpolate(truth_times, traj, grid)
    observability: list[tuple[float, float]] = []
    for g in np.flatnonzero(np.any(grid_bias != 0.0, axis=1)).tolist():
        ranges_g = pairwise_distances(grid_pos[g]) + grid_bias[g][:, None] + grid_bias[g][None, :]
        np.fill_diagonal(ranges_g, 0.0)
        if config.max_range_m is not None:
            ranges_g[pairwise_distances(grid_pos[g]) > config.max_range_m] = np.nan
        try:
            value = fault_observability(grid_pos[g], ranges_g, config.sigma)
        except EstimationError:
            continue
        if math.isfinite(value):
            observability.append((float(grid[g]), value))
    links: list[LinkRecord] = []
    if episodes:
        per_pair = {p: ep.bias_at(grid) for p, ep in episodes.items()}
        ordered = sorted(per_pair, key=lambda p: (natural_key(ids[iu[p]]), natural_key(ids[ju[p]])))
        for g, t in enumerate(grid.tolist()):
            for p in ordered:
                if per_pair[p][g] > 0.0:
                    a, b = ids[iu[p]], ids[ju[p]]
                    links.append(LinkRecord(t, a, b, LinkKind.NLOS, float(per_pair[p][g])))
    return PlainResult(
        config=config,
        seed=seed,
        ids=ids,
        faults=faults,
        truth_times=truth_times,
        positions=traj,
        measurements=measurements,
        labels=labels,
        observability=tuple(observability),
        links=tuple(links),
    )


def _fault_json(fault: ReplyTimingFault) -> dict[str, Any]:
    d: dict[str, Any] = {
        "type": "reply_timing",
        "node": fault.node,
        "bias_m": fault.bias_m,
        "mode": fault.mode.value,
        "start_s": fault.start_s if math.isfinite(fault.start_s) else None,
        "end_s": fault.end_s if math.isfinite(fault.end_s) else None,
    }
    if fault.ramp_rate_m_s is not None:
        d["ramp_s"] = fault.ramp_s
    return d


def _config_json(config: PlainConfig) -> dict[str, Any]:
    def plain(value: Any) -> Any:
        if isinstance(value, Enum):
            return value.value
        if isinstance(value, dict):
            return {str(k): plain(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        if isinstance(value, float) and not math.isfinite(value):
            return None
        return value

    data = {k: v for k, v in asdict(config).items() if k not in ("faults", "fault_plan")}
    data["fault_plan"] = None if config.fault_plan is None else asdict(config.fault_plan)
    return plain(data)


def write_run(result: PlainResult, out_dir: str | Path) -> RunFiles:
    """Write the run directory (see the module docstring), creating it; existing files are replaced.

    Raises:
        OSError: the directory or a file cannot be written.
    """
    import csv

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = RunFiles(
        directory=out,
        ranges=out / "ranges.csv",
        truth=out / "truth.csv",
        labels=out / "labels.csv",
        observability=out / OBSERVABILITY_FILE,
        links=out / LINKS_FILE,
        meta=out / META_FILE,
        dirty={},
    )
    write_range_log(files.ranges, result.measurements)
    write_truth(files.truth, result.truth_rows())
    write_labels(files.labels, result.label_rows())
    with files.observability.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(("t", "observability_sigma"))
        writer.writerows((repr(t), f"{v:.6g}") for t, v in result.observability)
    with files.links.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(("t", "a", "b", "kind", "bias_m"))
        writer.writerows((repr(r.t), r.a, r.b, r.kind.value, f"{r.bias_m:.6f}") for r in result.links)
    c = result.config
    meta = {
        "simulator": "plain",
        "scenario": c.name,
        "description": c.description,
        "seed": result.seed,
        "sigma": c.sigma,
        "n_nodes": c.n_nodes,
        "ids": list(result.ids),
        "static_nodes": list(c.static_nodes),
        "duration_s": c.duration_s,
        "round_rate_hz": c.grid_rate_hz,
        "n_measurements": len(result.measurements),
        "dirty_rows": 0.0,
        "faults": [_fault_json(f) for f in result.faults],
        "fault_links": [],
        "config": _config_json(c),
    }
    files.meta.write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return files
