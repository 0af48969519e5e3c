"""Two-way-ranging arithmetic: timestamps synthesised from a known distance must give that distance back."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware.twr import (
    COUNTER_BITS,
    COUNTER_MODULUS,
    METRES_PER_TICK,
    SPEED_OF_LIGHT,
    SS_NOISE_GAIN,
    TICK_S,
    AntennaDelay,
    NodeClock,
    TimestampError,
    TwrScheme,
    TwrTimestamps,
    ds_noise_gain,
    ds_twr_distance,
    s_to_ticks,
    ss_twr_distance,
    synthesize_exchange,
    ticks_to_s,
    twr_distance,
    wrap_diff,
)

ONE_TICK_M = METRES_PER_TICK  # ~4.7 mm: one tick of time of flight in range
REPLY_S = 300e-6
ANTENNA = AntennaDelay(tx_ticks=16450.0, rx_ticks=16420.0)
ANTENNA_B = AntennaDelay(tx_ticks=16400.0, rx_ticks=16480.0)


def _exchange(distance: float = 5.0, **kwargs: object) -> TwrTimestamps:
    return synthesize_exchange(distance, reply_delay_s=REPLY_S, final_delay_s=REPLY_S, **kwargs)  # type: ignore[arg-type]


def test_constants_should_match_the_dw1000_counter() -> None:
    assert COUNTER_BITS == 40
    assert COUNTER_MODULUS == 2**40
    assert math.isclose(TICK_S, 15.65e-12, rel_tol=1e-3)
    assert SPEED_OF_LIGHT == 299_702_547.0
    assert math.isclose(METRES_PER_TICK, 0.004692, rel_tol=1e-3)
    assert ticks_to_s(s_to_ticks(1e-3)) == pytest.approx(1e-3, rel=1e-15)
    assert s_to_ticks(TICK_S) == pytest.approx(1.0)


def test_wrap_diff_should_take_differences_modulo_two_to_the_forty() -> None:
    assert wrap_diff(10, 3) == 7
    assert wrap_diff(5, COUNTER_MODULUS - 3) == 8
    assert wrap_diff(3, 10) == COUNTER_MODULUS - 7
    a = np.array([5, 100, 0], dtype=np.int64)
    b = np.array([COUNTER_MODULUS - 3, 40, COUNTER_MODULUS - 1], dtype=np.int64)
    np.testing.assert_array_equal(wrap_diff(a, b), [8, 60, 1])


@pytest.mark.parametrize("scheme", list(TwrScheme))
def test_exchange_should_recover_5m_within_one_tick(scheme: TwrScheme) -> None:
    ts = _exchange(
        5.0,
        initiator_clock=NodeClock(123_456_789, 0.0),
        responder_clock=NodeClock(987_654_321_000, 0.0),
        initiator_antenna=ANTENNA,
        responder_antenna=ANTENNA_B,
    )
    d = twr_distance(ts, scheme, initiator_antenna=ANTENNA, responder_antenna=ANTENNA_B)
    assert abs(d - 5.0) < ONE_TICK_M


@pytest.mark.parametrize("scheme", list(TwrScheme))
@pytest.mark.parametrize("initiator_offset_before_wrap", [1, 10_000, 19_000_000, 38_000_000])
def test_exchange_should_survive_counter_wrap_mid_exchange(
    scheme: TwrScheme, initiator_offset_before_wrap: int
) -> None:
    ts = _exchange(
        5.0,
        initiator_clock=NodeClock(COUNTER_MODULUS - initiator_offset_before_wrap, 0.0),
        responder_clock=NodeClock(COUNTER_MODULUS - 25_000_000, 0.0),
        initiator_antenna=ANTENNA,
        responder_antenna=ANTENNA,
    )
    assert ts.final_tx is not None and ts.final_rx is not None
    # Both counters really wrapped during the exchange.
    assert ts.final_tx < ts.poll_tx
    assert ts.final_rx < ts.poll_rx
    d = twr_distance(ts, scheme, initiator_antenna=ANTENNA, responder_antenna=ANTENNA)
    assert abs(d - 5.0) < ONE_TICK_M


def test_ss_twr_error_should_equal_relative_drift_times_reply_time() -> None:
    drift_a, drift_b = 10.0, -10.0  # 20 ppm relative
    ts = _exchange(
        5.0, initiator_clock=NodeClock(0, drift_a), responder_clock=NodeClock(4_000_000_000, drift_b)
    )
    error = twr_distance(ts, TwrScheme.SS_TWR) - 5.0
    predicted = (drift_a - drift_b) * 1e-6 * REPLY_S * SPEED_OF_LIGHT / 2.0
    assert predicted == pytest.approx(0.899, abs=0.001)
    assert error == pytest.approx(predicted, rel=0.02)


def test_ss_twr_error_should_flip_sign_with_the_relative_drift() -> None:
    ts = _exchange(5.0, initiator_clock=NodeClock(0, -10.0), responder_clock=NodeClock(0, 10.0))
    assert twr_distance(ts, TwrScheme.SS_TWR) - 5.0 == pytest.approx(-0.899, rel=0.02)


@pytest.mark.parametrize(("reply_s", "final_s"), [(300e-6, 300e-6), (300e-6, 1e-3), (2e-3, 250e-6)])
def test_ds_twr_should_cancel_drift_even_with_asymmetric_delays(reply_s: float, final_s: float) -> None:
    ts = synthesize_exchange(
        5.0,
        initiator_clock=NodeClock(17, 10.0),
        responder_clock=NodeClock(5_555_555, -10.0),
        reply_delay_s=reply_s,
        final_delay_s=final_s,
    )
    assert abs(twr_distance(ts, TwrScheme.SS_TWR) - 5.0) > 0.5  # the same exchange is badly off single-sided
    assert abs(twr_distance(ts, TwrScheme.DS_TWR) - 5.0) < 0.01


@pytest.mark.parametrize("scheme", list(TwrScheme))
def test_uncorrected_antenna_delay_should_add_half_the_four_delays(scheme: TwrScheme) -> None:
    ts = _exchange(5.0, initiator_antenna=ANTENNA, responder_antenna=ANTENNA_B)
    expected = (ANTENNA.total_ticks + ANTENNA_B.total_ticks) / 2.0 * METRES_PER_TICK
    assert expected > 100.0  # the raw DW1000 delays are worth ~150 m of range
    error = twr_distance(ts, scheme) - 5.0
    assert error > 0
    assert error == pytest.approx(expected, abs=0.01)


def test_antenna_delay_miscalibration_should_give_a_proportional_offset() -> None:
    ts = _exchange(5.0, initiator_antenna=ANTENNA, responder_antenna=ANTENNA_B)
    believed = AntennaDelay(ANTENNA.tx_ticks - 60.0, ANTENNA.rx_ticks - 40.0)  # 100 ticks too small
    d = twr_distance(ts, TwrScheme.DS_TWR, initiator_antenna=believed, responder_antenna=ANTENNA_B)
    assert d - 5.0 == pytest.approx(100.0 * METRES_PER_TICK / 2.0, abs=ONE_TICK_M)


@pytest.mark.parametrize("scheme", list(TwrScheme))
@pytest.mark.parametrize("faulty", ["initiator", "responder"])
def test_misreported_turnaround_should_bias_range_by_half_c_delta(scheme: TwrScheme, faulty: str) -> None:
    delta_ticks = 2.0 * 0.5 / METRES_PER_TICK  # 0.5 m of bias
    kwargs = {f"{faulty}_rx_error_ticks": delta_ticks}
    ts = _exchange(8.0, initiator_clock=NodeClock(0, 3.0), responder_clock=NodeClock(99, -4.0), **kwargs)
    if scheme is TwrScheme.DS_TWR:
        assert twr_distance(ts, scheme) - 8.0 == pytest.approx(0.5, abs=0.01)
    clean = _exchange(8.0, initiator_clock=NodeClock(0, 3.0), responder_clock=NodeClock(99, -4.0))
    shift = twr_distance(ts, scheme) - twr_distance(clean, scheme)
    assert shift == pytest.approx(0.5, abs=0.01)


def test_batched_exchanges_should_match_one_at_a_time() -> None:
    rng = np.random.default_rng(7)
    m = 50
    distance = rng.uniform(0.2, 80.0, m)
    offsets_a = rng.uniform(0, COUNTER_MODULUS, m)
    offsets_b = rng.uniform(0, COUNTER_MODULUS, m)
    drift_a = rng.uniform(-20, 20, m)
    drift_b = rng.uniform(-20, 20, m)
    starts = rng.uniform(0, 100, m)
    noise = rng.normal(0, 10, (m, 3))
    batch = synthesize_exchange(
        distance,
        initiator_clock=NodeClock(offsets_a, drift_a),
        responder_clock=NodeClock(offsets_b, drift_b),
        start_s=starts,
        rx_noise_ticks=noise,
    )
    ranges = twr_distance(batch, TwrScheme.DS_TWR)
    assert isinstance(ranges, np.ndarray) and ranges.shape == (m,)
    for k in range(m):
        one = synthesize_exchange(
            float(distance[k]),
            initiator_clock=NodeClock(float(offsets_a[k]), float(drift_a[k])),
            responder_clock=NodeClock(float(offsets_b[k]), float(drift_b[k])),
            start_s=float(starts[k]),
            rx_noise_ticks=noise[k],
        )
        assert isinstance(one.poll_rx, int)
        assert twr_distance(one, TwrScheme.DS_TWR) == pytest.approx(ranges[k], abs=1e-9)


@pytest.mark.parametrize(
    ("scheme", "gain"),
    [(TwrScheme.SS_TWR, SS_NOISE_GAIN), (TwrScheme.DS_TWR, ds_noise_gain(REPLY_S, REPLY_S))],
)
def test_receive_noise_should_propagate_with_the_documented_gain(scheme: TwrScheme, gain: float) -> None:
    rng = np.random.default_rng(3)
    m, sigma = 4000, 20.0
    ts = synthesize_exchange(
        np.full(m, 10.0),
        initiator_clock=NodeClock(rng.uniform(0, COUNTER_MODULUS, m), 0.0),
        responder_clock=NodeClock(rng.uniform(0, COUNTER_MODULUS, m), 0.0),
        rx_noise_ticks=rng.normal(0.0, sigma, (m, 3)),
    )
    errors = np.asarray(twr_distance(ts, scheme)) - 10.0
    assert errors.std() == pytest.approx(sigma * gain * METRES_PER_TICK, rel=0.05)
    assert abs(errors.mean()) < 0.005


def test_ds_noise_gain_should_be_0_61_for_equal_delays_and_half_for_extreme_asymmetry() -> None:
    assert ds_noise_gain(1e-3, 1e-3) == pytest.approx(math.sqrt(3 / 8))
    assert ds_noise_gain(1.0, 1e-9) == pytest.approx(math.sqrt(0.5), rel=1e-6)


def test_timestamps_outside_the_counter_should_be_rejected_with_the_field_name() -> None:
    with pytest.raises(TimestampError, match="resp_rx"):
        ss_twr_distance(0, 10, 20, COUNTER_MODULUS)
    with pytest.raises(TimestampError, match="poll_tx"):
        ss_twr_distance(-1, 10, 20, 30)
    with pytest.raises(TimestampError, match="final_rx"):
        ds_twr_distance(0, 1, 2, 3, 4, np.array([1.5]))
    with pytest.raises(TimestampError, match="final"):
        twr_distance(TwrTimestamps(0, 1, 2, 3), TwrScheme.DS_TWR)
    with pytest.raises(ValueError, match="rx_noise_ticks"):
        synthesize_exchange(1.0, rx_noise_ticks=[1.0, 2.0])


@settings(max_examples=150, deadline=None)
@example(  # found by this test: 10.02 mm off at 279 m with both clocks 18 ppm fast
    distance=279.06152367655443, drift_a=18.0, drift_b=18.0, before_wrap_a=0, before_wrap_b=0, start_s=0.0
)
@given(
    distance=st.floats(0.05, 300.0),
    drift_a=st.floats(-20.0, 20.0),
    drift_b=st.floats(-20.0, 20.0),
    before_wrap_a=st.integers(0, 60_000_000),
    before_wrap_b=st.integers(0, 60_000_000),
    start_s=st.floats(0.0, 3600.0),
)
def test_property_ds_recovers_and_ss_error_matches_drift_model(
    distance: float, drift_a: float, drift_b: float, before_wrap_a: int, before_wrap_b: int, start_s: float
) -> None:
    # Place each counter so that it wraps ``before_wrap`` ticks after the poll (anywhere in the exchange).
    clock_a = NodeClock(0.0, drift_a)
    clock_b = NodeClock(0.0, drift_b)
    clock_a = NodeClock(float(COUNTER_MODULUS - before_wrap_a) - float(clock_a.reading(start_s)), drift_a)
    clock_b = NodeClock(float(COUNTER_MODULUS - before_wrap_b) - float(clock_b.reading(start_s)), drift_b)
    ts = synthesize_exchange(
        distance,
        initiator_clock=clock_a,
        responder_clock=clock_b,
        start_s=start_s,
        reply_delay_s=REPLY_S,
        final_delay_s=REPLY_S,
        initiator_antenna=ANTENNA,
        responder_antenna=ANTENNA_B,
    )
    ds = twr_distance(ts, TwrScheme.DS_TWR, initiator_antenna=ANTENNA, responder_antenna=ANTENNA_B)
    # the drift of the reply times cancels; the time of flight itself is still counted by drifting clocks
    # (a scale error of up to their drift: 6 mm at 300 m and 20 ppm), on top of the timestamps' rounding
    assert abs(ds - distance) < 0.01 + distance * max(abs(drift_a), abs(drift_b)) * 1e-6
    ss = twr_distance(ts, TwrScheme.SS_TWR, initiator_antenna=ANTENNA, responder_antenna=ANTENNA_B)
    reply_true_s = round(REPLY_S / TICK_S) * TICK_S / (1 + drift_b * 1e-6)
    predicted = (
        distance * (1 + drift_a * 1e-6) + SPEED_OF_LIGHT * reply_true_s * (drift_a - drift_b) * 1e-6 / 2
    )
    assert abs(ss - predicted) < 0.01
