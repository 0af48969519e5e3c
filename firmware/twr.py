"""Two-way-ranging arithmetic on DW1000-style timestamps.

Every DW1000 transceiver stamps transmissions and receptions with a free-running 40-bit counter whose tick
is ``1 / (128 * 499.2 MHz)`` (about 15.65 ps); the counter wraps every ``2**40`` ticks (about 17.2 s).
A range comes from one exchange between an *initiator* ``A`` and a *responder* ``B``::

        A (initiator)                      B (responder)
    poll_tx  ──── poll ──────────────▶  poll_rx
    resp_rx  ◀─── response ───────────  resp_tx        (single-sided TWR stops here)
    final_tx ──── final ─────────────▶  final_rx       (double-sided TWR)

``poll_tx``, ``resp_rx`` and ``final_tx`` are read on A's clock; ``poll_rx``, ``resp_tx`` and ``final_rx``
on B's. Only differences between two timestamps of the *same* clock are meaningful, so every interval is
taken modulo ``2**40`` (:func:`wrap_diff`), which makes counter wrap-around mid-exchange harmless.

Antenna delays. The counter stamps events at the chip, not at the antenna: a transmission leaves the
antenna ``tx`` delay *after* its timestamp and a reception is stamped ``rx`` delay *after* the signal
reached the antenna. As DW1000 firmware does, the correction moves each timestamp to the antenna::

    tx_corrected = tx_reported + tx_delay        rx_corrected = rx_reported - rx_delay

so an interval measured from the node's own transmission to its own reception (a *round*) shrinks by
``tx_delay + rx_delay`` and an interval from a reception to the next transmission (a *reply*) grows by
the same amount. Left uncorrected, the four delays of an exchange add
``c * (tx_A + rx_A + tx_B + rx_B) / 2`` to the range: a positive common offset.

Everything here is pure and works on Python scalars or numpy arrays of one shape ``(M,)`` for a batch of
``M`` exchanges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, unique

import numpy as np
from numpy.typing import ArrayLike, NDArray

DW1000_CHIP_RATE_HZ = 499.2e6
"""The DW1000 base frequency; the timestamp counter runs at 128 times this rate."""

TICK_S = 1.0 / (128.0 * DW1000_CHIP_RATE_HZ)
"""Duration of one timestamp tick in seconds (about 15.65 ps)."""

COUNTER_BITS = 40
"""Width of the timestamp counter in bits."""

COUNTER_MODULUS = 1 << COUNTER_BITS
"""Number of distinct counter values; timestamps live in ``[0, COUNTER_MODULUS)``."""

SPEED_OF_LIGHT = 299_702_547.0
"""Propagation speed used for ranges, in m/s: the speed of light in air (vacuum value divided by a
refractive index of about 1.0003), as the Decawave reference firmware uses."""

METRES_PER_TICK = SPEED_OF_LIGHT * TICK_S
"""Distance light travels in air during one tick (about 4.69 mm). One tick of time of flight is one
tick of range, since the distance is ``c * ToF``."""


class FirmwareError(Exception):
    """Base class of every error raised by the ranging layer."""


class TimestampError(FirmwareError, ValueError):
    """A timestamp is not an integer counter value in ``[0, 2**40)``."""


@unique
class TwrScheme(Enum):
    """Which two-way-ranging exchange is used."""

    SS_TWR = "ss_twr"
    """Single-sided: poll and response; sensitive to clock drift times reply time."""
    DS_TWR = "ds_twr"
    """Asymmetric double-sided: poll, response and final; clock drift cancels to first order."""


@dataclass(frozen=True)
class AntennaDelay:
    """The antenna delays of one node, in ticks (float, or ``(M,)`` arrays for a batch of exchanges).

    Used both for the physical delays of a simulated node and for the values a node's firmware
    believes and corrects with.
    """

    tx_ticks: float | NDArray[np.float64] = 0.0
    """Time from the transmit timestamp until the signal leaves the antenna."""
    rx_ticks: float | NDArray[np.float64] = 0.0
    """Time from the signal reaching the antenna until the receive timestamp."""

    @property
    def total_ticks(self) -> float | NDArray[np.float64]:
        """``tx_ticks + rx_ticks``: the amount one round or one reply is corrected by."""
        return self.tx_ticks + self.rx_ticks


NO_ANTENNA_DELAY = AntennaDelay()
"""Zero antenna delays: timestamps taken as already referred to the antenna."""


@dataclass(frozen=True)
class NodeClock:
    """A node's timestamp counter relative to true time (scalars, or ``(M,)`` arrays for a batch).

    The counter reads ``offset_ticks + t * (1 + drift_ppm * 1e-6) / TICK_S`` modulo ``2**40`` at true
    time ``t`` seconds; a positive drift means the crystal runs fast.
    """

    offset_ticks: float | NDArray[np.float64] = 0.0
    """Counter value at true time zero."""
    drift_ppm: float | NDArray[np.float64] = 0.0
    """Frequency error of the crystal in parts per million."""

    @property
    def ticks_per_second(self) -> float | NDArray[np.float64]:
        """Counter ticks per true second."""
        return (1.0 + np.asarray(self.drift_ppm) * 1e-6) / TICK_S

    def reading(self, t_s: ArrayLike) -> NDArray[np.float64]:
        """Unrounded counter reading at true time ``t_s``, wrapped into ``[0, 2**40)``. Shape of ``t_s``."""
        raw = np.asarray(self.offset_ticks, dtype=np.float64) + np.asarray(t_s) * self.ticks_per_second
        return np.mod(raw, float(COUNTER_MODULUS))


IDEAL_CLOCK = NodeClock()
"""A counter at zero at true time zero, with no drift."""


@dataclass(frozen=True)
class TwrTimestamps:
    """The reported timestamps of one exchange, in ticks (ints, or int64 ``(M,)`` arrays for a batch).

    ``final_tx`` and ``final_rx`` are ``None`` for a single-sided exchange.
    """

    poll_tx: int | NDArray[np.int64]
    """Initiator's clock: the poll left."""
    poll_rx: int | NDArray[np.int64]
    """Responder's clock: the poll arrived."""
    resp_tx: int | NDArray[np.int64]
    """Responder's clock: the response left."""
    resp_rx: int | NDArray[np.int64]
    """Initiator's clock: the response arrived."""
    final_tx: int | NDArray[np.int64] | None = None
    """Initiator's clock: the final message left (double-sided only)."""
    final_rx: int | NDArray[np.int64] | None = None
    """Responder's clock: the final message arrived (double-sided only)."""

    @property
    def is_double_sided(self) -> bool:
        """True when the final message's timestamps are present."""
        return self.final_tx is not None and self.final_rx is not None


def ticks_to_s(ticks: ArrayLike) -> float | NDArray[np.float64]:
    """Convert ticks to seconds (scalar or array of any shape)."""
    return _scalar_or_array(np.asarray(ticks, dtype=np.float64) * TICK_S)


def s_to_ticks(seconds: ArrayLike) -> float | NDArray[np.float64]:
    """Convert seconds to (fractional, unwrapped) ticks (scalar or array of any shape)."""
    return _scalar_or_array(np.asarray(seconds, dtype=np.float64) / TICK_S)


def wrap_diff(a: int | NDArray[np.int64], b: int | NDArray[np.int64]) -> int | NDArray[np.int64]:
    """``(a - b) mod 2**40``: the ticks elapsed from counter value ``b`` to counter value ``a``.

    Works on Python ints and on int64 numpy arrays (broadcasting); the result is in ``[0, 2**40)``.
    """
    return (a - b) % COUNTER_MODULUS


def ss_twr_tof_ticks(round_ticks: ArrayLike, reply_ticks: ArrayLike) -> float | NDArray[np.float64]:
    """Single-sided time of flight ``(T_round - T_reply) / 2`` from antenna-corrected intervals.

    This is the paper's ``ToF = (T_init - T_res) / 2``. Inputs and output are ticks, same shapes.
    """
    return _scalar_or_array((np.asarray(round_ticks, dtype=np.float64) - np.asarray(reply_ticks)) / 2.0)


def ds_twr_tof_ticks(
    round1_ticks: ArrayLike, reply1_ticks: ArrayLike, round2_ticks: ArrayLike, reply2_ticks: ArrayLike
) -> float | NDArray[np.float64]:
    """Asymmetric double-sided time of flight from antenna-corrected intervals, in ticks.

    ``ToF = (Tround1 * Tround2 - Treply1 * Treply2) / (Tround1 + Tround2 + Treply1 + Treply2)``, where
    round 1 and reply 2 are the initiator's intervals and reply 1 and round 2 the responder's. A common
    clock-rate error on either side scales numerator and denominator alike and cancels to first order,
    and the reply delays need not be equal. Inputs and output share one shape.
    """
    r1 = np.asarray(round1_ticks, dtype=np.float64)
    p1 = np.asarray(reply1_ticks, dtype=np.float64)
    r2 = np.asarray(round2_ticks, dtype=np.float64)
    p2 = np.asarray(reply2_ticks, dtype=np.float64)
    return _scalar_or_array((r1 * r2 - p1 * p2) / (r1 + r2 + p1 + p2))


def ss_twr_distance(
    poll_tx: int | NDArray[np.int64],
    poll_rx: int | NDArray[np.int64],
    resp_tx: int | NDArray[np.int64],
    resp_rx: int | NDArray[np.int64],
    *,
    initiator_antenna: AntennaDelay = NO_ANTENNA_DELAY,
    responder_antenna: AntennaDelay = NO_ANTENNA_DELAY,
) -> float | NDArray[np.float64]:
    """Distance in metres from the four raw timestamps of a single-sided exchange.

    Timestamps are 40-bit tick counts (ints or int64 ``(M,)`` arrays); the antenna delays are those the
    firmware corrects with. Returns a float, or a ``(M,)`` array for array input.
    """
    poll_tx, poll_rx, resp_tx, resp_rx = _checked(
        poll_tx=poll_tx, poll_rx=poll_rx, resp_tx=resp_tx, resp_rx=resp_rx
    )
    round_ticks = wrap_diff(resp_rx, poll_tx) - initiator_antenna.total_ticks
    reply_ticks = wrap_diff(resp_tx, poll_rx) + responder_antenna.total_ticks
    return _scalar_or_array(np.asarray(ss_twr_tof_ticks(round_ticks, reply_ticks)) * METRES_PER_TICK)


def ds_twr_distance(
    poll_tx: int | NDArray[np.int64],
    poll_rx: int | NDArray[np.int64],
    resp_tx: int | NDArray[np.int64],
    resp_rx: int | NDArray[np.int64],
    final_tx: int | NDArray[np.int64],
    final_rx: int | NDArray[np.int64],
    *,
    initiator_antenna: AntennaDelay = NO_ANTENNA_DELAY,
    responder_antenna: AntennaDelay = NO_ANTENNA_DELAY,
) -> float | NDArray[np.float64]:
    """Distance in metres from the six raw timestamps of an asymmetric double-sided exchange.

    Timestamps are 40-bit tick counts (ints or int64 ``(M,)`` arrays); the antenna delays are those the
    firmware corrects with. Returns a float, or a ``(M,)`` array for array input.
    """
    poll_tx, poll_rx, resp_tx, resp_rx, final_tx, final_rx = _checked(
        poll_tx=poll_tx,
        poll_rx=poll_rx,
        resp_tx=resp_tx,
        resp_rx=resp_rx,
        final_tx=final_tx,
        final_rx=final_rx,
    )
    a_total = initiator_antenna.total_ticks
    b_total = responder_antenna.total_ticks
    round1 = wrap_diff(resp_rx, poll_tx) - a_total
    reply1 = wrap_diff(resp_tx, poll_rx) + b_total
    round2 = wrap_diff(final_rx, resp_tx) - b_total
    reply2 = wrap_diff(final_tx, resp_rx) + a_total
    return _scalar_or_array(np.asarray(ds_twr_tof_ticks(round1, reply1, round2, reply2)) * METRES_PER_TICK)


def twr_distance(
    timestamps: TwrTimestamps,
    scheme: TwrScheme = TwrScheme.DS_TWR,
    *,
    initiator_antenna: AntennaDelay = NO_ANTENNA_DELAY,
    responder_antenna: AntennaDelay = NO_ANTENNA_DELAY,
) -> float | NDArray[np.float64]:
    """Distance in metres of one exchange (or a batch) with the given scheme.

    Raises :class:`TimestampError` when ``scheme`` is double-sided and the final timestamps are missing.
    """
    ts = timestamps
    if scheme is TwrScheme.SS_TWR:
        return ss_twr_distance(
            ts.poll_tx,
            ts.poll_rx,
            ts.resp_tx,
            ts.resp_rx,
            initiator_antenna=initiator_antenna,
            responder_antenna=responder_antenna,
        )
    if ts.final_tx is None or ts.final_rx is None:
        raise TimestampError("double-sided ranging needs final_tx and final_rx, got None")
    return ds_twr_distance(
        ts.poll_tx,
        ts.poll_rx,
        ts.resp_tx,
        ts.resp_rx,
        ts.final_tx,
        ts.final_rx,
        initiator_antenna=initiator_antenna,
        responder_antenna=responder_antenna,
    )


def synthesize_exchange(
    distance_m: ArrayLike,
    *,
    initiator_clock: NodeClock = IDEAL_CLOCK,
    responder_clock: NodeClock = IDEAL_CLOCK,
    start_s: ArrayLike = 0.0,
    reply_delay_s: float = 300e-6,
    final_delay_s: float = 300e-6,
    initiator_antenna: AntennaDelay = NO_ANTENNA_DELAY,
    responder_antenna: AntennaDelay = NO_ANTENNA_DELAY,
    extra_tof_s: ArrayLike = 0.0,
    rx_noise_ticks: ArrayLike | None = None,
    initiator_rx_error_ticks: ArrayLike = 0.0,
    responder_rx_error_ticks: ArrayLike = 0.0,
) -> TwrTimestamps:
    """The raw timestamps a double-sided exchange over ``distance_m`` would report.

    Scalars give int timestamps; any ``(M,)`` array argument gives int64 ``(M,)`` arrays (broadcast).
    The single-sided exchange is the first four timestamps of the same exchange.

    Args:
        distance_m: true antenna-to-antenna distance in metres.
        initiator_clock, responder_clock: each node's counter offset and crystal drift.
        start_s: true time (seconds) at which the initiator stamps its poll.
        reply_delay_s: the responder's turnaround, poll reception to response transmission, counted in
            *its own* ticks (as a DW1000 schedules a delayed transmission), so its true length drifts.
        final_delay_s: the initiator's turnaround, response reception to final transmission.
        initiator_antenna, responder_antenna: the *physical* antenna delays of each node (ticks).
        extra_tof_s: extra propagation time per flight, e.g. a non-line-of-sight detour (seconds).
        rx_noise_ticks: noise added to ``(poll_rx, resp_rx, final_rx)``: shape ``(3,)`` or ``(M, 3)``;
            ``None`` for none.
        initiator_rx_error_ticks, responder_rx_error_ticks: a systematic error added to every receive
            timestamp of that node (a misreported turnaround: its replies read this much short and its
            rounds this much long).

    Transmissions are scheduled on whole ticks: the responder transmits exactly ``round(reply_delay_s /
    TICK_S)`` ticks after its noise-free, rounded poll reception stamp, the initiator likewise; the
    timestamp noise affects only what is reported. Reception stamps are rounded to whole ticks.
    """
    kA = np.asarray(initiator_clock.ticks_per_second, dtype=np.float64)
    kB = np.asarray(responder_clock.ticks_per_second, dtype=np.float64)
    tof = np.asarray(distance_m, dtype=np.float64) / SPEED_OF_LIGHT + np.asarray(extra_tof_s)
    a_tx = np.asarray(initiator_antenna.tx_ticks, dtype=np.float64) * TICK_S
    a_rx = np.asarray(initiator_antenna.rx_ticks, dtype=np.float64) * TICK_S
    b_tx = np.asarray(responder_antenna.tx_ticks, dtype=np.float64) * TICK_S
    b_rx = np.asarray(responder_antenna.rx_ticks, dtype=np.float64) * TICK_S
    reply_b = float(round(reply_delay_s / TICK_S))
    reply_a = float(round(final_delay_s / TICK_S))

    # Local counter readings at the poll instant; A's poll goes out on a whole tick.
    a0 = np.floor(initiator_clock.reading(start_s))
    b0 = responder_clock.reading(start_s)
    # tau: true seconds since the poll stamp.
    tau_poll_rx = a_tx + tof + b_rx
    poll_rx_clean = b0 + tau_poll_rx * kB
    resp_tx = np.rint(poll_rx_clean) + reply_b
    tau_resp_tx = tau_poll_rx + (resp_tx - poll_rx_clean) / kB
    tau_resp_rx = tau_resp_tx + b_tx + tof + a_rx
    resp_rx_clean = a0 + tau_resp_rx * kA
    final_tx = np.rint(resp_rx_clean) + reply_a
    tau_final_tx = tau_resp_rx + (final_tx - resp_rx_clean) / kA
    tau_final_rx = tau_final_tx + a_tx + tof + b_rx
    final_rx_clean = b0 + tau_final_rx * kB

    if rx_noise_ticks is None:
        n1 = n2 = n3 = 0.0
    else:
        noise = np.asarray(rx_noise_ticks, dtype=np.float64)
        if noise.shape[-1:] != (3,):
            raise ValueError(f"rx_noise_ticks must have shape (3,) or (M, 3), got {noise.shape}")
        n1, n2, n3 = noise[..., 0], noise[..., 1], noise[..., 2]
    err_a = np.asarray(initiator_rx_error_ticks, dtype=np.float64)
    err_b = np.asarray(responder_rx_error_ticks, dtype=np.float64)

    def stamp(value: NDArray[np.float64]) -> int | NDArray[np.int64]:
        wrapped = np.rint(value).astype(np.int64) % COUNTER_MODULUS
        return int(wrapped) if wrapped.ndim == 0 else wrapped

    return TwrTimestamps(
        poll_tx=stamp(a0),
        poll_rx=stamp(poll_rx_clean + n1 + err_b),
        resp_tx=stamp(resp_tx),
        resp_rx=stamp(resp_rx_clean + n2 + err_a),
        final_tx=stamp(final_tx),
        final_rx=stamp(final_rx_clean + n3 + err_b),
    )


def ds_noise_gain(reply_delay_s: float, final_delay_s: float) -> float:
    """Standard deviation of DS-TWR ToF error per unit of receive-timestamp noise (same units).

    With independent noise of std ``s`` on the three receive stamps and turnarounds ``P1`` (responder)
    and ``P2`` (initiator), the ToF error is ``a*n1 + n2/2 + b*n3`` with ``a = P2 / (2 (P1 + P2))`` and
    ``b = P1 / (2 (P1 + P2))``, so its std is ``s * sqrt(a**2 + b**2 + 1/4)`` (``0.61 s`` when equal).
    """
    total = reply_delay_s + final_delay_s
    a = final_delay_s / (2.0 * total)
    b = reply_delay_s / (2.0 * total)
    return math.sqrt(a * a + b * b + 0.25)


SS_NOISE_GAIN = math.sqrt(0.5)
"""Standard deviation of SS-TWR ToF error per unit of receive-timestamp noise: ``(n1 + n2) / 2``."""


def _checked(**stamps: int | NDArray[np.int64]) -> list[int | NDArray[np.int64]]:
    """Validate 40-bit timestamps; returns them as given (Python ints) or as int64 arrays."""
    out: list[int | NDArray[np.int64]] = []
    for name, value in stamps.items():
        if isinstance(value, bool):
            raise TimestampError(f"{name} must be an integer tick count, got bool")
        if isinstance(value, int | np.integer):
            if not 0 <= int(value) < COUNTER_MODULUS:
                raise TimestampError(f"{name}={value} is outside the 40-bit counter range [0, 2**40)")
            out.append(int(value))
            continue
        arr = np.asarray(value)
        if not np.issubdtype(arr.dtype, np.integer):
            raise TimestampError(f"{name} must hold integer tick counts, got dtype {arr.dtype}")
        arr = arr.astype(np.int64, copy=False)
        if arr.size and (arr.min() < 0 or arr.max() >= COUNTER_MODULUS):
            raise TimestampError(f"{name} has values outside the 40-bit counter range [0, 2**40)")
        out.append(arr)
    return out


def _scalar_or_array(value: NDArray[np.float64]) -> float | NDArray[np.float64]:
    arr = np.asarray(value)
    return float(arr) if arr.ndim == 0 else arr
