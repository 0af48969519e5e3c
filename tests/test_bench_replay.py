"""``bench replay``'s parts: the plain multilateration over a log places the nodes, the table reads right."""

from __future__ import annotations

import numpy as np
import pytest

from agent.cli import CliError
from protocol.logs import write_range_log
from protocol.types import RangeMeasurement
from sim_harness.bench_replay import (
    ReplayBenchRow,
    baseline_replay,
    format_rows,
    latest_range_frames,
    parse_sizes,
    read_plain_log,
)

TRUTH = np.array([[0.0, 0.0], [4.0, 0.5], [1.0, 3.5], [5.0, 4.0], [2.5, 6.0]])


def _aligned_error(est: np.ndarray, truth: np.ndarray) -> float:
    """Largest distance to the truth after the best rigid motion (reflection allowed)."""
    e, t = est - est.mean(0), truth - truth.mean(0)
    u, _, vt = np.linalg.svd(t.T @ e)
    return float(np.linalg.norm(e @ (u @ vt).T - t, axis=1).max())


def _log(path, sigma=0.02, rounds=10):
    rng = np.random.default_rng(3)
    rows = []
    for r in range(rounds):
        for a in range(len(TRUTH)):
            for b in range(a + 1, len(TRUTH)):
                d = float(np.linalg.norm(TRUTH[a] - TRUTH[b]) + rng.normal(0, sigma))
                rows.append(RangeMeasurement(50.0 + 0.1 * r + 0.001 * len(rows), str(a + 1), str(b + 1), d))
    write_range_log(path, rows)
    return path


def test_baseline_places_every_node_within_the_noise_of_the_truth(tmp_path):
    ids, frames = baseline_replay(_log(tmp_path / "ranges.csv"))
    assert ids == ["1", "2", "3", "4", "5"]
    assert len(frames) == 9  # one a period after the first row, as replay frames a log
    placed = [p for _, p in frames if p is not None]
    assert len(placed) >= 8
    assert max(_aligned_error(p, TRUTH) for p in placed) < 0.15


def test_frames_hold_each_pairs_latest_range_and_nan_until_it_ranged(tmp_path):
    rows = [(0.0, "1", "2", 1.0), (0.05, "2", "3", 2.0), (0.15, "1", "2", 1.5), (0.25, "1", "3", 2.5)]
    frames = list(latest_range_frames(rows))
    assert [round(t, 3) for t, _, _ in frames] == [0.1, 0.2]
    (_, ids, first), (_, _, second) = frames
    assert ids == ["1", "2", "3"]
    assert first[0, 1] == 1.0 and first[1, 2] == 2.0 and np.isnan(first[0, 2])
    assert second[0, 1] == second[1, 0] == 1.5


def test_plain_reader_skips_rows_that_do_not_parse(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("t,src,dst,range_m\n1.0,1,2,3.0\nx,1,2,3\n0.5,2,3,4.0\n")
    assert read_plain_log(path) == [(0.5, "2", "3", 4.0), (1.0, "1", "2", 3.0)]


def test_table_shows_medians_and_ratios_against_the_baseline():
    row = ReplayBenchRow(
        "paper-like N=16 seed 0", 16, 599, baseline_s=8.0, process_s=2.0, inprocess_s=1.0,
        baseline_cpu_s=7.5, process_cpu_s=3.0, inprocess_cpu_s=1.5,
    )  # fmt: skip
    table = format_rows([row])
    header, rule, line = table.splitlines()
    assert "baseline s" in header and "baseline CPU s" in header and set(rule) == {"-"}
    assert line.split() == [
        "paper-like", "N=16", "seed", "0", "599", "8.00", "2.00", "0.25", "1.00", "0.12",
        "7.50", "3.00", "0.40", "1.50", "0.20", "13.36", "3.34",
    ]  # fmt: skip


def test_sizes_refuse_what_is_not_a_swarm():
    assert parse_sizes("4,8,16,32,64", (16,)) == (16,)
    assert parse_sizes("8,16", (16,)) == (8, 16)
    for bad in ("2", "eight", ""):
        with pytest.raises(CliError):
            parse_sizes(bad, (16,))


def test_bench_refuses_options_of_another_bench(capsys):
    from agent.cli import main

    assert main(["bench", "replay", "--source", "sim"]) == 2
    assert "--source is an option of bench processes" in capsys.readouterr().err
    assert main(["bench", "replay", "--sizes", "2"]) == 2
