"""``uwb-swarm bench estimation``: the tracking frames it times and the stage profile it prints."""

import numpy as np

from agent.cli import default_frame_config, main
from sim_harness.bench import STAGES, _moving_frames, evidence_frame_times, stage_profile


def test_stage_profile_should_account_for_the_whole_frame_in_its_stages():
    ids = [str(k + 1) for k in range(6)]
    frames = list(_moving_frames(6, 30, seed=6))
    stages, total = stage_profile(frames, ids, default_frame_config())
    assert set(stages) == {*STAGES, "bookkeeping"}
    assert all(value >= 0.0 for value in stages.values())
    # Every frame fits, tests nodes and updates the evidence; together with bookkeeping they are the frame.
    assert stages["fit"] > 0.0 and stages["node tests"] > 0.0 and stages["evidence"] > 0.0
    assert np.isclose(sum(stages.values()), total, rtol=1e-6)


def test_evidence_frame_times_should_time_every_frame():
    ids = [str(k + 1) for k in range(5)]
    times = evidence_frame_times(list(_moving_frames(5, 12, seed=5)), ids, default_frame_config())
    assert times.shape == (12,) and (times > 0).all()


def test_bench_estimation_profile_should_print_a_row_per_size(capsys):
    assert main(["bench", "estimation", "--profile", "--sizes", "5", "--frames", "10"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["5"]]
    assert len(rows) == 1 and len(rows[0]) == 2 + len(STAGES) + 1
