"""The detection stress matrix and the firmware simulator's new axes.

These tests check that the instrument works (simulators express each axis, cells run end to end and are
pooled, ordered and written as documented); they never assert how well the detector does."""

from __future__ import annotations

import csv
import json
import math
from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from agent.cli import default_frame_config, main
from agent.estimation import EstimationError
from agent.replay import replay
from firmware.faults import ReplyTimingFault, ReplyTimingMode
from firmware.radio import NlosBias, NlosModel, RadioConfig, RadioConfigError, SimulatedRadio
from protocol.logs import RangeLog
from sim_harness.scenarios import FaultPlan, Placement, Scenario, ScenarioError, build
from sim_harness.score import score_run
from sim_harness.stress import (
    BASE,
    TARGETS,
    Cell,
    Mobility,
    NlosCase,
    Onset,
    RunNumbers,
    Simulator,
    StressError,
    margin,
    matrix,
    nlos_nodes,
    onset_latencies,
    pool,
    run_repetition,
    run_seed,
    run_stress,
    select_cells,
    simulate_cell,
    worst_first,
)
from sim_harness.world import hull_depth

IDS = [str(k) for k in range(1, 9)]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _positions(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {node: rng.uniform(0.0, 8.0, 2) for node in IDS}


def _rounds(radio: SimulatedRadio, rounds: int) -> list[tuple[list, frozenset]]:
    """Per round: the measurements and the NLOS links after it."""
    pos = _positions()
    out = []
    for k in range(rounds):
        ms = radio.ranging_round(k * radio.config.round_period_s, pos)
        out.append((ms, radio.nlos_links()))
    return out


# -- the firmware simulator's axes ----------------------------------------------------------------------


def test_range_offset_should_add_exactly_that_offset_to_every_range() -> None:
    plain = _rounds(SimulatedRadio(IDS, RadioConfig(), seed=4), 5)
    shifted = _rounds(SimulatedRadio(IDS, RadioConfig(range_offset_m=0.25), seed=4), 5)
    a = np.array([m.range_m for ms, _ in plain for m in ms])
    b = np.array([m.range_m for ms, _ in shifted for m in ms])
    assert a.size == 5 * 28
    # the same noise; only the timestamps' tick resolution (4.7 mm of flight) moves single ranges
    assert np.mean(b - a) == pytest.approx(0.25, abs=5e-4)
    np.testing.assert_allclose(b - a, 0.25, atol=5e-3)


@pytest.mark.slow
def test_nlos_episodes_should_alternate_with_uniform_dwells_and_leave_other_links_noise_alone() -> None:
    config = RadioConfig(
        nlos_model=NlosModel.EPISODES,
        nlos_bias_distribution=NlosBias.EXPONENTIAL,
        nlos_bias_mean_m=0.35,
        nlos_nodes=frozenset({"5"}),
    )
    with_nlos = _rounds(SimulatedRadio(IDS, config, seed=9), 1000)
    without = _rounds(SimulatedRadio(IDS, RadioConfig(), seed=9), 1000)
    for (ms, links), (ms0, _) in zip(with_nlos, without, strict=True):
        assert all("5" in pair for pair in links)
        for m, m0 in zip(ms, ms0, strict=True):
            if "5" not in m.pair:
                assert m.range_m == m0.range_m  # NLOS draws from its own stream
    pair = ("4", "5")
    state = np.array([pair in links for _, links in with_nlos])
    edges = np.flatnonzero(np.diff(state.astype(int)))
    runs = np.diff(edges) * 0.1  # complete runs between switches, seconds
    nlos_runs = runs[state[edges[:-1] + 1]]
    los_runs = runs[~state[edges[:-1] + 1]]
    assert nlos_runs.size >= 5 and los_runs.size >= 5
    assert nlos_runs.min() >= 0.9 and nlos_runs.max() <= 5.1
    assert los_runs.min() >= 2.9 and los_runs.max() <= 10.1
    radio = SimulatedRadio(IDS, config, seed=2)
    biases = []
    for k in range(1500):
        radio.ranging_round(k * 0.1, _positions())
        biases.extend(radio.nlos_bias_m().values())
    unique = np.unique(np.round(biases, 12))
    assert unique.size > 40
    assert unique.std() / unique.mean() == pytest.approx(1.0, abs=0.25)  # exponential: sd = mean


@pytest.mark.slow
def test_a_blocked_robot_should_put_most_of_its_links_in_nlos_together() -> None:
    config = RadioConfig(nlos_model=NlosModel.BLOCKED, nlos_nodes=frozenset({"5"}))
    rounds = _rounds(SimulatedRadio(IDS, config, seed=3), 1500)
    counts = np.array([len(links) for _, links in rounds])
    assert all("5" in pair for _, links in rounds for pair in links)
    blocked = counts[counts > 0]
    assert blocked.size > 200
    assert np.mean(blocked >= 4) > 0.95  # 60-100 % of 7 links (a round that straddles a switch has fewer)
    assert 0.15 < blocked.size / counts.size < 0.5


def test_new_radio_fields_should_be_checked() -> None:
    with pytest.raises(RadioConfigError, match="nlos_dwell_s"):
        RadioConfig(nlos_dwell_s=(5.0, 1.0))
    with pytest.raises(RadioConfigError, match="nlos_blocked_share"):
        RadioConfig(nlos_blocked_share=(0.5, 1.5))
    with pytest.raises(RadioConfigError, match="range_offset_m"):
        RadioConfig(range_offset_m=math.inf)
    with pytest.raises(RadioConfigError, match="nlos_model"):
        RadioConfig(nlos_model="blocked")  # type: ignore[arg-type]


def test_the_signal_level_bias_should_shorten_short_links_and_lengthen_long_ones() -> None:
    from firmware.radio import SIGNAL_LEVEL_BIAS_CM, signal_level_bias_m

    bias = signal_level_bias_m(np.array([0.05, 1.0, 3.55, 40.0]), -65.0)
    # held at the table's ends; -65 dBm at 1 m and 3.55 m at -76 dBm, between -77 and -75 dBm's entries
    assert bias[0] == pytest.approx(SIGNAL_LEVEL_BIAS_CM[-1] / 100)
    assert bias[1] == pytest.approx(SIGNAL_LEVEL_BIAS_CM[14] / 100)
    assert bias[2] == pytest.approx((SIGNAL_LEVEL_BIAS_CM[8] + SIGNAL_LEVEL_BIAS_CM[9]) / 200, abs=2e-3)
    assert bias[3] == pytest.approx(SIGNAL_LEVEL_BIAS_CM[0] / 100)
    with pytest.raises(RadioConfigError, match="signal_level_at_1m_dbm"):
        RadioConfig(signal_level_at_1m_dbm=math.nan)
    # the radio adds it to every exchange: a pair 1 m apart reads about 18 cm short
    for level, expected in ((False, 0.0), (True, SIGNAL_LEVEL_BIAS_CM[14] / 100)):
        radio = SimulatedRadio(("1", "2"), RadioConfig(range_noise_m=0.01, signal_level_bias=level), seed=2)
        ranges = [m.range_m for k in range(20) if (m := radio.measure(0.1 * k, "1", "2", 1.0)) is not None]
        assert np.median(ranges) - 1.0 == pytest.approx(expected, abs=0.01)


def test_range_noise_per_metre_should_grow_with_the_link_and_leave_the_other_draws_alone() -> None:
    with pytest.raises(RadioConfigError, match="range_noise_per_m"):
        RadioConfig(range_noise_per_m=-0.01)

    def ranges(per_m: float, distance: float) -> np.ndarray:
        radio = SimulatedRadio(("1", "2"), RadioConfig(range_noise_per_m=per_m), seed=5)
        measured = [radio.measure(0.1 * k, "1", "2", distance) for k in range(400)]
        return np.array([m.range_m for m in measured if m is not None])

    for distance in (1.0, 10.0):
        plain, far = ranges(0.0, distance), ranges(0.02, distance)
        assert plain.std() == pytest.approx(0.07, rel=0.15)
        # the same timestamp noise in both: what differs is the growing part alone
        assert (far - plain).std() == pytest.approx(0.02 * distance, rel=0.15)


def test_a_ramp_should_grow_at_its_rate_until_its_full_size() -> None:
    fault = ReplyTimingFault.ramping("3", 0.1, -1.0, start_s=2.0, end_s=30.0)
    assert fault.mode is ReplyTimingMode.DRIFTING and fault.ramp_rate_m_s == pytest.approx(0.1)
    assert fault.bias_at(7.0) == pytest.approx(-0.5)
    assert fault.bias_at(15.0) == pytest.approx(-1.0)
    assert ReplyTimingFault("3", 1.0).ramp_rate_m_s is None


def test_fault_plan_should_start_faulty_draw_ramp_rates_and_place_the_node_at_onset() -> None:
    plan = FaultPlan(
        bias_m=(0.6, 0.6),
        starts_faulty=True,
        mode=ReplyTimingMode.DRIFTING,
        ramp_rate_m_s=(0.2, 0.2),
        nominal_s=(2.0, 3.0),
        fault_s=(2.0, 3.0),
    )
    scenario = Scenario(name="t", description="t", duration_s=30.0, fault_plan=plan)
    _, _, faults = build(scenario, 5)
    assert faults[0].start_s == 0.0
    assert all(f.ramp_s == pytest.approx(3.0) for f in faults)
    for placement in (Placement.HULL, Placement.INSIDE):
        placed = replace(scenario, fault_plan=replace(plan, placement=placement, starts_faulty=False))
        world, _, faults = build(placed, 6)
        assert len(faults) >= 5
        for f in faults:
            depth = hull_depth(world.position_array(f.start_s))
            k = world.ids.index(f.node)
            assert (depth[k] == 0.0) == (placement is Placement.HULL)
    with pytest.raises(ScenarioError, match="positions"):
        replace(plan, placement=Placement.HULL).generate(IDS, ("1", "2"), 10.0, 0)


def test_nlos_on_faulty_should_make_the_faulty_nodes_links_eligible() -> None:
    radio = RadioConfig(nlos_rate_hz=0.1, nlos_nodes=frozenset({"5"}))
    plan = FaultPlan(exclude=("5",))
    scenario = Scenario(name="t", description="t", radio=radio, fault_plan=plan, nlos_on_faulty=True)
    _, built, faults = build(scenario, 1)
    assert built.config.nlos_nodes == frozenset({"5"} | {f.node for f in faults})
    _, plain, _ = build(replace(scenario, nlos_on_faulty=False), 1)
    assert plain.config.nlos_nodes == frozenset({"5"})


def test_hull_depth_should_be_zero_on_the_hull_and_the_distance_to_it_inside() -> None:
    points = np.array([[0, 0], [4, 0], [4, 4], [0, 4], [2, 2], [1, 2], [2, 0]], dtype=float)
    np.testing.assert_allclose(hull_depth(points), [0, 0, 0, 0, 2, 1, 0])


# -- cells and the matrix -------------------------------------------------------------------------------


def test_cell_names_should_be_readable_and_tell_every_axis_apart() -> None:
    cell = replace(BASE, simulator=Simulator.PLAIN, fault_m=2.0, placement=Placement.HULL, nlos=NlosCase.EXP)
    assert cell.name == "plain/N8/+2m/mid/moving-hull/nlos-exp/off0"
    assert replace(BASE, fault_m=None).name == "firmware/N8/nominal/nlos-gamma/off0"
    variants = [
        replace(BASE, simulator=Simulator.PLAIN),
        replace(BASE, n_nodes=16),
        replace(BASE, fault_m=0.3),
        replace(BASE, sign=-1),
        replace(BASE, ramp_m_s=0.1),
        replace(BASE, onset=Onset.START),
        replace(BASE, fault_s=(2.0, 3.0)),
        replace(BASE, gap_s=(1.0, 2.0)),
        replace(BASE, mobility=Mobility.STATIC),
        replace(BASE, placement=Placement.INSIDE),
        replace(BASE, nlos=NlosCase.BLOCKED),
        replace(BASE, nlos=NlosCase.EXP, nlos_mean_m=0.5),
        replace(BASE, nlos_on_faulty=True),
        replace(BASE, offset_m=0.2),
        replace(BASE, dropout=0.1),
        replace(BASE, n_nodes=10, faulty=2),
        replace(BASE, simulator=Simulator.PLAIN, noise_m=0.03),
        replace(BASE, simulator=Simulator.PLAIN, heavy_tails=True),
        replace(BASE, fault_m=None),
    ]
    names = [BASE.name] + [v.name for v in variants]
    assert len(set(names)) == len(names)
    assert replace(BASE, n_nodes=10, faulty=2).name == "firmware/N10/2x+1m/mid/moving/nlos-gamma/off0"


def test_noise_cells_should_set_the_plain_simulators_noise_and_refuse_the_firmware_one() -> None:
    from sim_harness.plain_sim import Noise
    from sim_harness.stress import plain_config

    cell = replace(BASE, simulator=Simulator.PLAIN, noise_m=0.03, heavy_tails=True)
    assert cell.name == "plain/N8/+1m/mid/moving/nlos-gamma/off0/noise0.03/t-noise"
    config = plain_config(cell, 10.0)
    assert config.sigma_m == 0.03 and config.noise is Noise.STUDENT_T
    default = plain_config(replace(BASE, simulator=Simulator.PLAIN), 10.0)
    assert default.sigma_m == 0.07 and default.noise is Noise.GAUSSIAN
    with pytest.raises(StressError, match="plain simulator only"):
        replace(BASE, noise_m=0.03)
    with pytest.raises(StressError, match="noise_m must be positive"):
        replace(BASE, simulator=Simulator.PLAIN, noise_m=0.0)
    linked = replace(cell, heavy_tails=False, link_error_m=0.1, link_error_tau_s=5.0)
    assert linked.name == "plain/N8/+1m/mid/moving/nlos-gamma/off0/noise0.03/link0.1~5s"
    config = plain_config(linked, 10.0)
    assert (config.link_error_m, config.link_error_tau_s) == (0.1, 5.0)
    with pytest.raises(StressError, match="plain simulator only"):
        replace(BASE, link_error_m=0.1)
    with pytest.raises(StressError, match="link_error_tau_s"):
        replace(linked, link_error_m=0.0)
    slow = replace(BASE, simulator=Simulator.PLAIN, pair_rate_hz=(2, 5))
    assert slow.name == "plain/N8/+1m/mid/moving/nlos-gamma/off0/rate2-5Hz"
    assert plain_config(slow, 10.0).pair_rate_hz == (2.0, 5.0)
    assert any(c.pair_rate_hz for c in matrix())
    with pytest.raises(StressError, match="plain simulator only"):
        replace(BASE, pair_rate_hz=(2.0, 5.0))
    with pytest.raises(StressError, match="pair_rate_hz"):
        replace(slow, pair_rate_hz=(5.0, 2.0))


def test_fast_cells_should_drive_both_simulators_robots_at_their_speed() -> None:
    from sim_harness.stress import firmware_scenario, plain_config

    fast = replace(BASE, speed_m_s=1.0)
    assert fast.name == "firmware/N8/+1m/mid/moving/nlos-gamma/off0/speed1"
    assert firmware_scenario(fast, 10.0).max_speed == 1.0
    config = plain_config(replace(fast, simulator=Simulator.PLAIN), 10.0)
    assert (config.max_speed, config.acceleration_sd_m_s2) == (1.0, 2.0)
    assert plain_config(replace(BASE, simulator=Simulator.PLAIN), 10.0).max_speed == 0.3
    assert {c.simulator for c in matrix() if c.speed_m_s == 1.0} == set(Simulator)
    with pytest.raises(StressError, match="speed_m_s"):
        replace(BASE, speed_m_s=0.0)


def test_uncalibrated_signal_level_far_noise_and_raised_cells_should_set_the_firmware_radio() -> None:
    from sim_harness.stress import firmware_scenario, simulate_cell

    cell = replace(BASE, fault_m=None, uncalibrated=True)
    assert cell.name == "firmware/N8/nominal/nlos-gamma/off0/uncal"
    radio = firmware_scenario(cell, 10.0).radio
    assert not radio.antenna_delays_calibrated
    assert firmware_scenario(BASE, 10.0).radio.antenna_delays_calibrated
    assert {c.n_nodes for c in matrix() if c.uncalibrated and c.nominal} == {8, 16}
    for axis, value in (
        ("uncalibrated", True),
        ("signal_level", True),
        ("noise_per_m", 0.01),
        ("raised_m", 1.5),
        ("dwell_s", 3.0),
    ):
        with pytest.raises(StressError, match="firmware simulator"):
            replace(BASE, simulator=Simulator.PLAIN, **{axis: value})
    with pytest.raises(StressError, match="noise_per_m"):
        replace(BASE, noise_per_m=-0.01)
    with pytest.raises(StressError, match="raised_m"):
        replace(BASE, raised_m=math.inf)
    raised = replace(BASE, fault_m=None, raised_m=1.5)
    assert raised.name == "firmware/N8/nominal/nlos-gamma/off0/raised1.5"
    assert firmware_scenario(raised, 10.0).antenna_heights == (("1", 1.5),)  # a static node
    assert firmware_scenario(BASE, 10.0).antenna_heights == ()
    assert {c.n_nodes for c in matrix() if c.raised_m and c.nominal} == {8, 16}
    with pytest.raises(StressError, match="dwell_s"):
        replace(BASE, dwell_s=-1.0)
    dwelling = replace(BASE, fault_m=None, dwell_s=3.0)
    assert dwelling.name == "firmware/N8/nominal/nlos-gamma/off0/dwell3"
    assert firmware_scenario(dwelling, 10.0).dwell_s == 3.0
    assert firmware_scenario(BASE, 10.0).dwell_s == 0.0
    assert {c.n_nodes for c in matrix() if c.dwell_s and c.nominal} == {8, 16, 32}
    far = replace(BASE, noise_per_m=0.01)
    assert far.name == "firmware/N8/+1m/mid/moving/nlos-gamma/off0/far0.01"
    assert firmware_scenario(far, 10.0).radio.range_noise_per_m == 0.01
    # the same faults, in units of a round's noise: the line-of-sight noise and the growing part's RMS
    near, grown = simulate_cell(BASE, 4, 12.0), simulate_cell(far, 4, 12.0)
    assert [t for t, _ in near.observability] == [t for t, _ in grown.observability] != []
    ratios = [g / n for (_, n), (_, g) in zip(near.observability, grown.observability, strict=True)]
    assert all(0.5 < r < 0.97 for r in ratios)
    level = replace(BASE, signal_level=True)
    assert level.name == "firmware/N8/+1m/mid/moving/nlos-gamma/off0/rsl"
    assert firmware_scenario(level, 10.0).radio.signal_level_bias
    # the ranges read long by the nominal delay's shortfall, and each node's links by its own share more:
    # a least-squares split of the links' median errors into one offset per node
    result = simulate_cell(replace(cell, nlos=NlosCase.NONE), 3, 4.0)
    index = {node: k for k, node in enumerate(result.ids)}
    errors: dict[tuple[int, int], list[float]] = {}
    for m in result.measurements:
        k = min(int(np.searchsorted(result.round_times, m.t)), len(result.round_times) - 1)
        a, b = index[m.src], index[m.dst]
        true = float(np.linalg.norm(result.positions[k, a] - result.positions[k, b]))
        errors.setdefault((min(a, b), max(a, b)), []).append(m.range_m - true)
    rows = np.zeros((len(errors), len(index)))
    for r, (a, b) in enumerate(errors):
        rows[r, [a, b]] = 1.0
    split = np.linalg.lstsq(rows, [float(np.median(e)) for e in errors.values()], rcond=None)[0]
    assert 2 * split.mean() == pytest.approx(radio.uncalibrated_offset_m, abs=0.1)
    assert 0.03 < split.std() < 0.12


def test_known_antenna_heights_should_keep_a_raised_module_from_being_taken_for_a_fault() -> None:
    cell = replace(BASE, fault_m=None, raised_m=1.5)
    log = RangeLog(simulate_cell(cell, run_seed(cell, 2, 0), 20.0).measurements, source="raised")
    level = default_frame_config()
    assert level.antenna_heights == ()
    excluded = Counter(node for frame in replay(log, level) for node in frame.excluded)
    assert set(excluded) == {"1"} and excluded["1"] > 40  # its links read 0.14-0.6 m long
    told = replace(level, antenna_heights={"1": 1.5})
    assert told.antenna_heights == (("1", 1.5),)
    assert not any(frame.excluded for frame in replay(log, told))
    for bad in ({"1": math.nan}, (("no id!", 1.0),), (("1",),)):
        with pytest.raises(EstimationError, match="antenna_heights"):
            replace(level, antenna_heights=bad)


def test_two_faults_should_come_together_and_need_a_swarm_that_can_isolate_them() -> None:
    cell = replace(BASE, simulator=Simulator.PLAIN, n_nodes=10, faulty=2, fault_m=0.6)
    result = simulate_cell(cell, 3, 20.0)
    counts = {len(nodes) for _, nodes in result.label_rows()}
    assert counts == {0, 2}
    assert not any(nodes & set(nlos_nodes(10)) for _, nodes in result.label_rows())
    for bad in (0, True, 1.5):
        with pytest.raises(StressError, match=r"Cell\.faulty must be a positive integer"):
            replace(BASE, faulty=bad)
    with pytest.raises(StressError, match=r"max_alarms: 2\)"):
        replace(BASE, faulty=3)


def test_matrix_should_hold_a_nominal_cell_for_every_nlos_model_and_n_on_both_simulators() -> None:
    cells = matrix()
    for sim in Simulator:
        nominal = [c for c in cells if c.simulator is sim and c.nominal]
        assert {c.nlos for c in nominal if c.n_nodes == 8} == set(NlosCase)
        assert {c.n_nodes for c in nominal} == {6, 8, 16, 32}
        models = (NlosCase.GAMMA, NlosCase.EXP, NlosCase.BLOCKED)
        assert {(n, m) for n in (16, 32) for m in models} <= {(c.n_nodes, c.nlos) for c in nominal}
        assert {c.n_nodes for c in cells if c.simulator is sim and c.onset is Onset.START} >= {8, 16, 32}
        sizes = {
            (c.fault_m, c.sign, c.onset) for c in cells if c.simulator is sim and c.nlos is NlosCase.GAMMA
        }
        assert {(s, g, o) for s in (0.1, 0.3, 0.6, 1.0, 2.0, 3.0) for g in (1, -1) for o in Onset} <= sizes
    linked = [c for c in cells if c.link_error_m]
    assert linked and all(c.simulator is Simulator.PLAIN for c in linked)
    assert {c.link_error_tau_s for c in linked} == {None, 5.0}
    assert any(c.nominal and c.nlos is NlosCase.NONE for c in linked)
    assert any(c.onset is Onset.START and c.fault_m == 0.4 for c in linked)
    assert len({c.name for c in cells}) == len(cells)
    assert 12 <= len(matrix(quick=True)) <= 30


def test_select_cells_should_filter_by_name_and_refuse_a_pattern_that_matches_nothing() -> None:
    cells = matrix(quick=True)
    plain = select_cells(cells, r"^plain/.*nominal")
    assert plain and all(c.simulator is Simulator.PLAIN and c.nominal for c in plain)
    with pytest.raises(StressError, match="matches none"):
        select_cells(cells, "no-such-cell")
    with pytest.raises(StressError, match="invalid regular expression"):
        select_cells(cells, "(")


def test_run_seeds_should_be_fixed_by_cell_repetition_and_base_seed() -> None:
    other = replace(BASE, fault_m=2.0)
    seeds = {run_seed(BASE, 0), run_seed(BASE, 1), run_seed(other, 0), run_seed(BASE, 0, base_seed=1)}
    assert len(seeds) == 4
    assert run_seed(BASE, 0) == run_seed(Cell(), 0)


def test_onset_latency_should_count_frames_from_the_first_observable_frame() -> None:
    f = frozenset({"3"})
    g = frozenset({"4"})
    none: frozenset[str] = frozenset()
    faulty = [none, f, f, f, f, none, g, g, g, none, f, f]
    excluded = [none, none, none, f, f, none, none, none, none, none, f, none]
    obs = [None, 2.0, 6.0, 9.0, 9.0, None, 7.0, 7.0, 7.0, None, 1.0, 1.0]
    times = [0.1 * k for k in range(len(faulty))]
    # interval 1: observable at frame 2, excluded at 3 -> 1; interval 2 never excluded -> inf;
    # interval 3 never observable -> left out
    assert onset_latencies(times, faulty, excluded, obs) == [1.0, math.inf]
    assert onset_latencies(times, faulty, [f] * len(faulty), obs) == [0.0, math.inf]


def _numbers(cell: Cell, rep: int, nominal: int, alarms: int, observable: int, right_obs: int) -> RunNumbers:
    return RunNumbers(
        cell=cell.name, repetition=rep, seed=rep, frames=nominal + observable, fault_frames=observable,
        nominal_frames=nominal, false_exclusions=alarms, right=right_obs, wrong=0,
        observable_frames=observable, right_observable=right_obs, clear_frames=observable,
        right_clear=right_obs, observable_onsets=1, onset_latencies=(1.0,), rmse_m=0.1, rmse_samples=10,
        crb_rms_m=0.05, crb_frames=10, release_frames=None, seconds=1.0,
    )  # fmt: skip


def test_pooling_should_sum_the_runs_and_the_worst_cell_should_come_first() -> None:
    a, b, c, d = (replace(BASE, fault_m=m) for m in (1.0, 2.0, 3.0, 0.6))
    pa = pool(a, [_numbers(a, 0, 100, 0, 50, 50), _numbers(a, 1, 100, 2, 50, 40)])
    assert pa.fe_pct == pytest.approx(1.0) and pa.right_observable_pct == pytest.approx(90.0)
    assert pa.rmse_over_crb == pytest.approx(2.0) and pa.misses == ("right_clear_pct",)
    pb = pool(b, [_numbers(b, 0, 100, 5, 50, 50)])
    pc = pool(c, [_numbers(c, 0, 100, 0, 50, 10)])
    pd = pool(d, [_numbers(d, 0, 100, 0, 50, 30)])
    assert pb.misses == ("fe_pct",) and pc.misses == ("right_clear_pct", "right_observable_pct")
    ordered = worst_first([pd, pa, pc, pb])
    assert [r.name for r in ordered] == [pb.name, pa.name, pc.name, pd.name]
    assert margin("fe_pct", 0.0) > 0 > margin("fe_pct", 3.0)
    assert margin("onset_frames", math.inf) == -1.0 and math.isnan(margin("right_pct", 50.0))
    assert set(TARGETS) == {"fe_pct", "right_clear_pct", "right_observable_pct", "onset_frames"}


# -- end to end -----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_cells_should_run_end_to_end_and_write_scoreable_runs(tmp_path) -> None:
    nominal = replace(BASE, fault_m=None, nlos=NlosCase.BLOCKED)
    plain = replace(BASE, simulator=Simulator.PLAIN, fault_m=1.5, gap_s=(1.0, 2.0), fault_s=(2.0, 3.0))
    result = run_stress(
        [nominal, plain],
        seeds=1,
        duration_s=6.0,
        processes=1,
        progress=False,
        out_dir=tmp_path,
        keep_runs=True,
    )
    by_name = {r.name: r for r in result.results}
    n, p = by_name[nominal.name], by_name[plain.name]
    assert n.nominal_frames > 50 and n.fault_frames == 0 and n.fe_pct is not None
    assert p.fault_frames > 0 and p.right_pct is not None and p.observable_onsets >= 1
    assert [r.name for r in result.results] == [r.name for r in worst_first(result.results)]
    run_dir = tmp_path / "runs" / plain.name.replace("/", "_") / "0"
    score = score_run(run_dir, run_dir / "frames.jsonl")
    assert (score.fault.right, score.fault.other) == (p.runs[0].right, p.runs[0].wrong)
    assert score.nominal.false_alarms == p.runs[0].false_exclusions
    assert json.loads((run_dir / "meta.json").read_text(encoding="utf-8"))["simulator"] == "plain"
    rows = list(csv.DictReader((tmp_path / "stress.csv").open(encoding="utf-8")))
    assert [r["cell"] for r in rows] == [r.name for r in result.results]
    data = json.loads((tmp_path / "stress.json").read_text(encoding="utf-8"))
    assert data["settings"]["seeds"] == 1 and len(data["cells"]) == 2
    assert nominal.name in (tmp_path / "stress.md").read_text(encoding="utf-8")
    assert (tmp_path / "stress.png").read_bytes()[:8] == PNG_SIGNATURE


def test_run_stress_should_replay_with_the_frame_config_it_is_given() -> None:
    cell = replace(BASE, fault_m=None, nlos=NlosCase.NONE, simulator=Simulator.PLAIN, n_nodes=5)
    slow = replace(default_frame_config(), period_s=0.5)
    result = run_stress([cell], slow, seeds=1, duration_s=5.0, processes=1, progress=False)
    assert result.results[0].frames == 9
    assert "period_s=0.5" in result.settings.frame_config


def test_one_repetition_should_run_alone_as_the_matrix_runs_it() -> None:
    (cell,) = select_cells(matrix(), r"^plain/N6/\+1m/mid/moving/nlos-gamma/off0$")
    pooled = run_stress([cell], seeds=2, duration_s=6.0, processes=1, progress=False).results[0]
    alone = run_repetition(cell.name, 1, duration_s=6.0)
    kept = ("seed", "frames", "fault_frames", "right", "wrong", "false_exclusions", "onset_latencies")
    assert alone.seed == run_seed(cell, 1)
    assert {k: getattr(alone, k) for k in kept} == {k: getattr(pooled.runs[1], k) for k in kept}
    with pytest.raises(StressError, match="no stress cell named"):
        run_repetition("plain/N6/no-such-cell", 0)


@pytest.mark.slow
def test_the_command_should_write_its_files_on_a_tiny_matrix(tmp_path, capsys) -> None:
    out = tmp_path / "stress"
    pattern = r"^(firmware|plain)/N6/nominal/nlos-gamma/off0$"
    argv = ["experiment", "stress", "--cells", pattern, "--seeds", "1", "--duration", "3", "--out", str(out)]
    assert main([*argv, "--quiet", "--processes", "2"]) == 0
    printed = capsys.readouterr().out
    assert "firmware/N6/nominal/nlos-gamma/off0" in printed and "plain/N6/nominal/nlos-gamma/off0" in printed
    for name in ("stress.csv", "stress.json", "stress.md", "stress.png"):
        assert (out / name).is_file()
    assert len(list(csv.DictReader((out / "stress.csv").open(encoding="utf-8")))) == 2
    assert main([*argv[:3], "nothing-matches", "--quiet"]) == 2
