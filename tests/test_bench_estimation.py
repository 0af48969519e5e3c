"""``uwb-swarm bench estimation``: the tracking frames it times and the stage profile it prints."""

import numpy as np
import pytest

from agent.cli import default_frame_config, main
from sim_harness.bench import (
    STAGES,
    WALL_STAGES,
    _moving_frames,
    evidence_frame_times,
    stage_profile,
    stage_wall_times,
)


def test_stage_profile_should_account_for_the_whole_frame_in_its_stages():
    ids = [str(k + 1) for k in range(6)]
    frames = list(_moving_frames(6, 30, seed=6))
    stages, total = stage_profile(frames, ids, default_frame_config())
    assert set(stages) == {*STAGES, "bookkeeping"}
    assert all(value >= 0.0 for value in stages.values())
    # Every frame fits, tests nodes and updates the evidence; together with bookkeeping they are the frame.
    assert stages["fit"] > 0.0 and stages["node tests"] > 0.0 and stages["evidence"] > 0.0
    assert np.isclose(sum(stages.values()), total, rtol=1e-6)


def test_stage_wall_times_should_time_each_stage_of_the_frames_after_the_warm_up():
    ids = [str(k + 1) for k in range(6)]
    frames = list(_moving_frames(6, 20, seed=6, fault=(0, 0)))
    medians, total = stage_wall_times(frames, ids, default_frame_config(), skip=8)
    assert set(medians) == set(WALL_STAGES)
    # every frame estimates, takes its evidence and updates the detector; none takes longer than a frame
    assert all(medians[name] > 0.0 for name in ("estimate", "frame evidence", "detector"))
    assert all(0.0 <= value <= total * 1.5 for value in medians.values())
    assert medians["estimate"] + medians["frame evidence"] + medians["detector"] <= 1.5 * total
    with pytest.raises(ValueError, match="leave none"):
        stage_wall_times(frames[:5], ids, default_frame_config(), skip=8)


def test_evidence_frame_times_should_time_every_frame():
    ids = [str(k + 1) for k in range(5)]
    times = evidence_frame_times(list(_moving_frames(5, 12, seed=5)), ids, default_frame_config())
    assert times.shape == (12,) and (times > 0).all()


def test_bench_estimation_profile_should_print_a_row_per_size(capsys):
    assert main(["bench", "estimation", "--profile", "--sizes", "5", "--frames", "10"]) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["5"]]
    # the profiled stages, then the wall-clock ones
    assert [len(row) for row in rows] == [2 + len(STAGES) + 1, 2 + len(WALL_STAGES)]
