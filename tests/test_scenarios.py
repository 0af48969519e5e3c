"""Tests of the named scenarios and the simulation runner: reproducibility, fault truth, files."""

from __future__ import annotations

import itertools
import json
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from firmware.faults import GarbageOutput, LinkFault, ReplyTimingFault, ReplyTimingMode, SilentNode
from firmware.radio import RadioConfig
from protocol.logs import BadRow, read_labels, read_range_log, read_truth
from protocol.types import MAX_RANGE_M
from sim_harness.scenarios import (
    NLOS_NODE,
    SCENARIOS,
    BiasSign,
    FaultKind,
    FaultPlan,
    Scenario,
    ScenarioError,
    UnknownScenarioError,
    build,
    get_scenario,
)
from sim_harness.score import read_observability
from sim_harness.simulate import (
    DirtyRow,
    LinkKind,
    SimulationResult,
    read_links,
    run_scenario,
    simulate,
    write_run,
)

SEED = 3


def _short(name: str, duration_s: float) -> Scenario:
    return replace(get_scenario(name), duration_s=duration_s)


@pytest.fixture(scope="module")
def paper_like() -> SimulationResult:
    return simulate(get_scenario("paper-like"), SEED)


def _range_errors(result: SimulationResult) -> tuple[np.ndarray, np.ndarray, list]:
    """(M,) measured minus true distance at each measurement's time, (M,) injected bias expected on it
    (reply-timing and link faults at the measurement time plus the round's NLOS records), and the
    measurements in the same order."""
    world = build(result.scenario, result.seed).world
    index = {node: k for k, node in enumerate(world.ids)}
    ms = list(result.measurements)
    times = np.array([m.t for m in ms])
    pos = world.trajectory(times)
    i = np.array([index[m.src] for m in ms])
    j = np.array([index[m.dst] for m in ms])
    rows = np.arange(len(ms))
    true = np.linalg.norm(pos[rows, i] - pos[rows, j], axis=1)
    errors = np.array([m.range_m for m in ms]) - true
    expected = np.zeros(len(ms))
    for fault in result.faults:
        if isinstance(fault, ReplyTimingFault):
            on = np.array([fault.node in (m.src, m.dst) for m in ms])
            expected += np.where(on, fault.bias_at_times(times), 0.0)
        elif isinstance(fault, LinkFault):
            on = np.array([m.pair == fault.pair for m in ms])
            expected += np.where(on, fault.bias_at_times(times), 0.0)
    rate = result.scenario.round_rate_hz
    per_round: dict[tuple[int, str, str], float] = defaultdict(float)
    for rec in result.links:
        if rec.kind is LinkKind.NLOS:
            per_round[(round(rec.t * rate), rec.a, rec.b)] += rec.bias_m
    for k, m in enumerate(ms):
        r = int(np.floor(m.t * rate + 1e-9))
        expected[k] += per_round.get((r, *sorted((m.src, m.dst), key=int)), 0.0)
    return errors, expected, ms


# -- registry and construction -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_named_scenario_should_build_and_simulate_a_short_run(name: str) -> None:
    scenario = _short(name, 1.5)
    result = simulate(scenario, SEED)
    n = scenario.n_nodes
    assert result.ids == tuple(str(k) for k in range(1, n + 1))
    assert result.round_times.shape == (15,)
    assert result.positions.shape == (15, n, 2)
    pairs = {m.pair for m in result.measurements}
    assert len(pairs) == n * (n - 1) // 2
    ts = np.array([m.t for m in result.measurements])
    assert ts.min() >= 0.0 and ts.max() < scenario.duration_s
    assert np.all(np.diff(ts) >= 0)
    assert len(result.faulty) == 15


def test_get_scenario_should_name_the_valid_scenarios_when_unknown() -> None:
    with pytest.raises(UnknownScenarioError, match="paper-like") as info:
        get_scenario("paper_like")
    assert "swarm-32" in str(info.value) and "'paper_like'" in str(info.value)
    assert get_scenario("nominal").name == "nominal"


def test_named_scenarios_should_have_the_documented_shape() -> None:
    assert {SCENARIOS[k].n_nodes for k in ("paper-like", "nominal", "dirty")} == {8}
    assert SCENARIOS["two-faults"].n_nodes == 10
    assert (SCENARIOS["swarm-16"].n_nodes, SCENARIOS["swarm-32"].n_nodes) == (16, 32)
    assert all(s.sigma == pytest.approx(0.07) for s in SCENARIOS.values())
    assert SCENARIOS["nominal"].fault_plan is None and not SCENARIOS["nominal"].faults
    assert SCENARIOS["nominal"].radio.nlos_rate_hz == 0.0
    assert SCENARIOS["nominal-nlos"].radio.nlos_nodes == frozenset({NLOS_NODE})
    assert SCENARIOS["nominal-nlos"].fault_plan is None
    assert SCENARIOS["dirty"].dirty_rows > 0


def test_scenario_should_reject_invalid_values_with_a_clear_error() -> None:
    with pytest.raises(ScenarioError, match="n_nodes"):
        Scenario("x", "d", n_nodes=2)
    with pytest.raises(ScenarioError, match="duration_s"):
        Scenario("x", "d", duration_s=0.0)
    with pytest.raises(ScenarioError, match="outside"):
        Scenario("x", "d", n_nodes=4, faults=(SilentNode("9"),))
    with pytest.raises(ScenarioError, match="dirty_rows"):
        Scenario("x", "d", dirty_rows=1.5)
    with pytest.raises(ScenarioError, match="bias_m"):
        FaultPlan(bias_m=(1.0, 0.5))
    with pytest.raises(ScenarioError, match="n_faulty"):
        FaultPlan(n_faulty=0)
    with pytest.raises(ScenarioError, match="seed"):
        simulate(_short("nominal", 0.5), -1)
    plan = FaultPlan(n_faulty=3, candidates=("3", "4"))
    with pytest.raises(ScenarioError, match="choose from"):
        build(Scenario("x", "d", duration_s=5.0, fault_plan=plan), 0)


# -- fault plans ---------------------------------------------------------------------------------------------


def test_fault_plan_should_alternate_episodes_with_biases_in_range() -> None:
    plan = FaultPlan(bias_m=(0.3, 1.5), sign=BiasSign.NEGATIVE)
    ids = tuple(str(k) for k in range(1, 9))
    faults = plan.generate(ids, ("1", "2"), 120.0, seed=5)
    assert len(faults) >= 8
    assert all(isinstance(f, ReplyTimingFault) for f in faults)
    assert all(-1.5 <= f.bias_m <= -0.3 for f in faults)
    assert all(f.node not in ("1", "2") for f in faults)
    starts = [f.start_s for f in faults]
    assert starts == sorted(starts) and starts[0] >= 4.0
    gaps = [b.start_s - a.end_s for a, b in itertools.pairwise(faults)]
    assert all(4.0 <= g <= 8.0 for g in gaps)
    assert all(4.0 <= f.end_s - f.start_s <= 8.0 for f in faults[:-1])
    assert plan.generate(ids, ("1", "2"), 120.0, seed=5) == faults
    assert plan.generate(ids, ("1", "2"), 120.0, seed=6) != faults


def test_fault_plan_with_either_sign_should_draw_both_signs() -> None:
    faults = FaultPlan(sign=BiasSign.EITHER).generate(tuple("12345678"), ("1", "2"), 300.0, seed=1)
    signs = {np.sign(f.bias_m) for f in faults}
    assert signs == {-1.0, 1.0}


@pytest.mark.slow
def test_two_faults_plan_should_make_two_distinct_nodes_faulty_at_once() -> None:
    result = simulate(_short("two-faults", 30.0), SEED)
    sizes = Counter(len(s) for s in result.faulty)
    assert set(sizes) == {0, 2}
    windows = Counter((f.start_s, f.end_s) for f in result.faults)
    assert set(windows.values()) == {2}


@pytest.mark.slow
def test_drifting_scenario_should_ramp_each_bias_up_from_zero() -> None:
    result = simulate(_short("drifting", 30.0), SEED)
    faults = [f for f in result.faults if isinstance(f, ReplyTimingFault)]
    assert faults and all(f.mode is ReplyTimingMode.DRIFTING for f in faults)
    f = faults[0]
    k = result.ids.index(f.node)
    inside = (result.round_times >= f.start_s) & (result.round_times < f.end_s)
    bias = result.node_bias_m[inside, k]
    assert bias[0] < 0.1 * f.bias_m
    assert np.all(np.diff(bias) >= -1e-12)
    assert bias[-1] == pytest.approx(f.bias_m * min(1.0, (f.end_s - f.start_s - 0.1) / f.ramp_s), abs=0.05)


# -- paper-like run ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_paper_like_should_be_faulty_about_half_the_time_with_one_moving_node(
    paper_like: SimulationResult,
) -> None:
    share = np.mean([bool(s) for s in paper_like.faulty])
    assert 0.3 <= share <= 0.7
    assert {len(s) for s in paper_like.faulty} == {0, 1}
    faulty_nodes = set().union(*paper_like.faulty)
    assert faulty_nodes and not faulty_nodes & {"1", "2"}
    biases = paper_like.node_bias_m[paper_like.node_bias_m != 0]
    assert biases.min() >= 0.3 and biases.max() <= 1.5


@pytest.mark.slow
def test_paper_like_ranges_should_carry_exactly_the_recorded_biases(paper_like: SimulationResult) -> None:
    errors, expected, ms = _range_errors(paper_like)
    residual = errors - expected
    assert abs(residual.mean()) < 0.01
    assert 0.05 < residual.std() < 0.09
    faulty_links = expected > 0.25
    nlos = np.array([NLOS_NODE in (m.src, m.dst) for m in ms])
    on_fault = faulty_links & ~nlos
    assert on_fault.sum() > 1000
    assert errors[on_fault].mean() > 0.25
    assert abs(residual[on_fault].mean()) < 0.01
    clean = expected == 0.0
    assert abs(errors[clean].mean()) < 0.01


@pytest.mark.slow
def test_paper_like_nlos_should_stay_on_node_5_with_a_few_links_at_a_time(
    paper_like: SimulationResult,
) -> None:
    nlos = [r for r in paper_like.links if r.kind is LinkKind.NLOS]
    assert nlos and all(NLOS_NODE in (r.a, r.b) for r in nlos)
    per_round = Counter(r.t for r in nlos)
    mean = sum(per_round.values()) / paper_like.round_times.size
    assert 1.0 <= mean <= 3.5
    biases = np.array([r.bias_m for r in nlos])
    assert 0.2 <= np.median(biases) <= 0.5


@pytest.mark.slow
def test_labels_should_match_the_injected_faults(paper_like: SimulationResult, tmp_path: Path) -> None:
    faults = [f for f in paper_like.faults if isinstance(f, ReplyTimingFault)]
    for t, labelled in zip(paper_like.round_times.tolist(), paper_like.faulty, strict=True):
        assert labelled == {f.node for f in faults if f.start_s <= t < f.end_s}
    files = write_run(paper_like, tmp_path)
    labels = read_labels(files.labels)
    rows = paper_like.label_rows()
    assert len(labels.times) == len(rows)
    assert all(a != b for (_, a), (_, b) in itertools.pairwise(rows))
    for t, labelled in zip(paper_like.round_times.tolist(), paper_like.faulty, strict=True):
        assert labels.faulty_at(t) == labelled


@pytest.mark.slow
def test_observability_should_be_recorded_for_fault_rounds_only(
    paper_like: SimulationResult, tmp_path: Path
) -> None:
    fault_times = {t for t, s in zip(paper_like.round_times.tolist(), paper_like.faulty, strict=True) if s}
    obs_times = [t for t, _ in paper_like.observability]
    assert set(obs_times) == fault_times
    files = write_run(paper_like, tmp_path)
    read, skipped = read_observability(files.observability)
    assert skipped == 0
    assert sorted(read) == sorted(obs_times)
    for t, v in paper_like.observability:
        assert read[t] == pytest.approx(v, rel=1e-5)


def _central_node(seed: int) -> tuple[str, str]:
    """The moving node nearest to and farthest from the centroid at t = 1 s in the default 8-node world."""
    world = build(Scenario("probe", "p", duration_s=3.0), seed).world
    ids = world.moving_ids
    pos = world.position_array(1.0, ids)
    d = np.linalg.norm(pos - world.position_array(1.0).mean(axis=0), axis=1)
    return ids[int(np.argmin(d))], ids[int(np.argmax(d))]


def test_observability_should_be_high_for_a_large_bias_on_a_central_node() -> None:
    central, _ = _central_node(SEED)

    def run(bias: float) -> SimulationResult:
        fault = ReplyTimingFault(central, bias, start_s=1.0, end_s=1.5)
        return simulate(Scenario("probe", "p", duration_s=3.0, faults=(fault,)), SEED)

    large, small = run(1.5), run(0.05)
    assert [t for t, _ in large.observability] == pytest.approx([1.0, 1.1, 1.2, 1.3, 1.4])
    assert min(v for _, v in large.observability) > 20.0
    assert max(v for _, v in small.observability) < min(v for _, v in large.observability) / 5


# -- files ---------------------------------------------------------------------------------------------------


def test_run_files_should_read_back_with_the_protocol_readers(tmp_path: Path) -> None:
    result = simulate(_short("paper-like", 10.0), SEED)
    files = write_run(result, tmp_path / "run")
    log = read_range_log(files.ranges)
    assert len(log) == len(result.measurements) and not log.bad
    assert log.measurements[0].t == result.measurements[0].t
    assert log.measurements[-1].range_m == pytest.approx(result.measurements[-1].range_m, abs=1e-6)
    truth = read_truth(files.truth)
    assert truth.ids == result.ids
    for r in (0, 37, len(result.round_times) - 1):
        at = truth.at(float(result.round_times[r]))
        for k, node in enumerate(result.ids):
            np.testing.assert_allclose(at[node], result.positions[r, k], atol=1e-6)
    meta = json.loads(files.meta.read_text())
    assert meta["scenario"] == "paper-like" and meta["seed"] == SEED and meta["sigma"] == 0.07
    assert meta["n_nodes"] == 8 and meta["duration_s"] == 10.0
    assert len(meta["faults"]) == len(result.faults)
    assert files.links.read_text().splitlines()[0] == "t,a,b,kind,bias_m"
    assert files.labels.read_text().splitlines()[0] == "t,faulty_nodes"
    assert files.ranges.read_text().splitlines()[0] == "t,src,dst,range_m"


def test_run_should_reproduce_files_from_the_seed(tmp_path: Path) -> None:
    scenario = _short("dirty", 8.0)
    names = ("ranges.csv", "truth.csv", "labels.csv", "observability.csv", "links.csv", "meta.json")
    write_run(simulate(scenario, 11), tmp_path / "a")
    write_run(simulate(scenario, 11), tmp_path / "b")
    write_run(simulate(scenario, 12), tmp_path / "c")
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    for name in ("ranges.csv", "truth.csv", "links.csv"):
        assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes(), name


@pytest.mark.slow
def test_dirty_scenario_should_count_bad_rows_by_reason_and_keep_every_good_row(tmp_path: Path) -> None:
    result = simulate(_short("dirty", 20.0), SEED)
    files = write_run(result, tmp_path)
    assert set(files.dirty) == set(DirtyRow)
    assert sum(files.dirty.values()) == round(0.02 * len(result.measurements))
    expected: Counter[BadRow] = Counter(files.dirty_by_reason())
    good = 0
    for m in result.measurements:
        if not np.isfinite(m.range_m):
            expected[BadRow.NON_FINITE] += 1
        elif m.range_m < 0:
            expected[BadRow.NEGATIVE_RANGE] += 1
        elif m.range_m > MAX_RANGE_M:
            expected[BadRow.ABSURD_RANGE] += 1
        else:
            good += 1
    garbage = len(result.measurements) - good
    assert garbage > 20
    log = read_range_log(files.ranges)
    assert dict(log.bad) == dict(expected)
    assert len(log) == good
    kept = sorted((m.t, m.src, m.dst) for m in log.measurements)
    want = sorted((m.t, m.src, m.dst) for m in result.measurements if 0 <= m.range_m <= MAX_RANGE_M)
    assert kept == want
    garbage_node = next(f for f in result.faults if isinstance(f, GarbageOutput))
    assert read_labels(files.labels).faulty_at(12.0) >= {garbage_node.node}


def test_single_link_scenario_should_record_the_bad_link_but_label_no_node(tmp_path: Path) -> None:
    result = simulate(_short("single-link", 20.0), SEED)
    link_faults = [f for f in result.faults if isinstance(f, LinkFault)]
    assert link_faults and all(0.3 <= f.bias_m <= 1.0 for f in link_faults)
    assert not any(result.faulty)
    files = write_run(result, tmp_path)
    labels = read_labels(files.labels)
    assert labels.ids == ()
    truth = read_links(files.links)
    f = link_faults[0]
    mid = round((f.start_s + f.end_s) / 2, 1)
    assert truth.at(mid) == {tuple(sorted((f.a, f.b), key=int))}
    assert truth.at(f.start_s - 0.5, kinds=(LinkKind.FAULT,)) == frozenset()
    assert len(result.observability) > 0
    assert all(f.start_s - 0.1 < t < f.end_s for f in link_faults[:1] for t, _ in result.observability[:5])
    errors, expected, _ = _range_errors(result)
    on_link = expected > 0
    assert on_link.sum() > 50
    assert abs((errors - expected)[on_link].mean()) < 0.02
    assert errors[on_link].mean() > 0.25


@pytest.mark.slow
def test_dropouts_scenario_should_lose_a_fifth_and_silence_node_8(tmp_path: Path) -> None:
    result = simulate(_short("dropouts", 25.0), SEED)
    n_pairs = 28
    silent_rounds = 50  # node 8 is silent from 20 s to the end at 25 s
    full = result.round_times.size * n_pairs - silent_rounds * 7
    assert len(result.measurements) / full == pytest.approx(0.8, abs=0.02)
    during = [m for m in result.measurements if 20.0 <= m.t < 25.0]
    assert during and all("8" not in (m.src, m.dst) for m in during)
    assert any("8" in (m.src, m.dst) for m in result.measurements if m.t < 20.0)
    assert not any("8" in s for s in result.faulty)


@pytest.mark.slow
def test_run_scenario_should_write_a_directory_and_report_progress(tmp_path: Path) -> None:
    calls: list[tuple[int, int]] = []
    out = run_scenario(
        "swarm-16", 1, tmp_path / "s16", progress=lambda done, total: calls.append((done, total))
    )
    assert out == tmp_path / "s16"
    assert calls[-1] == (200, 200) and len(calls) == 200
    assert len(read_range_log(out / "ranges.csv")) == 200 * 120
    with pytest.raises(UnknownScenarioError):
        run_scenario("nope", 1, tmp_path / "x")


def test_custom_scenario_should_run_with_fixed_faults() -> None:
    fault = ReplyTimingFault("3", 1.0, start_s=1.0, end_s=2.0)
    scenario = Scenario(
        "mine", "custom", n_nodes=5, duration_s=3.0, radio=RadioConfig(range_noise_m=0.12), faults=(fault,)
    )
    result = simulate(scenario, 0)
    assert result.label_rows() == [(0.0, frozenset()), (1.0, frozenset({"3"})), (2.0, frozenset())]
    assert result.sigma == 0.12
    assert result.scenario.fault_plan is None and result.faults == (fault,)
    assert FaultKind.NODE.value == "node"


def test_a_raised_antenna_should_lengthen_its_links_by_what_the_height_adds_and_leave_the_others():
    base = Scenario(name="heights", description="one tripod", duration_s=2.0)
    level, raised = simulate(base, SEED), simulate(replace(base, antenna_heights=(("1", 1.5),)), SEED)
    assert len(level.measurements) == len(raised.measurements)
    rounds = np.floor(np.array([m.t for m in level.measurements]) * base.round_rate_hz + 1e-9).astype(int)
    index = {node: k for k, node in enumerate(level.ids)}
    for a, b, r in zip(level.measurements, raised.measurements, rounds.tolist(), strict=True):
        assert (a.t, a.src, a.dst) == (b.t, b.src, b.dst)
        if "1" in (a.src, a.dst):
            d = float(np.linalg.norm(level.positions[r, index[a.src]] - level.positions[r, index[a.dst]]))
            assert b.range_m - a.range_m == pytest.approx(np.hypot(d, 1.5) - d, abs=0.01)
        else:
            assert b.range_m == pytest.approx(a.range_m, abs=0.01)
    # the world and its ground truth stay in the plane
    assert np.array_equal(raised.positions, level.positions) and raised.positions.shape[-1] == 2


@pytest.mark.parametrize(
    "heights", [(("9", 1.0),), (("1", float("nan")),), (("1", 1.0), ("1", 2.0)), (("1",),)]
)
def test_antenna_heights_should_name_nodes_of_the_run_once_with_finite_metres(heights):
    with pytest.raises(ScenarioError, match="antenna"):
        Scenario(name="heights", description="bad", antenna_heights=heights)
