"""The simulated radio: noise, drift, NLOS, dropouts and injected faults, all through the TWR arithmetic."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from firmware.faults import (
    FaultConfigError,
    GarbageOutput,
    LinkFault,
    ReplyTimingFault,
    ReplyTimingMode,
    SilentNode,
    fault_labels,
)
from firmware.radio import RadioConfig, RadioConfigError, RadioError, SimulatedRadio
from firmware.twr import METRES_PER_TICK, SPEED_OF_LIGHT, TwrScheme
from protocol.types import MAX_RANGE_M, RangeMeasurement

IDS = [str(k) for k in range(1, 9)]


def _positions(ids: Sequence[str], seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {node: rng.uniform(0.0, 15.0, 2) for node in ids}


def _run(radio: SimulatedRadio, positions: dict[str, np.ndarray], rounds: int, t0: float = 0.0):
    out: list[RangeMeasurement] = []
    for k in range(rounds):
        out.extend(radio.ranging_round(t0 + k * radio.config.round_period_s, positions))
    return out


def _errors(ms: Sequence[RangeMeasurement], positions: dict[str, np.ndarray]) -> np.ndarray:
    return np.array([m.range_m - float(np.linalg.norm(positions[m.src] - positions[m.dst])) for m in ms])


def _involves(ms: Sequence[RangeMeasurement], node: str) -> np.ndarray:
    return np.array([node in (m.src, m.dst) for m in ms])


def _as_arrays(ms: Sequence[RangeMeasurement]) -> tuple[np.ndarray, list[tuple[str, str]], np.ndarray]:
    return np.array([m.t for m in ms]), [(m.src, m.dst) for m in ms], np.array([m.range_m for m in ms])


def test_same_seed_should_give_identical_output_and_other_seeds_differ() -> None:
    cfg = RadioConfig(nlos_rate_hz=0.5, dropout_probability=0.1)
    faults = [GarbageOutput("2", 0.3), ReplyTimingFault("5", 0.4, ReplyTimingMode.INTERMITTENT, period_s=0.2)]
    pos = _positions(IDS)
    a = _run(SimulatedRadio(IDS, cfg, faults, seed=11), pos, 5)
    b = _run(SimulatedRadio(IDS, cfg, faults, seed=11), pos, 5)
    c = _run(SimulatedRadio(IDS, cfg, faults, seed=12), pos, 5)
    ta, pa, ra = _as_arrays(a)
    tb, pb, rb = _as_arrays(b)
    np.testing.assert_array_equal(ta, tb)
    assert pa == pb
    np.testing.assert_array_equal(ra, rb)  # NaN garbage compares equal here
    assert len(a) != len(c) or not np.array_equal(ra, _as_arrays(c)[2], equal_nan=True)


def test_a_stamp_shift_should_move_the_times_and_change_nothing_else() -> None:
    cfg = RadioConfig(nlos_rate_hz=0.5, dropout_probability=0.1)
    pos = _positions(IDS)
    plain, shifted = SimulatedRadio(IDS, cfg, seed=3), SimulatedRadio(IDS, cfg, seed=3)
    for k in range(3):
        a = plain.ranging_round(0.1 * k, pos)
        b = shifted.ranging_round(0.1 * k, pos, stamp_shift=100.0)
        assert [(m.src, m.dst, m.range_m) for m in a] == [(m.src, m.dst, m.range_m) for m in b]
        np.testing.assert_allclose([m.t for m in b], [m.t + 100.0 for m in a], rtol=0, atol=1e-9)


@pytest.mark.parametrize("scheme", list(TwrScheme))
def test_los_range_error_should_have_the_configured_std_and_zero_mean(scheme: TwrScheme) -> None:
    drift = 10.0 if scheme is TwrScheme.DS_TWR else 0.0  # SS-TWR is only unbiased with perfect clocks
    cfg = RadioConfig(scheme=scheme, range_noise_m=0.07, clock_drift_ppm=drift)
    pos = _positions(IDS)
    ms = _run(SimulatedRadio(IDS, cfg, seed=1), pos, 110)
    errors = _errors(ms, pos)
    assert errors.size == 28 * 110
    assert errors.std() == pytest.approx(0.07, rel=0.2)
    assert abs(errors.mean()) < 0.01


def test_range_noise_knob_should_scale_the_error() -> None:
    pos = _positions(IDS)
    ms = _run(SimulatedRadio(IDS, RadioConfig(range_noise_m=0.02), seed=1), pos, 60)
    assert _errors(ms, pos).std() == pytest.approx(0.02, rel=0.2)


def test_reply_timing_fault_should_bias_every_range_of_that_node_and_no_other() -> None:
    pos = _positions(IDS)
    clean = _run(SimulatedRadio(IDS, seed=4), pos, 60)
    faulty = _run(SimulatedRadio(IDS, faults=[ReplyTimingFault("3", 0.5)], seed=4), pos, 60)
    involved = _involves(faulty, "3")
    err = _errors(faulty, pos)
    assert err[involved].mean() == pytest.approx(0.5, abs=0.02)
    assert abs(err[~involved].mean()) < 0.01
    # Same seed, same noise: the fault moves exactly the faulty node's ranges, as initiator and responder.
    shift = _as_arrays(faulty)[2] - _as_arrays(clean)[2]
    np.testing.assert_allclose(shift[involved], 0.5, atol=METRES_PER_TICK)
    np.testing.assert_array_equal(shift[~involved], 0.0)
    assert {m.src for m in faulty if m.dst == "3"} and {m.dst for m in faulty if m.src == "3"}


def test_reply_timing_fault_should_respect_window_ramp_and_intermittence() -> None:
    pos = _positions(IDS)
    period = RadioConfig().round_period_s
    faults = [
        ReplyTimingFault("2", 0.6, start_s=1.0, end_s=2.0),
        ReplyTimingFault("4", 1.0, ReplyTimingMode.DRIFTING, start_s=0.0, ramp_s=4.0),
        ReplyTimingFault("6", 0.8, ReplyTimingMode.INTERMITTENT, period_s=0.5, duty_cycle=0.5, seed=3),
    ]
    clean = SimulatedRadio(IDS, seed=9)
    radio = SimulatedRadio(IDS, faults=faults, seed=9)
    for k in range(40):
        t = k * period
        a, b = clean.ranging_round(t, pos), radio.ranging_round(t, pos)
        for ma, mb in zip(a, b, strict=True):
            shift = mb.range_m - ma.range_m
            expected = sum(f.bias_at(mb.t) for f in faults if f.node in (mb.src, mb.dst))
            assert shift == pytest.approx(expected, abs=0.006)
    on = [faults[2].bias_at(t) > 0 for t in np.arange(0, 100, 0.5)]
    assert 0.3 < np.mean(on) < 0.7
    assert faults[1].bias_at(2.0) == pytest.approx(0.5)
    assert faults[1].bias_at(9.0) == pytest.approx(1.0)
    assert faults[0].bias_at(0.5) == 0.0 and faults[0].bias_at(1.5) == 0.6 and faults[0].bias_at(2.0) == 0.0


def test_reply_timing_fault_should_convert_between_metres_and_seconds() -> None:
    fault = ReplyTimingFault("1", 0.3)
    assert fault.error_s == pytest.approx(2e-9, rel=0.01)  # 1 ns of timing error is ~15 cm of range
    assert ReplyTimingFault.from_error_s("1", fault.error_s).bias_m == pytest.approx(0.3)


def test_link_fault_should_affect_only_that_link() -> None:
    pos = _positions(IDS)
    clean = _run(SimulatedRadio(IDS, seed=5), pos, 20)
    faulty = _run(SimulatedRadio(IDS, faults=[LinkFault("7", "2", 0.8)], seed=5), pos, 20)
    shift = _as_arrays(faulty)[2] - _as_arrays(clean)[2]
    on_link = np.array([m.pair == ("2", "7") for m in faulty])
    assert on_link.sum() == 20
    np.testing.assert_allclose(shift[on_link], 0.8, atol=METRES_PER_TICK)  # timestamp quantisation
    np.testing.assert_array_equal(shift[~on_link], 0.0)


def test_silent_node_should_yield_no_measurements_involving_it_inside_its_window() -> None:
    pos = _positions(IDS)
    radio = SimulatedRadio(IDS, faults=[SilentNode("4", start_s=1.0, end_s=3.0)], seed=2)
    ms = _run(radio, pos, 50)
    during = [m for m in ms if 1.0 <= m.t < 3.0]
    outside = [m for m in ms if not 1.0 <= m.t < 3.0]
    assert not any(_involves(during, "4"))
    assert len(during) == 20 * 21  # the other 7 nodes keep ranging
    assert _involves(outside, "4").sum() == 30 * 7


def test_dropouts_should_reduce_the_count_by_the_probability() -> None:
    pos = _positions(IDS)
    ms = _run(SimulatedRadio(IDS, RadioConfig(dropout_probability=0.3), seed=6), pos, 200)
    total = 200 * 28
    assert len(ms) / total == pytest.approx(0.7, abs=0.02)


def test_nlos_bias_should_be_positive_persistent_and_confined_to_the_named_nodes() -> None:
    cfg = RadioConfig(
        nlos_rate_hz=0.5, nlos_mean_duration_s=5.0, nlos_nodes=frozenset({"3"}), range_noise_m=0.02
    )
    pos = _positions(IDS)
    radio = SimulatedRadio(IDS, cfg, seed=8)
    previous: dict[tuple[str, str], float] = {}
    kept = changed = 0
    nlos_errors, nlos_biases = [], []
    for k in range(100):
        ms = radio.ranging_round(k * cfg.round_period_s, pos)
        biases = radio.nlos_bias_m()
        assert set(biases) == set(radio.nlos_links())
        assert all("3" in link for link in biases)
        assert all(b > 0 for b in biases.values())
        for link, b in biases.items():
            if link in previous:
                kept += 1
                changed += previous[link] != b
        previous = biases
        for m in ms:
            if m.pair in biases:
                nlos_errors.append(_errors([m], pos)[0])
                nlos_biases.append(biases[m.pair])
    assert kept > 100  # links stay in NLOS over many consecutive rounds
    assert changed == 0  # and keep one bias per episode
    assert np.mean(nlos_biases) == pytest.approx(0.3, abs=0.1)
    residual = np.array(nlos_errors) - np.array(nlos_biases)
    assert abs(residual.mean()) < 0.01 and residual.std() < 0.03


def test_nlos_should_be_off_by_default() -> None:
    radio = SimulatedRadio(IDS, seed=1)
    _run(radio, _positions(IDS), 20)
    assert radio.nlos_links() == frozenset()


def test_ss_twr_should_show_drift_error_and_ds_twr_should_not() -> None:
    pos = _positions(IDS)
    base = {"clock_drift_ppm": 20.0, "range_noise_m": 0.01}
    ss_radio = SimulatedRadio(IDS, RadioConfig(scheme=TwrScheme.SS_TWR, **base), seed=3)
    ds_radio = SimulatedRadio(IDS, RadioConfig(scheme=TwrScheme.DS_TWR, **base), seed=3)
    ss, ds = _run(ss_radio, pos, 4), _run(ds_radio, pos, 4)
    drift = ss_radio.clock_drift_ppm()
    reply = ss_radio.config.reply_delay_s
    predicted = np.array([(drift[m.src] - drift[m.dst]) * 1e-6 * reply * SPEED_OF_LIGHT / 2 for m in ss])
    ss_err, ds_err = _errors(ss, pos), _errors(ds, pos)
    assert np.abs(ss_err).mean() > 0.2
    np.testing.assert_allclose(ss_err, predicted, atol=0.05)
    assert np.abs(ds_err).max() < 0.05


def test_garbage_should_appear_only_for_the_garbage_node() -> None:
    pos = _positions(IDS)
    ms = _run(SimulatedRadio(IDS, faults=[GarbageOutput("6", probability=0.5)], seed=7), pos, 40)
    r = _as_arrays(ms)[2]
    bad = ~np.isfinite(r) | (r < 0) | (r > MAX_RANGE_M)
    involved = _involves(ms, "6")
    assert not bad[~involved].any()
    assert bad[involved].mean() == pytest.approx(0.5, abs=0.1)
    assert np.isnan(r).any() and (r < 0).any() and (r[np.isfinite(r)] > MAX_RANGE_M).any()


def test_fault_labels_should_name_faulty_nodes_but_not_links_or_silent_nodes() -> None:
    faults = [
        ReplyTimingFault("1", 0.5, start_s=10.0),
        GarbageOutput("2", 0.2, end_s=5.0),
        LinkFault("3", "4", 0.7),
        SilentNode("5"),
        ReplyTimingFault("6", 0.5, ReplyTimingMode.INTERMITTENT, period_s=1.0, duty_cycle=0.5, seed=1),
    ]
    assert fault_labels(faults[:4], 0.0) == frozenset({"2"})
    assert fault_labels(faults[:4], 12.0) == frozenset({"1"})
    intermittent = faults[4]
    on_slots = [k for k in range(50) if "6" in fault_labels(faults, k + 0.5)]
    assert 10 < len(on_slots) < 40
    assert all(intermittent.bias_at(k + 0.25) > 0 for k in on_slots)
    radio = SimulatedRadio(IDS, faults=faults)
    assert radio.fault_labels(12.0) == fault_labels(faults, 12.0)


def test_initiator_should_alternate_and_times_should_spread_over_the_round() -> None:
    radio = SimulatedRadio(IDS, seed=0)
    pos = _positions(IDS)
    first, second = radio.ranging_round(0.0, pos), radio.ranging_round(0.1, pos)
    assert [(m.src, m.dst) for m in first] == list(radio.pairs)
    assert [(m.dst, m.src) for m in second] == list(radio.pairs)
    times = np.array([m.t for m in first])
    assert times[0] == 0.0 and np.all(np.diff(times) > 0) and times[-1] < 0.1


def test_uncalibrated_antenna_delays_should_add_the_configured_common_offset() -> None:
    pos = _positions(IDS)
    cfg = RadioConfig(antenna_delays_calibrated=False, uncalibrated_offset_m=0.5, range_noise_m=0.02)
    radio = SimulatedRadio(IDS, cfg, seed=10)
    ms = _run(radio, pos, 30)
    err = _errors(ms, pos)
    assert err.mean() == pytest.approx(0.5, abs=0.1)
    expected = np.array([radio.antenna_offset_m(m.src, m.dst) for m in ms])
    np.testing.assert_allclose(err, expected, atol=0.08)
    calibrated = SimulatedRadio(IDS, seed=10)
    assert abs(calibrated.antenna_offset_m("1", "2")) < 0.02


def test_measure_should_run_one_exchange() -> None:
    radio = SimulatedRadio(["a", "b"], RadioConfig(range_noise_m=0.01), seed=0)
    m = radio.measure(2.5, "b", "a", 12.0)
    assert m is not None and (m.t, m.src, m.dst) == (2.5, "b", "a")
    assert m.range_m == pytest.approx(12.0, abs=0.05)
    silent = SimulatedRadio(["a", "b"], faults=[SilentNode("a")])
    assert silent.measure(0.0, "a", "b", 3.0) is None


def test_bad_input_should_raise_clear_errors() -> None:
    with pytest.raises(RadioConfigError, match="dropout_probability"):
        RadioConfig(dropout_probability=1.5)
    with pytest.raises(RadioConfigError, match="range_noise_m"):
        RadioConfig(range_noise_m=-0.1)
    with pytest.raises(RadioConfigError, match="not in the network"):
        SimulatedRadio(IDS, faults=[SilentNode("99")])
    with pytest.raises(RadioConfigError, match="duplicate"):
        SimulatedRadio(["1", "1"])
    with pytest.raises(FaultConfigError, match="duty_cycle"):
        ReplyTimingFault("1", 0.5, ReplyTimingMode.INTERMITTENT, duty_cycle=2.0)
    with pytest.raises(FaultConfigError, match="window"):
        SilentNode("1", start_s=5.0, end_s=1.0)
    with pytest.raises(FaultConfigError, match="bias_m"):
        LinkFault("1", "2", math.nan)
    radio = SimulatedRadio(IDS)
    pos = _positions(IDS)
    with pytest.raises(RadioError, match="'8'"):
        radio.ranging_round(0.0, {k: v for k, v in pos.items() if k != "8"})
    with pytest.raises(RadioError, match="'2'"):
        radio.ranging_round(0.0, {**pos, "2": np.array([np.nan, 0.0])})
    with pytest.raises(RadioError, match="unknown node"):
        radio.measure(0.0, "1", "nope", 3.0)


def test_rounds_of_32_nodes_with_faults_and_dropouts_should_measure_most_pairs() -> None:
    ids = [str(k) for k in range(1, 33)]
    pos = _positions(ids)
    cfg = RadioConfig(nlos_rate_hz=0.2, dropout_probability=0.05)
    radio = SimulatedRadio(ids, cfg, faults=[ReplyTimingFault("3", 0.5), GarbageOutput("9", 0.2)], seed=0)
    radio.ranging_round(0.0, pos)
    for k in range(1, 31):
        ms = radio.ranging_round(k * 0.1, pos)
        assert 400 < len(ms) <= 496
