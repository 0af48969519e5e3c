"""A simulated UWB transceiver network that turns true distances into measured ranges.

:class:`SimulatedRadio` is sans-IO: it owns no clock and no sockets. The caller passes the true time and
the true positions; the radio runs one TDMA ranging round over every unordered pair and returns
:class:`protocol.types.RangeMeasurement` values. Each range is produced the way hardware produces it:
the six DW1000 timestamps of the exchange are synthesised from the true distance, each node's clock
(counter offset, crystal drift), its physical antenna delays, receive-timestamp noise, non-line-of-sight
detours and injected faults (:mod:`firmware.faults`), then the range is computed from those timestamps
with the TWR formula and the antenna delays the firmware believes (:mod:`firmware.twr`). Noise is never
added to the distance directly.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum, unique

import numpy as np
from numpy.typing import NDArray

from firmware.faults import (
    Fault,
    GarbageOutput,
    LinkFault,
    ReplyTimingFault,
    SilentNode,
    fault_labels,
    fault_nodes,
)
from firmware.twr import (
    METRES_PER_TICK,
    SPEED_OF_LIGHT,
    SS_NOISE_GAIN,
    AntennaDelay,
    FirmwareError,
    NodeClock,
    TwrScheme,
    ds_noise_gain,
    synthesize_exchange,
    twr_distance,
)
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id


class RadioConfigError(FirmwareError, ValueError):
    """A radio configuration, node list or fault list is invalid."""


class RadioError(FirmwareError, ValueError):
    """A radio call got bad input (e.g. a missing or non-finite position)."""


@unique
class NlosModel(Enum):
    """How links go in and out of non-line-of-sight (:attr:`RadioConfig.nlos_model`)."""

    MARKOV = "markov"
    """Each eligible link on its own enters NLOS at :attr:`RadioConfig.nlos_rate_hz` and stays an
    exponential time of mean :attr:`RadioConfig.nlos_mean_duration_s`; off while the rate is 0."""
    EPISODES = "episodes"
    """Each eligible link on its own alternates line-of-sight and NLOS episodes whose lengths are uniform
    in :attr:`RadioConfig.los_dwell_s` and :attr:`RadioConfig.nlos_dwell_s`; a new bias per episode."""
    BLOCKED = "blocked"
    """A robot behind an obstacle: each robot of :attr:`RadioConfig.nlos_nodes` (every robot when None)
    alternates clear and blocked periods (lengths uniform in :attr:`RadioConfig.los_dwell_s` and
    :attr:`RadioConfig.nlos_dwell_s`); a blocked period puts a share, uniform in
    :attr:`RadioConfig.nlos_blocked_share`, of the robot's links in NLOS together, each with a bias of its
    own. A link between two blocked robots carries both biases."""


@unique
class NlosBias(Enum):
    """Distribution of the bias of one NLOS episode (:attr:`RadioConfig.nlos_bias_distribution`)."""

    GAMMA = "gamma"
    """Gamma with mean :attr:`RadioConfig.nlos_bias_mean_m` and standard deviation
    :attr:`RadioConfig.nlos_bias_std_m` (narrow: a similar detour every time)."""
    EXPONENTIAL = "exponential"
    """Exponential with mean :attr:`RadioConfig.nlos_bias_mean_m` (heavy-tailed: mostly small detours,
    now and then a long one); the standard deviation equals the mean, ``nlos_bias_std_m`` is ignored."""


def _check_dwell(name: str, value: tuple[float, float], *, lower: float, upper: float) -> None:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise RadioConfigError(f"RadioConfig.{name} must be a pair (low, high), got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi) and lower <= lo <= hi <= upper and hi > 0):
        raise RadioConfigError(
            f"RadioConfig.{name} must satisfy {lower} <= low <= high <= {upper} with high > 0, got {value!r}"
        )


@dataclass(frozen=True)
class RadioConfig:
    """How the simulated radios behave. Defaults model calibrated DWM1001-class modules in line of sight."""

    scheme: TwrScheme = TwrScheme.DS_TWR
    """Two-way-ranging exchange every pair uses."""
    round_rate_hz: float = 10.0
    """Ranging rounds per second; the measurements of one round are spread evenly over its period."""
    reply_delay_s: float = 300e-6
    """Responder turnaround, poll reception to response transmission, in the responder's own time."""
    final_delay_s: float = 300e-6
    """Initiator turnaround, response reception to final transmission (double-sided only)."""
    range_noise_m: float = 0.07
    """Standard deviation of the line-of-sight range error in metres. The receive-timestamp noise is
    derived from it for the scheme and delays in use (:attr:`rx_noise_ticks`)."""
    clock_drift_ppm: float = 10.0
    """Each node's crystal error is drawn uniformly from ``[-clock_drift_ppm, +clock_drift_ppm]``."""
    antenna_delay_ticks: float = 16436.0
    """Nominal antenna delay of each path (transmit and receive), ticks: the DW1000 default value."""
    antenna_delay_spread_ticks: float = 20.0
    """Unit-to-unit standard deviation of each physical path delay around its mean, ticks (one tick of
    delay on one path is ``METRES_PER_TICK / 2``, about 2.3 mm of range)."""
    uncalibrated_offset_m: float = 0.5
    """Mean range offset when the firmware corrects with the nominal delay: the physical delays exceed
    the nominal one by ``uncalibrated_offset_m / (2 * METRES_PER_TICK)`` ticks per path on average."""
    antenna_delays_calibrated: bool = True
    """True: each node's firmware knows its own delays up to :attr:`calibration_residual_ticks`.
    False: every node corrects with the nominal delay, leaving a common offset of about
    :attr:`uncalibrated_offset_m` plus a per-pair spread."""
    calibration_residual_ticks: float = 1.0
    """Standard deviation of the calibrated delay's error per path, ticks."""
    nlos_rate_hz: float = 0.0
    """Rate at which an eligible line-of-sight link enters non-line-of-sight (per link per second);
    0 disables NLOS. Initial states are drawn from the stationary distribution."""
    nlos_mean_duration_s: float = 3.0
    """Mean time a link stays in NLOS once entered (exponential dwell); ``math.inf`` for permanently."""
    nlos_bias_mean_m: float = 0.3
    """Mean of the positive range bias of one NLOS episode, metres (gamma distributed)."""
    nlos_bias_std_m: float = 0.1
    """Standard deviation of the NLOS bias across episodes, metres; the bias is fixed within one."""
    nlos_nodes: frozenset[str] | None = None
    """Links eligible for NLOS: ``None`` for every link, else only links touching one of these nodes."""
    dropout_probability: float = 0.0
    """Probability that one exchange fails and yields no measurement."""
    nlos_model: NlosModel = NlosModel.MARKOV
    """How links go in and out of NLOS. ``EPISODES`` and ``BLOCKED`` are on whenever chosen (they ignore
    ``nlos_rate_hz`` and ``nlos_mean_duration_s``) and draw from a random stream of their own, so the
    noise of every exchange is the same as without NLOS."""
    nlos_bias_distribution: NlosBias = NlosBias.GAMMA
    """Distribution of each NLOS episode's bias, in every model."""
    nlos_dwell_s: tuple[float, float] = (1.0, 5.0)
    """``EPISODES`` and ``BLOCKED``: an NLOS episode (a blocked period) lasts uniformly (low, high) s."""
    los_dwell_s: tuple[float, float] = (3.0, 10.0)
    """``EPISODES`` and ``BLOCKED``: line of sight between episodes lasts uniformly (low, high) s."""
    nlos_blocked_share: tuple[float, float] = (0.6, 1.0)
    """``BLOCKED``: share of a robot's links one blocked period puts in NLOS, uniform (low, high) in
    [0, 1] (at least one link)."""
    range_noise_per_m: float = 0.0
    """Range noise that grows with the link's length, standard deviation in metres per metre, on top of
    :attr:`range_noise_m` (a weaker signal's leading edge is found less precisely: at 0.01, a 10 m link
    gets 0.1 m more). Drawn from a stream of its own, so the other draws stay those of a radio without
    it."""
    signal_level_bias: bool = False
    """True: ranges carry the DW1000's bias by received signal level, uncorrected (Decawave APS011: a
    stronger signal's leading edge is timestamped early, so short links read short and long ones a little
    long; :data:`SIGNAL_LEVEL_BIAS_CM`), with the signal level falling off as in free space from
    :attr:`signal_level_at_1m_dbm`. About -18 cm at 1 m, -6 cm at 4 m, +4 cm at 8 m: the bias of each
    link moves as its robots do, and a robot near many others reads short on most of its links."""
    signal_level_at_1m_dbm: float = -65.0
    """Received signal level at 1 m, dBm, for :attr:`signal_level_bias` (the level DW1000 modules at their
    default transmit power report at about a metre)."""
    range_offset_m: float = 0.0
    """A common offset added to every range, metres (0-0.4 m for modules whose antenna delays were never
    calibrated). Modelled as extra time of flight on every exchange, which is how an antenna delay the
    firmware does not know acts: the same on every pair and exact on average (a single range moves by up to
    the timestamps' tick resolution, a few millimetres, as every range does). It is the simple explicit
    knob; :attr:`antenna_delays_calibrated` = False is the physical mechanism (the nominal delay in the
    firmware, the true delays :attr:`uncalibrated_offset_m` longer on average, with a per-unit spread, so a
    common offset of about :attr:`uncalibrated_offset_m` plus a per-pair part). The two add up."""

    def __post_init__(self) -> None:
        if not isinstance(self.scheme, TwrScheme):
            raise RadioConfigError(f"RadioConfig.scheme must be a TwrScheme, got {self.scheme!r}")
        positive = {
            "round_rate_hz": self.round_rate_hz,
            "reply_delay_s": self.reply_delay_s,
            "final_delay_s": self.final_delay_s,
            "nlos_mean_duration_s": self.nlos_mean_duration_s,
        }
        for name, value in positive.items():
            if not value > 0:
                raise RadioConfigError(f"RadioConfig.{name} must be positive, got {value}")
        for name in ("reply_delay_s", "final_delay_s"):
            if getattr(self, name) > 0.1:
                raise RadioConfigError(f"RadioConfig.{name} must be at most 0.1 s, got {getattr(self, name)}")
        non_negative = {
            "range_noise_m": self.range_noise_m,
            "range_noise_per_m": self.range_noise_per_m,
            "clock_drift_ppm": self.clock_drift_ppm,
            "antenna_delay_ticks": self.antenna_delay_ticks,
            "antenna_delay_spread_ticks": self.antenna_delay_spread_ticks,
            "calibration_residual_ticks": self.calibration_residual_ticks,
            "nlos_rate_hz": self.nlos_rate_hz,
            "nlos_bias_mean_m": self.nlos_bias_mean_m,
            "nlos_bias_std_m": self.nlos_bias_std_m,
        }
        for name, value in non_negative.items():
            if not (value >= 0 and math.isfinite(value)):
                raise RadioConfigError(f"RadioConfig.{name} must be finite and >= 0, got {value}")
        if not math.isfinite(self.uncalibrated_offset_m):
            raise RadioConfigError(
                f"RadioConfig.uncalibrated_offset_m must be finite, got {self.uncalibrated_offset_m}"
            )
        if self.clock_drift_ppm > 1000:
            raise RadioConfigError(
                f"RadioConfig.clock_drift_ppm must be at most 1000, got {self.clock_drift_ppm}"
            )
        if not 0.0 <= self.dropout_probability <= 1.0:
            raise RadioConfigError(
                f"RadioConfig.dropout_probability must be in [0, 1], got {self.dropout_probability}"
            )
        if not isinstance(self.nlos_model, NlosModel):
            raise RadioConfigError(f"RadioConfig.nlos_model must be an NlosModel, got {self.nlos_model!r}")
        if not isinstance(self.nlos_bias_distribution, NlosBias):
            raise RadioConfigError(
                f"RadioConfig.nlos_bias_distribution must be an NlosBias, got {self.nlos_bias_distribution!r}"
            )
        _check_dwell("nlos_dwell_s", self.nlos_dwell_s, lower=0.0, upper=math.inf)
        _check_dwell("los_dwell_s", self.los_dwell_s, lower=0.0, upper=math.inf)
        _check_dwell("nlos_blocked_share", self.nlos_blocked_share, lower=0.0, upper=1.0)
        for name in ("nlos_dwell_s", "los_dwell_s", "nlos_blocked_share"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if not math.isfinite(self.range_offset_m):
            raise RadioConfigError(f"RadioConfig.range_offset_m must be finite, got {self.range_offset_m}")
        if not math.isfinite(self.signal_level_at_1m_dbm):
            raise RadioConfigError(
                f"RadioConfig.signal_level_at_1m_dbm must be finite, got {self.signal_level_at_1m_dbm}"
            )
        if self.nlos_nodes is not None:
            if isinstance(self.nlos_nodes, str):
                raise RadioConfigError(
                    "RadioConfig.nlos_nodes must be a set of node ids, got a single string"
                )
            nodes = frozenset(self.nlos_nodes)
            bad = sorted(repr(n) for n in nodes if not is_valid_node_id(n))
            if bad:
                raise RadioConfigError(f"RadioConfig.nlos_nodes has invalid node ids: {', '.join(bad)}")
            object.__setattr__(self, "nlos_nodes", nodes)

    @property
    def round_period_s(self) -> float:
        """Seconds per ranging round."""
        return 1.0 / self.round_rate_hz

    @property
    def rx_noise_ticks(self) -> float:
        """Standard deviation of each receive timestamp's noise, ticks, giving :attr:`range_noise_m`."""
        gain = (
            SS_NOISE_GAIN
            if self.scheme is TwrScheme.SS_TWR
            else ds_noise_gain(self.reply_delay_s, self.final_delay_s)
        )
        return self.range_noise_m / METRES_PER_TICK / gain

    @property
    def antenna_delay_bias_ticks(self) -> float:
        """Mean excess of each physical path delay over the nominal one, ticks."""
        return self.uncalibrated_offset_m / (2.0 * METRES_PER_TICK)

    @property
    def nlos_share(self) -> float:
        """``EPISODES`` and ``BLOCKED``: long-run share of time in NLOS (mean dwell over mean cycle)."""
        nlos = sum(self.nlos_dwell_s) / 2.0
        return nlos / (nlos + sum(self.los_dwell_s) / 2.0)


SIGNAL_LEVEL_BIAS_DBM = (-93.0, 2.0)
"""Received signal level of :data:`SIGNAL_LEVEL_BIAS_CM`'s first entry and the step between entries, dBm."""
SIGNAL_LEVEL_BIAS_CM = (
    11.0, 10.6, 9.7, 8.4, 6.5, 3.6, 0.0, -3.1, -5.9, -8.4, -10.9, -12.7, -14.3, -16.3, -17.9, -18.7, -19.8,
)  # fmt: skip
"""The DW1000's range bias by received signal level, centimetres, channels 1-5 (500 MHz bandwidth) at 16
MHz PRF, from -93 to -61 dBm (Decawave APS011, the table its range bias correction uses); held at its ends
beyond them."""


def signal_level_bias_m(distance_m: NDArray[np.float64], level_at_1m_dbm: float) -> NDArray[np.float64]:
    """The range bias, metres, that the signal level of links ``distance_m`` long gives, the level falling
    off as in free space (20 dB a decade) from ``level_at_1m_dbm`` (:data:`SIGNAL_LEVEL_BIAS_CM`)."""
    level = level_at_1m_dbm - 20.0 * np.log10(np.maximum(np.asarray(distance_m, dtype=float), 0.1))
    first, step = SIGNAL_LEVEL_BIAS_DBM
    grid = first + step * np.arange(len(SIGNAL_LEVEL_BIAS_CM))
    return np.interp(level, grid, np.asarray(SIGNAL_LEVEL_BIAS_CM)) / 100.0


@dataclass
class _NlosState:
    """Per-pair non-line-of-sight state, arrays of shape ``(P,)`` over the radio's pair list."""

    eligible: NDArray[np.bool_]
    active: NDArray[np.bool_]
    bias_m: NDArray[np.float64]
    last_t: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    until: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))
    """``EPISODES``: end of each pair's current episode (NaN before its first measurement)."""


@dataclass
class _BlockedState:
    """``BLOCKED`` model: per-robot blocked periods and the biases they put on the robot's links."""

    nodes: NDArray[np.int64]
    """Indices of the robots that can be blocked."""
    on: NDArray[np.bool_]
    """(N,) robot blocked now."""
    until: NDArray[np.float64]
    """(N,) end of each robot's current period (NaN before the first measurement)."""
    bias_m: NDArray[np.float64]
    """(N, P) bias each blocked robot adds to each pair (0 off its NLOS links)."""


class SimulatedRadio:
    """The transceivers of a set of nodes, ranging pairwise over a shared simulated channel.

    Node properties (clock offset and drift, physical and configured antenna delays) are drawn once from
    ``seed``; each call draws its noise from the same generator, so equal seeds and equal call sequences
    give equal output.
    """

    def __init__(
        self,
        ids: Sequence[str],
        config: RadioConfig | None = None,
        faults: Iterable[Fault] = (),
        seed: int = 0,
    ) -> None:
        self._ids: tuple[str, ...] = tuple(ids)
        if len(self._ids) < 2:
            raise RadioConfigError(f"a radio network needs at least two nodes, got {len(self._ids)}")
        bad = [repr(i) for i in self._ids if not is_valid_node_id(i)]
        if bad:
            raise RadioConfigError(f"invalid node ids: {', '.join(bad)}")
        if len(set(self._ids)) != len(self._ids):
            raise RadioConfigError(f"duplicate node ids in {self._ids}")
        self._config = config if config is not None else RadioConfig()
        if not isinstance(self._config, RadioConfig):
            raise RadioConfigError(f"config must be a RadioConfig, got {type(self._config).__name__}")
        self._index = {node: k for k, node in enumerate(self._ids)}
        self._faults: tuple[Fault, ...] = tuple(faults)
        for fault in self._faults:
            if not isinstance(fault, ReplyTimingFault | LinkFault | SilentNode | GarbageOutput):
                raise RadioConfigError(f"unknown fault type {type(fault).__name__}")
            missing = [n for n in fault_nodes(fault) if n not in self._index]
            if missing:
                raise RadioConfigError(f"{fault!r} names nodes not in the network: {missing}")
        cfg = self._config
        if cfg.nlos_nodes is not None:
            missing = sorted(n for n in cfg.nlos_nodes if n not in self._index)
            if missing:
                raise RadioConfigError(f"RadioConfig.nlos_nodes names nodes not in the network: {missing}")

        n = len(self._ids)
        self._rng = np.random.default_rng(seed)
        rng = self._rng
        self._clock_offset = rng.uniform(0.0, float(1 << 40), n)
        self._drift_ppm = rng.uniform(-cfg.clock_drift_ppm, cfg.clock_drift_ppm, n)
        mean_delay = cfg.antenna_delay_ticks + cfg.antenna_delay_bias_ticks
        self._true_tx = mean_delay + cfg.antenna_delay_spread_ticks * rng.standard_normal(n)
        self._true_rx = mean_delay + cfg.antenna_delay_spread_ticks * rng.standard_normal(n)
        residual_tx = cfg.calibration_residual_ticks * rng.standard_normal(n)
        residual_rx = cfg.calibration_residual_ticks * rng.standard_normal(n)
        if cfg.antenna_delays_calibrated:
            self._cfg_tx = self._true_tx + residual_tx
            self._cfg_rx = self._true_rx + residual_rx
        else:
            self._cfg_tx = np.full(n, cfg.antenna_delay_ticks)
            self._cfg_rx = np.full(n, cfg.antenna_delay_ticks)

        iu, ju = np.triu_indices(n, k=1)
        self._pair_i = iu.astype(np.int64)
        self._pair_j = ju.astype(np.int64)
        self._pair_index = np.full((n, n), -1, dtype=np.int64)
        self._pair_index[iu, ju] = np.arange(iu.size)
        self._pair_index[ju, iu] = np.arange(iu.size)
        marked = np.ones(n, dtype=bool)
        if cfg.nlos_nodes is None:
            eligible = np.ones(iu.size, dtype=bool)
        else:
            marked = np.zeros(n, dtype=bool)
            marked[[self._index[x] for x in cfg.nlos_nodes]] = True
            eligible = marked[iu] | marked[ju]
        enabled = cfg.nlos_rate_hz > 0 if cfg.nlos_model is NlosModel.MARKOV else True
        self._nlos = _NlosState(
            eligible=eligible & enabled,
            active=np.zeros(iu.size, dtype=bool),
            bias_m=np.zeros(iu.size),
            last_t=np.full(iu.size, np.nan),
            until=np.full(iu.size, np.nan),
        )
        # The episode models draw from a stream of their own: the noise stays that of a radio without NLOS.
        self._nlos_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
        self._far_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2]))
        self._blocked = _BlockedState(
            nodes=np.flatnonzero(marked).astype(np.int64),
            on=np.zeros(n, dtype=bool),
            until=np.full(n, np.nan),
            bias_m=np.zeros((n, iu.size)),
        )
        self._round_index = 0

        self._reply_faults = [
            (self._index[f.node], f) for f in self._faults if isinstance(f, ReplyTimingFault)
        ]
        self._link_faults = [
            (int(self._pair_index[self._index[f.a], self._index[f.b]]), f)
            for f in self._faults
            if isinstance(f, LinkFault)
        ]
        self._silent = [(self._index[f.node], f) for f in self._faults if isinstance(f, SilentNode)]
        self._garbage = [(self._index[f.node], f) for f in self._faults if isinstance(f, GarbageOutput)]

    @property
    def ids(self) -> tuple[str, ...]:
        """The node ids, in the order pairs are scheduled."""
        return self._ids

    @property
    def config(self) -> RadioConfig:
        """The configuration in use."""
        return self._config

    @property
    def faults(self) -> tuple[Fault, ...]:
        """The injected faults."""
        return self._faults

    @property
    def pairs(self) -> tuple[tuple[str, str], ...]:
        """Every unordered pair ``(ids[i], ids[j])`` with ``i < j``, in TDMA order."""
        return tuple((self._ids[i], self._ids[j]) for i, j in zip(self._pair_i, self._pair_j, strict=True))

    def clock_drift_ppm(self) -> dict[str, float]:
        """Each node's crystal error in ppm (truth, for diagnostics)."""
        return {node: float(d) for node, d in zip(self._ids, self._drift_ppm, strict=True)}

    def antenna_offset_m(self, a: str, b: str) -> float:
        """The range offset the antenna-delay miscalibration of ``a`` and ``b`` adds to their link, metres."""
        ia, ib = self._node(a), self._node(b)
        excess = (
            self._true_tx[ia] + self._true_rx[ia] - self._cfg_tx[ia] - self._cfg_rx[ia]
            + self._true_tx[ib] + self._true_rx[ib] - self._cfg_tx[ib] - self._cfg_rx[ib]
        )  # fmt: skip
        return float(excess * METRES_PER_TICK / 2.0)

    def nlos_links(self) -> frozenset[tuple[str, str]]:
        """Links in non-line-of-sight as of their latest measurement, as sorted id pairs (truth)."""
        return frozenset(self._sorted_pair(int(p)) for p in np.flatnonzero(self._nlos.active))

    def nlos_bias_m(self) -> dict[tuple[str, str], float]:
        """The current NLOS bias of every link in NLOS, metres, keyed by sorted id pair (truth)."""
        return {
            self._sorted_pair(int(p)): float(self._nlos.bias_m[p]) for p in np.flatnonzero(self._nlos.active)
        }

    def fault_labels(self, t: float) -> frozenset[str]:
        """:func:`firmware.faults.fault_labels` over this radio's faults."""
        return fault_labels(self._faults, t)

    def ranging_round(
        self, t: float, positions: Mapping[str, NDArray[np.float64]], stamp_shift: float = 0.0
    ) -> list[RangeMeasurement]:
        """Run one TDMA round over every unordered pair and return the measurements that succeeded.

        Args:
            t: true start time of the round, seconds. Pair ``k`` (in :attr:`pairs` order) is measured at
                ``t + k * round_period_s / len(pairs)``, which is the measurement's ``t``.
            positions: true position of every node, each a ``(2,)`` or ``(3,)`` array (one dimension for
                all), metres; extra entries are ignored. Positions are taken as constant over the round.
            stamp_shift: added to every measurement's ``t`` (another time base, e.g. an agent clock's).

        The lower-index node of a pair initiates in even rounds and the higher-index one in odd rounds.
        Dropped exchanges and exchanges with a silent node are absent from the list.
        """
        if not math.isfinite(t):
            raise RadioError(f"round time must be finite, got {t}")
        xyz = self._positions_array(positions)
        n_pairs = self._pair_i.size
        times = t + np.arange(n_pairs) * (self._config.round_period_s / n_pairs)
        if self._round_index % 2 == 0:
            init, resp = self._pair_i, self._pair_j
        else:
            init, resp = self._pair_j, self._pair_i
        self._round_index += 1
        distance = np.linalg.norm(xyz[self._pair_i] - xyz[self._pair_j], axis=1)
        pair = np.arange(n_pairs)
        ranges, keep = self._exchange(times, init, resp, pair, distance)
        ids = self._ids
        return [
            RangeMeasurement(tk, ids[i], ids[j], r)
            for tk, i, j, r, k in zip(
                (times + stamp_shift).tolist() if stamp_shift else times.tolist(),
                init.tolist(),
                resp.tolist(),
                ranges.tolist(),
                keep.tolist(),
                strict=True,
            )
            if k
        ]

    def measure(self, t: float, src: str, dst: str, distance_m: float) -> RangeMeasurement | None:
        """One exchange initiated by ``src`` towards ``dst`` at true time ``t`` over ``distance_m``.

        Returns ``None`` when the exchange drops out or a silent node takes part.
        """
        i, j = self._node(src), self._node(dst)
        if i == j:
            raise RadioError(f"a node cannot range to itself: {src!r}")
        if not (math.isfinite(t) and math.isfinite(distance_m) and distance_m >= 0):
            raise RadioError(
                f"measure needs a finite time and a finite distance >= 0, got t={t}, d={distance_m}"
            )
        ranges, keep = self._exchange(
            np.array([float(t)]),
            np.array([i]),
            np.array([j]),
            np.array([self._pair_index[i, j]]),
            np.array([float(distance_m)]),
        )
        return RangeMeasurement(float(t), src, dst, float(ranges[0])) if keep[0] else None

    # -- internals ---------------------------------------------------------------------------------------

    def _node(self, node: str) -> int:
        try:
            return self._index[node]
        except KeyError:
            raise RadioError(f"unknown node id {node!r}; the network has {list(self._ids)}") from None

    def _sorted_pair(self, p: int) -> tuple[str, str]:
        a, b = self._ids[self._pair_i[p]], self._ids[self._pair_j[p]]
        return (a, b) if a <= b else (b, a)

    def _positions_array(self, positions: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
        rows = []
        for node in self._ids:
            if node not in positions:
                raise RadioError(f"no position given for node {node!r}")
            try:
                row = np.asarray(positions[node], dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise RadioError(f"position of node {node!r} is not numeric: {positions[node]!r}") from exc
            if row.shape not in ((2,), (3,)) or not np.all(np.isfinite(row)):
                raise RadioError(
                    f"position of node {node!r} must be a finite (2,) or (3,) vector, got {row!r}"
                )
            rows.append(row)
        dims = {r.shape for r in rows}
        if len(dims) != 1:
            raise RadioError("positions mix 2-D and 3-D vectors")
        return np.stack(rows)

    def _update_nlos(self, times: NDArray[np.float64], pair: NDArray[np.int64]) -> NDArray[np.float64]:
        """Advance the NLOS chain of each pair to its measurement time; returns ``(M,)`` biases, metres."""
        model = self._config.nlos_model
        if model is NlosModel.EPISODES:
            return self._update_nlos_episodes(times, pair)
        if model is NlosModel.BLOCKED:
            return self._update_nlos_blocked(times, pair)
        cfg, st = self._config, self._nlos
        eligible = st.eligible[pair]
        if not eligible.any():
            return np.zeros(times.size)
        rng = self._rng
        u = rng.random(times.size)
        new_bias = self._draw_nlos_bias(times.size)
        last = st.last_t[pair]
        first = np.isnan(last)
        dt = np.where(first, 0.0, np.maximum(times - np.where(first, 0.0, last), 0.0))
        rate_in = cfg.nlos_rate_hz
        rate_out = 0.0 if math.isinf(cfg.nlos_mean_duration_s) else 1.0 / cfg.nlos_mean_duration_s
        p_enter = 1.0 - np.exp(-rate_in * dt)
        p_leave = 1.0 - np.exp(-rate_out * dt)
        stationary = 1.0 if rate_out == 0.0 else rate_in / (rate_in + rate_out)
        was = st.active[pair]
        now = np.where(first, u < stationary, np.where(was, u >= p_leave, u < p_enter)) & eligible
        entered = now & ~(was & ~first)
        bias = np.where(entered, new_bias, st.bias_m[pair])
        st.active[pair] = now
        st.bias_m[pair] = np.where(now, bias, 0.0)
        st.last_t[pair] = times
        return st.bias_m[pair]

    def _draw_nlos_bias(self, size: int, rng: np.random.Generator | None = None) -> NDArray[np.float64]:
        cfg = self._config
        rng = self._rng if rng is None else rng
        mean, std = cfg.nlos_bias_mean_m, cfg.nlos_bias_std_m
        if cfg.nlos_bias_distribution is NlosBias.EXPONENTIAL:
            return rng.exponential(mean, size) if mean > 0.0 else np.zeros(size)
        if mean == 0.0 or std == 0.0:
            return np.full(size, mean)
        shape = (mean / std) ** 2
        return rng.gamma(shape, std * std / mean, size)

    def _dwell(self, nlos: NDArray[np.bool_]) -> NDArray[np.float64]:
        """Length of a new episode, seconds: NLOS where ``nlos``, line of sight elsewhere."""
        cfg, rng = self._config, self._nlos_rng
        on = rng.uniform(*cfg.nlos_dwell_s, nlos.size)
        off = rng.uniform(*cfg.los_dwell_s, nlos.size)
        return np.maximum(np.where(nlos, on, off), 1e-9)

    def _update_nlos_episodes(
        self, times: NDArray[np.float64], pair: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """``EPISODES``: advance each measured pair through its episodes up to its measurement time."""
        st, rng = self._nlos, self._nlos_rng
        out = np.zeros(times.size)
        eligible = st.eligible[pair]
        if not eligible.any():
            return out
        if np.unique(pair).size != pair.size:  # the same link twice in one call: one at a time, in order
            for k in range(pair.size):
                out[k] = self._update_nlos_episodes(times[k : k + 1], pair[k : k + 1])[0]
            return out
        sel, t = pair[eligible], times[eligible]
        first = np.isnan(st.until[sel])
        if first.any():
            start = sel[first]
            on = rng.random(start.size) < self._config.nlos_share
            st.active[start] = on
            st.bias_m[start] = np.where(on, self._draw_nlos_bias(start.size, rng), 0.0)
            st.until[start] = t[first] + rng.random(start.size) * self._dwell(on)
        due = t >= st.until[sel]
        while due.any():
            switch = sel[due]
            on = ~st.active[switch]
            st.active[switch] = on
            st.bias_m[switch] = np.where(on, self._draw_nlos_bias(switch.size, rng), 0.0)
            st.until[switch] = st.until[switch] + self._dwell(on)
            due = t >= st.until[sel]
        st.last_t[sel] = t
        out[eligible] = st.bias_m[sel]
        return out

    def _block(self, node: int) -> None:
        """Start a blocked period of robot ``node``: a share of its links NLOS, each with its own bias."""
        cfg, bs, rng = self._config, self._blocked, self._nlos_rng
        n = len(self._ids)
        links = self._pair_index[node, np.arange(n) != node]
        count = max(1, round(rng.uniform(*cfg.nlos_blocked_share) * links.size))
        chosen = rng.choice(links, size=count, replace=False)
        bs.bias_m[node] = 0.0
        bs.bias_m[node, chosen] = self._draw_nlos_bias(count, rng)

    def _update_nlos_blocked(
        self, times: NDArray[np.float64], pair: NDArray[np.int64]
    ) -> NDArray[np.float64]:
        """``BLOCKED``: advance every robot's blocked periods through the call's times, in time order."""
        st, bs, rng = self._nlos, self._blocked, self._nlos_rng
        out = np.zeros(times.size)
        nodes = bs.nodes
        if nodes.size == 0 or times.size == 0:
            return out
        if np.isnan(bs.until[nodes[0]]):
            t0 = float(times.min())
            on = rng.random(nodes.size) < self._config.nlos_share
            for node in nodes[on].tolist():
                self._block(node)
            bs.on[nodes] = on
            bs.until[nodes] = t0 + rng.random(nodes.size) * self._dwell(on)
        pair_bias = bs.bias_m[bs.on].sum(axis=0)
        pending = np.ones(times.size, dtype=bool)
        while True:
            k = int(np.argmin(bs.until[nodes]))
            node, switch_t = int(nodes[k]), float(bs.until[nodes[k]])
            now = pending & (times < switch_t)
            out[now] = pair_bias[pair[now]]
            pending &= ~now
            if not pending.any():
                break
            blocked = not bs.on[node]
            bs.on[node] = blocked
            if blocked:
                self._block(node)
            else:
                bs.bias_m[node] = 0.0
            bs.until[node] = switch_t + float(self._dwell(np.array([blocked]))[0])
            pair_bias = bs.bias_m[bs.on].sum(axis=0)
        st.active[pair] = out > 0.0
        st.bias_m[pair] = out
        st.last_t[pair] = times
        return out

    def _exchange(
        self,
        times: NDArray[np.float64],
        init: NDArray[np.int64],
        resp: NDArray[np.int64],
        pair: NDArray[np.int64],
        distance: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Simulate ``M`` exchanges; returns ``(M,)`` ranges in metres and a ``(M,)`` mask of successes."""
        cfg, rng = self._config, self._rng
        m = times.size

        extra_m = self._update_nlos(times, pair)
        if cfg.range_offset_m:
            extra_m = extra_m + cfg.range_offset_m
        if cfg.signal_level_bias:
            extra_m = extra_m + signal_level_bias_m(distance, cfg.signal_level_at_1m_dbm)
        if cfg.range_noise_per_m:
            extra_m = extra_m + self._far_rng.normal(0.0, cfg.range_noise_per_m * np.asarray(distance))
        for p, lf in self._link_faults:
            sel = pair == p
            if sel.any():
                extra_m = extra_m + np.where(sel, lf.bias_at_times(times), 0.0)

        err_init = np.zeros(m)
        err_resp = np.zeros(m)
        for node, rf in self._reply_faults:
            as_init, as_resp = init == node, resp == node
            if as_init.any() or as_resp.any():
                ticks = rf.bias_at_times(times) * (2.0 / METRES_PER_TICK)  # 2 * bias / c, in ticks
                err_init = err_init + np.where(as_init, ticks, 0.0)
                err_resp = err_resp + np.where(as_resp, ticks, 0.0)

        noise = rng.normal(0.0, cfg.rx_noise_ticks, (m, 3))
        stamps = synthesize_exchange(
            distance,
            initiator_clock=NodeClock(self._clock_offset[init], self._drift_ppm[init]),
            responder_clock=NodeClock(self._clock_offset[resp], self._drift_ppm[resp]),
            start_s=times,
            reply_delay_s=cfg.reply_delay_s,
            final_delay_s=cfg.final_delay_s,
            initiator_antenna=AntennaDelay(self._true_tx[init], self._true_rx[init]),
            responder_antenna=AntennaDelay(self._true_tx[resp], self._true_rx[resp]),
            extra_tof_s=extra_m / SPEED_OF_LIGHT,
            rx_noise_ticks=noise,
            initiator_rx_error_ticks=err_init,
            responder_rx_error_ticks=err_resp,
        )
        ranges = np.asarray(
            twr_distance(
                stamps,
                cfg.scheme,
                initiator_antenna=AntennaDelay(self._cfg_tx[init], self._cfg_rx[init]),
                responder_antenna=AntennaDelay(self._cfg_tx[resp], self._cfg_rx[resp]),
            ),
            dtype=np.float64,
        ).reshape(m)

        keep = rng.random(m) >= cfg.dropout_probability
        for node, sf in self._silent:
            keep &= ~(((init == node) | (resp == node)) & sf.active_at_times(times))

        for node, gf in self._garbage:
            hit = (
                ((init == node) | (resp == node))
                & gf.active_at_times(times)
                & (rng.random(m) < gf.probability)
            )
            if hit.any():
                ranges = np.where(hit, self._garbage_values(m), ranges)
        return ranges, keep

    def _garbage_values(self, size: int) -> NDArray[np.float64]:
        """``(size,)`` garbage ranges: NaN, negative, or huge (above ``MAX_RANGE_M``), equally likely."""
        rng = self._rng
        kind = rng.integers(0, 3, size)
        negative = -rng.uniform(0.01, 100.0, size)
        huge = MAX_RANGE_M * 10.0 ** rng.uniform(0.5, 6.0, size)
        return np.where(kind == 0, np.nan, np.where(kind == 1, negative, huge))
