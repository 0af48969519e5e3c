"""The plain simulator: its own assumptions (asynchronous pairs, heavy-tailed noise, random walks, range
limit, NLOS episodes and blocked robots), its faults, and the run directory it writes."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from agent.cli import default_frame_config
from agent.replay import replay
from firmware.faults import ReplyTimingFault
from protocol import logs
from sim_harness.plain_sim import (
    Noise,
    PlainConfig,
    PlainConfigError,
    PlainNlos,
    PlainResult,
    Ranging,
    simulate,
    write_run,
)
from sim_harness.scenarios import FaultPlan
from sim_harness.score import score_run
from sim_harness.simulate import LinkKind, read_links


def _true_distances(result: PlainResult) -> np.ndarray:
    """True distance of every measurement at its time, interpolating the truth linearly."""
    t = np.array([m.t for m in result.measurements])
    tracks = np.stack(
        [
            [np.interp(t, result.truth_times, result.positions[:, k, c]) for c in (0, 1)]
            for k in range(len(result.ids))
        ]
    )  # (N, 2, M)
    index = {node: k for k, node in enumerate(result.ids)}
    a = np.array([index[m.src] for m in result.measurements])
    b = np.array([index[m.dst] for m in result.measurements])
    rows = np.arange(t.size)
    return np.hypot(*(tracks[a, :, rows] - tracks[b, :, rows]).T)


def _errors(result: PlainResult) -> np.ndarray:
    return np.array([m.range_m for m in result.measurements]) - _true_distances(result)


def _touches(result: PlainResult, node: str) -> np.ndarray:
    return np.array([node in (m.src, m.dst) for m in result.measurements])


def test_same_seed_should_give_the_same_run_and_another_seed_another() -> None:
    config = PlainConfig(duration_s=5.0, nlos=PlainNlos.EPISODES, fault_plan=FaultPlan())
    a, b, c = simulate(config, 3), simulate(config, 3), simulate(config, 4)
    assert a.measurements == b.measurements
    assert a.labels == b.labels and a.links == b.links and a.observability == b.observability
    assert np.array_equal(a.positions, b.positions)
    assert a.measurements != c.measurements


def test_asynchronous_pairs_should_range_at_their_own_rates_in_both_directions() -> None:
    result = simulate(PlainConfig(duration_s=20.0), 1)
    per_pair: dict[tuple[str, str], list[float]] = {}
    directions: dict[tuple[str, str], set[str]] = {}
    for m in result.measurements:
        per_pair.setdefault(m.pair, []).append(m.t)
        directions.setdefault(m.pair, set()).add(m.src)
    assert len(per_pair) == 28
    rates = np.array([len(ts) / 20.0 for ts in per_pair.values()])
    assert rates.min() >= 4.9 and rates.max() <= 15.1
    assert rates.std() > 1.0  # pairs differ in rate
    steps = np.concatenate([np.diff(ts) for ts in per_pair.values()])
    assert np.ptp(steps) > 0.05  # no common period
    assert all(len(d) == 2 for d in directions.values())  # src drawn at random per measurement


def test_rounds_should_measure_every_pair_once_per_round_in_a_new_order() -> None:
    result = simulate(PlainConfig(duration_s=2.0, ranging=Ranging.ROUNDS, n_nodes=6), 2)
    assert len(result.measurements) == 20 * 15
    orders = []
    for k in range(20):
        in_round = [m for m in result.measurements if k * 0.1 <= m.t < (k + 1) * 0.1 - 1e-12]
        assert sorted(m.pair for m in in_round) == sorted({m.pair for m in in_round})
        assert len(in_round) == 15
        orders.append(tuple(m.pair for m in in_round))
    assert len(set(orders)) > 1


@pytest.mark.parametrize("noise", list(Noise))
def test_noise_should_have_the_configured_deviation_and_student_t_heavier_tails(noise: Noise) -> None:
    result = simulate(PlainConfig(duration_s=40.0, noise=noise, sigma_m=0.05), 5)
    err = _errors(result)
    assert abs(err.mean()) < 0.004
    assert err.std() == pytest.approx(0.05, rel=0.06)
    kurtosis = float(np.mean((err - err.mean()) ** 4) / err.var() ** 2)
    if noise is Noise.GAUSSIAN:
        assert kurtosis == pytest.approx(3.0, abs=0.3)
    else:
        assert kurtosis > 4.0


@pytest.mark.parametrize("tau", [None, 2.0])
def test_links_should_have_errors_of_their_own_constant_or_correlated_in_time(tau) -> None:
    config = PlainConfig(duration_s=60.0, sigma_m=0.02, link_error_m=0.1, link_error_tau_s=tau)
    result = simulate(config, 7)
    err = _errors(result)
    pairs = [m.pair for m in result.measurements]
    by_pair: dict[tuple[str, str], list[float]] = {}
    for pair, e in zip(pairs, err.tolist(), strict=True):
        by_pair.setdefault(pair, []).append(e)
    means = np.array([np.mean(v) for v in by_pair.values()])
    spread = np.median([np.std(v) for v in by_pair.values()])
    assert result.sigma == pytest.approx(np.hypot(0.02, 0.1))
    assert err.std() == pytest.approx(result.sigma, rel=0.2)
    if tau is None:
        # each link reads off by an amount of its own: 0.1 m from link to link, constant along a link
        assert means.std() == pytest.approx(0.1, rel=0.35)
        assert spread == pytest.approx(0.02, rel=0.15)
    else:
        # a Gauss-Markov error of 2 s wanders along each link over a minute, and averages out
        assert spread > 0.07
        assert means.std() < 0.05
    with pytest.raises(PlainConfigError, match="link_error_tau_s"):
        PlainConfig(link_error_m=0.1, link_error_tau_s=0.0)
    with pytest.raises(PlainConfigError, match="link_error_m"):
        PlainConfig(link_error_m=-0.1)


def test_motion_should_stay_in_the_arena_under_the_speed_cap_with_static_robots_still() -> None:
    config = PlainConfig(duration_s=30.0, max_speed=0.4, acceleration_sd_m_s2=2.0)
    result = simulate(config, 7)
    p = result.positions
    assert p[..., 0].min() >= config.margin_m - 1e-9 and p[..., 0].max() <= 8.0 - config.margin_m + 1e-9
    assert p[..., 1].min() >= config.margin_m - 1e-9 and p[..., 1].max() <= 9.0 - config.margin_m + 1e-9
    speed = np.linalg.norm(np.diff(p, axis=0), axis=2) * config.truth_rate_hz
    assert speed.max() <= 0.4 + 1e-9
    assert speed[:, 2:].mean() > 0.1  # the others do move
    assert np.all(speed[:, :2] == 0.0)  # robots 1 and 2 are static


def test_pairs_beyond_the_maximum_range_should_measure_nothing() -> None:
    result = simulate(PlainConfig(duration_s=20.0, max_range_m=5.0, sigma_m=0.01), 4)
    d = _true_distances(result)
    assert d.max() <= 5.0 + 0.05
    full = simulate(PlainConfig(duration_s=20.0, sigma_m=0.01), 4)
    assert _true_distances(full).max() > 6.0  # the limit did remove pairs


@pytest.mark.slow
def test_a_fault_should_bias_every_range_of_its_node_and_label_its_window() -> None:
    fault = ReplyTimingFault("4", 0.5, start_s=5.0, end_s=12.0)
    result = simulate(PlainConfig(duration_s=15.0, faults=(fault,), range_offset_m=0.1), 2)
    err = _errors(result)
    t = np.array([m.t for m in result.measurements])
    inside = (t >= 5.0) & (t < 12.0)
    on_4 = _touches(result, "4")
    assert err[inside & on_4].mean() == pytest.approx(0.6, abs=0.02)
    assert err[~inside & on_4].mean() == pytest.approx(0.1, abs=0.02)
    assert err[~on_4].mean() == pytest.approx(0.1, abs=0.01)
    assert result.label_rows() == [(0.0, frozenset()), (5.0, frozenset({"4"})), (12.0, frozenset())]
    obs_t = np.array([t for t, _ in result.observability])
    assert obs_t.min() >= 5.0 and obs_t.max() < 12.0 and len(obs_t) == 70


def test_nlos_episodes_should_touch_only_the_nlos_node() -> None:
    config = PlainConfig(duration_s=30.0, nlos=PlainNlos.EPISODES, nlos_nodes=("5",), sigma_m=0.01)
    result = simulate(config, 8)
    assert result.links and all(r.kind is LinkKind.NLOS and "5" in (r.a, r.b) for r in result.links)
    err = _errors(result)
    on_5 = _touches(result, "5")
    assert abs(err[~on_5].mean()) < 0.002
    share = np.count_nonzero(err[on_5] > 0.05) / on_5.sum()
    assert 0.15 < share < 0.45  # NLOS about 3 s in every 9.5


def _episode_biases(result: PlainResult) -> np.ndarray:
    return np.array(sorted({(r.a, r.b, r.bias_m) for r in result.links}))[:, 2].astype(float)


def test_nlos_biases_should_be_exponential_or_narrow_gamma_as_configured() -> None:
    from firmware.radio import NlosBias

    config = PlainConfig(duration_s=150.0, n_nodes=6, nlos=PlainNlos.EPISODES, nlos_nodes=None)
    exp = _episode_biases(simulate(config, 2))
    assert exp.size > 200
    assert exp.mean() == pytest.approx(0.35, abs=0.05)
    assert exp.std() / exp.mean() == pytest.approx(1.0, abs=0.15)  # exponential: sd = mean
    gamma = _episode_biases(simulate(replace(config, nlos_bias=NlosBias.GAMMA, nlos_bias_mean_m=0.33), 2))
    assert gamma.mean() == pytest.approx(0.33, abs=0.02)
    assert gamma.std() == pytest.approx(0.07, abs=0.02)


def test_a_blocked_robot_should_have_most_of_its_links_in_nlos_at_once() -> None:
    config = PlainConfig(duration_s=60.0, nlos=PlainNlos.BLOCKED, nlos_nodes=("5",))
    result = simulate(config, 9)
    per_time: dict[float, set[tuple[str, str]]] = {}
    for r in result.links:
        assert "5" in (r.a, r.b)
        per_time.setdefault(r.t, set()).add((r.a, r.b))
    counts = np.array([len(v) for v in per_time.values()])
    assert counts.size > 50
    assert counts.min() >= round(0.6 * 7)


def test_nlos_on_faulty_should_put_the_faulty_nodes_links_in_nlos_too() -> None:
    fault = ReplyTimingFault("3", 1.0, start_s=1.0, end_s=2.0)
    config = PlainConfig(duration_s=40.0, nlos=PlainNlos.EPISODES, faults=(fault,), nlos_on_faulty=True)
    links = simulate(config, 1).links
    assert any("5" not in (r.a, r.b) and "3" in (r.a, r.b) for r in links)
    assert all("5" in (r.a, r.b) or "3" in (r.a, r.b) for r in links)
    without = simulate(replace(config, nlos_on_faulty=False), 1).links
    assert without and all("5" in (r.a, r.b) for r in without)


@pytest.mark.slow
def test_write_run_should_give_a_run_directory_that_replay_and_score_read(tmp_path) -> None:
    plan = FaultPlan(bias_m=(1.0, 1.0), nominal_s=(1.0, 2.0), fault_s=(2.0, 3.0))
    config = PlainConfig(n_nodes=6, duration_s=6.0, nlos=PlainNlos.EPISODES, fault_plan=plan)
    result = simulate(config, 11)
    files = write_run(result, tmp_path / "run")
    meta = json.loads(files.meta.read_text(encoding="utf-8"))
    assert meta["simulator"] == "plain" and meta["sigma"] == 0.07 and meta["ids"] == list(config.ids)
    assert meta["faults"] and meta["config"]["nlos"] == "episodes"
    log = logs.read_range_log(files.ranges)
    assert len(log) == len(result.measurements) and not log.bad
    assert list(logs.read_labels(files.labels).rows()) == result.label_rows()
    links = read_links(files.links)
    assert links.round_period_s == pytest.approx(0.1)
    frames = list(replay(log, default_frame_config()))
    logs.write_frames(tmp_path / "frames.jsonl", frames)
    score = score_run(files.directory, tmp_path / "frames.jsonl")
    assert score.frames + score.left_out_frames == len(frames) > 50
    assert score.fault_frames > 0 and score.nominal_frames > 0
    assert score.observability is not None and score.observability.frames > 0


def test_invalid_configurations_should_be_refused_naming_the_field() -> None:
    with pytest.raises(PlainConfigError, match="n_nodes"):
        PlainConfig(n_nodes=2)
    with pytest.raises(PlainConfigError, match="t_dof"):
        PlainConfig(t_dof=2.0)
    with pytest.raises(PlainConfigError, match="nlos_nodes"):
        PlainConfig(nlos_nodes=("9",))
    with pytest.raises(PlainConfigError, match="pair_rate_hz"):
        PlainConfig(pair_rate_hz=(0.0, 5.0))
