"""The uwb-swarm command line on real files: replay, simulate, score, and clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.cli import bundled_path, main
from protocol.logs import read_frames, read_truth


@pytest.mark.slow
def test_replay_of_the_bundled_real_log_should_place_every_node_in_every_frame(tmp_path, capsys):
    out = tmp_path / "frames.jsonl"
    assert main(["replay", "--out", str(out), "--range-offset", "auto", "--quiet"]) == 0
    frames = read_frames(out)
    assert len(frames) > 300
    assert all(len(frame.positions) == 8 for frame in frames)
    offsets = [frame.offset for frame in frames]
    assert 0.2 < float(np.median(offsets)) < 0.5  # uncalibrated antenna delay reads long on every pair
    printed = capsys.readouterr().out
    assert "8 nodes" in printed and "bad rows: none" in printed


@pytest.mark.slow
def test_replay_of_the_real_log_should_beat_fifteen_centimetres_median_error(tmp_path):
    from sim_harness.score import score_frames

    out = tmp_path / "frames.jsonl"
    assert main(["replay", "--out", str(out), "--range-offset", "auto", "--quiet"]) == 0
    truth = read_truth(bundled_path("tiers-uwb-relloc-case4", "truth.csv"))

    class NoFaults:
        def faulty_at(self, t):
            return frozenset()

    score = score_frames(read_frames(out), truth, NoFaults(), sigma=0.07)
    assert score.position.nominal.median_m < 0.15


def test_replay_should_fail_clearly_when_nothing_valid_was_read(tmp_path, capsys):
    bad = tmp_path / "ranges.csv"
    bad.write_text("t,src,dst,range_m\n1.0,a,a,3.0\nx,a,b,2.0\n1.2,a,b,nan\n")
    assert main(["replay", str(bad), "--out", str(tmp_path / "f.jsonl"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "ranges.csv" in err and "no valid" in err


def test_replay_should_skip_and_count_bad_rows(tmp_path, capsys):
    rows = ["t,src,dst,range_m"]
    rng = np.random.default_rng(3)
    points = {"a": (0, 0), "b": (4, 0), "c": (4, 3), "d": (0, 3), "e": (2, 1.5)}
    for k in range(40):
        for i, p in enumerate(points):
            for q in list(points)[i + 1 :]:
                d = float(np.hypot(*np.subtract(points[p], points[q])))
                rows.append(f"{k * 0.1:.2f},{p},{q},{d + rng.normal(0, 0.02):.4f}")
    rows += ["1.0,a,a,3.0", "1.1,a,b,-2", "oops", "1.3,a,b,inf"]
    log = tmp_path / "ranges.csv"
    log.write_text("\n".join(rows) + "\n")
    out = tmp_path / "f.jsonl"
    assert main(["replay", str(log), "--out", str(out), "--sigma", "0.02", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "self range" in printed and "negative range" in printed
    assert len(read_frames(out)) >= 30


@pytest.mark.slow
def test_simulate_then_score_should_report_the_paper_classes(tmp_path, capsys):
    run = tmp_path / "run"
    assert (
        main(["simulate", "--scenario", "paper-like", "--seed", "3", "--duration", "12", "--out", str(run)])
        == 0
    )
    frames = run / "frames.jsonl"
    assert main(["replay", str(run / "ranges.csv"), "--out", str(frames), "--sigma", "0.07", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["score", str(run), str(frames), "--json"]) == 0
    score = json.loads(capsys.readouterr().out)
    assert score["frames"] >= 110
    assert score["nominal"]["false_alarm_pct"] <= 10.0
    assert score["position"]["nominal"]["median_m"] < 0.15


def test_unknown_scenario_should_name_the_valid_ones(tmp_path, capsys):
    assert main(["simulate", "--scenario", "nope", "--out", str(tmp_path)]) == 2
    assert "paper-like" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["replay", "simulate", "score", "bench", "report", "experiment"])
def test_every_subcommand_should_explain_itself(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert len(capsys.readouterr().out) > 200


@pytest.mark.slow
def test_replay_with_accumulated_evidence_should_catch_a_paper_like_fault(tmp_path, capsys):
    run = tmp_path / "run"
    simulate = ["simulate", "--scenario", "paper-like", "--seed", "1", "--duration", "20"]
    assert main([*simulate, "--out", str(run)]) == 0
    frames = run / "frames.jsonl"
    args = ["replay", str(run / "ranges.csv"), "--out", str(frames), "--sigma", "0.07", "--quiet"]
    assert main([*args, "--evidence", "on"]) == 0
    capsys.readouterr()
    assert main(["score", str(run), str(frames), "--json"]) == 0
    score = json.loads(capsys.readouterr().out)
    assert score["fault_frames"] > 20
    assert score["fault"]["right_pct"] >= 80.0
    assert score["nominal"]["false_alarm_pct"] <= 5.0


def test_bench_codec_should_print_a_row_per_message_with_its_encoded_size(capsys):
    from protocol.codec import encode
    from sim_harness.bench_codec import agent_state, ballot, range_report

    assert main(["bench", "codec", "--frames", "1", "--sizes", "3"]) == 0
    plain, signed = capsys.readouterr().out.split("\n\n")
    rows = {line[:22].strip(): line[22:].split() for line in plain.splitlines()[2:]}
    signed_rows = {line[:22].strip(): line[22:].split() for line in signed.splitlines()[2:]}
    assert set(signed_rows) == {"RangeReport 2 meas", "Ballot 2 suspects"}
    for label, values in signed_rows.items():
        assert all(float(v) > 0 for v in values), label
        assert int(values[0]) > int(rows[label][0])  # the envelope adds its bytes
    messages = {
        "RangeReport 2 meas": range_report(3),
        "Ballot 2 suspects": ballot(),
        "AgentState 8 nodes": agent_state(),
    }
    assert set(rows) == set(messages)
    for label, msg in messages.items():
        assert int(rows[label][0]) == len(encode(msg))
        assert all(float(v) > 0 for v in rows[label][1:])
    assert main(["bench", "codec", "--sizes", "0"]) == 2
    assert "--sizes" in capsys.readouterr().err


def test_bench_swarm_table_should_cover_every_configuration_and_show_both_latencies():
    from sim_harness.bench_swarm import SwarmBenchRow, configurations, format_rows, signed_configurations

    runs = configurations((8, 32))
    assert (8, "shared", 1, 10.0, True, False, 0) in runs and (8, "own", 1, 10.0, False, False, 0) in runs
    assert (8, "shared", 1, 10.0, True, True, 0) in runs and not any(r[0] == 32 and r[5] for r in runs)
    assert (32, "shared", 2, 5.0, True, False, 0) in runs and (32, "shared", 1, 5.0, True, False, 1) in runs
    assert (32, "shared", 1, 10.0, True, False, 1) in runs and not any(r[0] == 8 and r[6] for r in runs)
    assert not any(n == 8 and rate == 5.0 for n, _, _, rate, *_ in runs)
    assert len(runs) == len(set(runs)) == 2 * 3 + 1 + 2 + 1 + 1
    assert signed_configurations((8, 16, 32)) == [(n, "shared", 1, 10.0, True, False, 0) for n in (8, 16)]
    row = SwarmBenchRow(
        n=8, mode="shared", processes=1, rate_hz=10.0, evidence=True, session="proc", duration_s=30.0,
        frame_median_ms=1.5, frame_p99_ms=20.0, missed_pct=0.5, frame_hz=9.9, stale_pct=0.0, cpu_cores=0.4,
        cpu_pct=20.0, onsets=3, agreed=2, latency_frames=4.0, latency_s=0.41, detectable=1,
        detectable_agreed=1, detectable_latency_frames=2.0, tx_msgs=11.0, tx_bytes=900.0, rx_msgs=77.0,
    )  # fmt: skip
    head, line = format_rows([row]).splitlines()
    assert "det agreed" in head and "det frames" in head
    assert line.split() == [
        "8", "shared", "on", "1", "proc", "0", "off", "10", "1.50", "20.0", "0.5", "9.90", "0.0", "0.40",
        "20", "2/3", "4", "0.41", "1/1", "2", "11.0", "900", "77.0",
    ]  # fmt: skip


def _sparse_log(path, every_s: float) -> None:
    """Five static nodes, each pair ranged once every ``every_s`` seconds, the pairs in turn."""
    points = {"a": (0, 0), "b": (4, 0), "c": (4, 3), "d": (0, 3), "e": (2, 1.5)}
    pairs = [(p, q) for i, p in enumerate(points) for q in list(points)[i + 1 :]]
    rows = ["t,src,dst,range_m"]
    for k in range(60):
        for j, (p, q) in enumerate(pairs):
            d = float(np.hypot(*np.subtract(points[p], points[q])))
            rows.append(f"{(k + j / len(pairs)) * every_s:.3f},{p},{q},{d:.4f}")
    path.write_text("\n".join(rows) + "\n")


def test_replay_should_say_when_the_log_ranges_its_pairs_too_rarely_for_its_max_age(tmp_path, capsys):
    log = tmp_path / "ranges.csv"
    _sparse_log(log, 2.0)  # each pair every 2 s; ranges are used for 0.5 s by default
    assert main(["replay", str(log), "--out", str(tmp_path / "f.jsonl"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    unplaced = int(printed.split("unplaced node-frames: ")[1].split(" (")[1].split(" %")[0])
    assert unplaced > 20
    assert "ranges a pair every 2 s (median): --max-age 4 keeps" in printed
    assert main(["replay", str(log), "--out", str(tmp_path / "g.jsonl"), "--quiet", "--max-age", "4"]) == 0
    printed = capsys.readouterr().out
    assert "ranges a pair every" not in printed  # (most pairs now in every frame: nothing to say)


def test_the_median_pair_interval_should_count_both_directions_of_a_pair():
    from agent.replay import median_pair_interval
    from protocol.types import RangeMeasurement

    rows = [RangeMeasurement(t, "1", "2", 3.0) for t in (0.0, 2.0, 4.0)]
    rows += [RangeMeasurement(1.0, "2", "1", 3.0), RangeMeasurement(0.5, "1", "3", 2.0)]
    assert median_pair_interval(rows) == 1.0  # 1-2 at 0, 1, 2, 4 s; 1-3 once
    assert median_pair_interval(rows[-1:]) is None
