"""``sim --source replay:FILE``: one agent per node of a recorded log over Zenoh on loopback, each publishing
only what its node initiated; a node fault in the log is agreed on by every agent, and the frames written in
log time score against the log's ground truth."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agent.cli import main
from protocol.logs import read_frames, read_range_log, write_labels, write_range_log, write_truth
from protocol.types import RangeMeasurement

pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)  # real-time agents on a shared machine

SPOTS = {"1": (0.0, 0.0), "2": (7.0, 0.5), "3": (7.5, 6.0), "4": (0.5, 6.5), "5": (3.5, 3.0), "6": (2.0, 4.5)}
T0 = 1_700_000_000.0  # a wall-clock log, as real recordings are
ONSET, BIAS = 4.0, 1.0  # node 5's ranges read 1 m long from 4 s into the log


def fault_log(directory, seconds: float = 8.0):
    rng = np.random.default_rng(7)
    ids = list(SPOTS)
    rows = []
    for k in range(round(seconds * 10)):
        t = T0 + k * 0.1
        for i, a in enumerate(ids):
            for j, b in enumerate(ids[i + 1 :]):
                r = math.dist(SPOTS[a], SPOTS[b]) + rng.normal(0.0, 0.03)
                if "5" in (a, b) and t - T0 >= ONSET:
                    r += BIAS
                rows.append(RangeMeasurement(t + 0.002 * (i + j), a, b, round(r, 4)))
    write_range_log(directory / "ranges.csv", rows)
    write_truth(
        directory / "truth.csv", [(T0 + s, n, x, y) for s in (0.0, seconds) for n, (x, y) in SPOTS.items()]
    )
    write_labels(
        directory / "labels.csv", [(T0 + k * 0.1, {"5"} if k * 0.1 >= ONSET else set()) for k in range(80)]
    )
    return rows


@pytest.mark.slow
def test_the_swarm_over_a_log_agrees_on_its_fault_and_scores_in_log_time(tmp_path, capsys):
    log_dir, out = tmp_path / "log", tmp_path / "out"
    log_dir.mkdir()
    rows = fault_log(log_dir)
    argv = ["sim", "--source", f"replay:{log_dir / 'ranges.csv'}", "--speed", "2", "--sigma", "0.03"]
    assert main([*argv, "--out", str(out), "--swarm", "logtest", "--all-frames"]) == 0
    printed = capsys.readouterr().out
    assert "6 agents over the log" in printed and "frames missed" in printed

    meta = json.loads((out / "meta.json").read_text())
    published = meta["published_rows"]
    assert published == {n: sum(1 for m in rows if m.src == n) for n in SPOTS}  # its own rows only
    assert published["6"] == 0 and sum(published.values()) == len(rows)  # 6 initiates nothing
    assert len(read_range_log(out / "ranges.csv")) == len(rows)

    frames = read_frames(out / "frames.jsonl")
    assert 30 <= len(frames) <= 45  # 8 s of log at speed 2: 4 s of 10 Hz frames
    times = [f.t for f in frames]
    assert T0 <= times[0] < T0 + 0.5 and T0 + 7.0 < times[-1] <= T0 + 7.95  # log time, up to the last row
    before = [f for f in frames if f.t < T0 + ONSET - 0.6]
    after = [f for f in frames if f.t > T0 + ONSET + 1.2]
    assert before and all(not f.excluded for f in before)
    assert after and all(f.excluded == ("5",) for f in after)
    for node in SPOTS:  # every agent reached the same verdict
        late = [f for f in read_frames(out / f"frames-{node}.jsonl") if f.t > T0 + ONSET + 1.2]
        assert late and all(f.excluded == ("5",) for f in late)
    assert "swarm excluded 5" in printed

    # scored against the log's truth and labels, as the single-process replay would be
    assert main(["score", str(out), str(out / "frames.jsonl"), "--json"]) == 0
    score = json.loads(capsys.readouterr().out)
    assert score["nominal"]["false_alarm_pct"] == 0.0
    assert score["position"]["nominal"]["median_m"] < 0.1


def test_a_log_swarm_refuses_options_of_the_simulated_world(tmp_path, capsys):
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    fault_log(log_dir, seconds=1.0)
    source = f"replay:{log_dir / 'ranges.csv'}"
    assert main(["sim", "--source", source, "--processes", "2", "--out", str(tmp_path / "o")]) == 2
    assert "--processes does not apply" in capsys.readouterr().err
    assert (
        main(["sim", "--source", "replay:" + str(tmp_path / "none.csv"), "--out", str(tmp_path / "o")]) == 2
    )
    assert "none.csv" in capsys.readouterr().err
