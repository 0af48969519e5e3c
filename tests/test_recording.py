"""Recording to MCAP: ``sim --record`` then ``replay FILE.mcap`` gives back the run's ranges; the poses,
verdicts and ballots decode to what the agents computed; a recording agent also records what its peers
send over real Zenoh sessions."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from agent.cli import main
from agent.core import AgentConfig
from agent.estimation import EstimatorConfig
from agent.node import Agent
from agent.recording import BALLOT_TYPE, AgentRecording, McapRecorder, read_messages
from agent.sources import MonotonicClock, ReplaySource
from agent.tracker import FrameConfig
from agent.zenoh_config import ZenohOptions, bound_locators
from protocol.logs import read_frames, read_range_log, read_ranges
from protocol.types import RangeMeasurement

pytestmark = pytest.mark.flaky(reruns=2, reruns_delay=1)  # real-time agents on a shared machine


@pytest.mark.slow
def test_sim_recording_replays_to_the_same_ranges_and_holds_the_agents_outputs(tmp_path, capsys):
    run, mcap = tmp_path / "run", tmp_path / "run.mcap"
    argv = ["sim", "--scenario", "paper-like", "--agents", "4", "--duration", "3", "--seed", "2"]
    assert main([*argv, "--out", str(run), "--record", str(mcap), "--swarm", "rec"]) == 0
    assert f"recorded {mcap}" in capsys.readouterr().out

    # the ranges in: replay reads them back from the MCAP file, equal to the run's ranges.csv
    frames_out = tmp_path / "replayed.jsonl"
    assert main(["replay", str(mcap), "--out", str(frames_out), "--sigma", "0.07", "--quiet"]) == 0
    assert "8 nodes" in capsys.readouterr().out and len(read_frames(frames_out)) >= 20
    csv_log = read_range_log(run / "ranges.csv")
    mcap_log = read_ranges(mcap)
    assert mcap_log.n_bad == 0 and len(mcap_log) == len(csv_log) > 500

    def key(m):
        return (round(m.t, 6), m.src, m.dst)

    recorded = {key(m): m.range_m for m in mcap_log.measurements}
    for m in csv_log.measurements:
        assert recorded[key(m)] == pytest.approx(m.range_m, abs=2e-6)  # a float32 on the wire

    # the outputs: the reference agent's poses and verdicts are its frames.jsonl
    frames = {round(f.t, 6): f for f in read_frames(run / "frames.jsonl")}
    poses, verdicts, ballots = {}, {}, {}
    for topic, _, msg in read_messages(mcap):
        if topic == "/uwb_swarm/n_1/poses":
            poses[round(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, 6)] = msg
        elif topic == "/uwb_swarm/n_1/verdict":
            verdicts[round(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9, 6)] = msg
        elif topic.endswith("/ballot"):
            assert msg.__msgtype__ == BALLOT_TYPE and topic == f"/uwb_swarm/n_{msg.voter}/ballot"
            ballots.setdefault(msg.voter, []).append(msg.epoch)
    assert set(ballots) == {"1", "2", "3", "4"}  # every agent's own ballot, every epoch
    assert all(epochs == sorted(set(epochs)) and len(epochs) >= 20 for epochs in ballots.values())
    common = sorted(set(frames) & set(poses))
    assert len(common) >= 20
    for t in common:
        frame, pose, verdict = frames[t], poses[t], verdicts[t]
        ids = [s.hardware_id for s in verdict.status][: len(pose.poses)]
        assert set(ids) == set(frame.positions)
        for node, p in zip(ids, pose.poses, strict=True):
            assert (p.position.x, p.position.y) == pytest.approx(
                frame.positions[node][:2], abs=6e-5
            )  # jsonl: 4 decimals
        excluded = {s.hardware_id for s in verdict.status if s.level == 2}
        assert excluded == set(frame.excluded)


@pytest.mark.slow
async def test_a_recording_agent_records_its_own_and_its_peers_messages(tmp_path, key_prefix):
    ids = ("a", "b", "c")  # the two agents measure all three pairs
    spots = {"a": (0.0, 0.0), "b": (4.0, 0.0), "c": (4.0, 3.0)}
    rows = [
        RangeMeasurement(k * 0.1, p, q, float(math.dist(spots[p], spots[q])))
        for k in range(60)
        for i, p in enumerate(ids)
        for q in ids[i + 1 :]
    ]
    clock = MonotonicClock()
    origin = clock.now() + 1.0
    config = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=0.05)))
    recorder = McapRecorder(tmp_path / "a.mcap")
    done: list[float] = []
    first = Agent(
        "a",
        "rec",
        source=ReplaySource("rows", "a", clock, origin=origin, rows=rows),
        zenoh_config=ZenohOptions(adminspace=True),
        config=config,
        keys_prefix=key_prefix,
        clock=clock,
        on_frame=lambda agent, frame: done.append(frame.t),
    )
    recording = AgentRecording(first, recorder)  # as `uwb-swarm agent --record` does
    async with first, recording:
        endpoint = next(
            x for x in await asyncio.to_thread(bound_locators, first.session) if x.startswith("tcp/")
        )
        peer = Agent(
            "b",
            "rec",
            source=ReplaySource("rows", "b", clock, origin=origin, rows=rows),
            zenoh_config=ZenohOptions(connect=(endpoint,)),
            config=config,
            keys_prefix=key_prefix,
            clock=clock,
        )
        async with peer:
            async with asyncio.timeout(10.0):
                while len(done) < 15:
                    await asyncio.sleep(0.05)
    counts = recorder.close()
    assert counts["frames"] == len(done) >= 15
    assert counts.get("dropped", 0) == 0 and counts.get("errors", 0) == 0 and counts.get("invalid", 0) == 0

    log = read_ranges(tmp_path / "a.mcap", keep_both_directions=True)
    by_src = {m.src for m in log.measurements}
    assert by_src >= {"a", "b"}  # its own ranges, and its peer's from the peer's range reports
    voters, poses = {}, []
    for topic, _, msg in read_messages(tmp_path / "a.mcap"):
        if topic.endswith("/ballot"):
            voters.setdefault(msg.voter, []).append(msg)
        elif topic == "/uwb_swarm/n_a/poses":
            poses.append(msg)
    assert len(poses) == len(done) and len(poses[-1].poses) == 3
    triangle = np.array([[p.position.x, p.position.y] for p in poses[-1].poses])
    assert np.linalg.norm(triangle[0] - triangle[2]) == pytest.approx(5.0, abs=0.01)  # a-c
    assert set(voters) == {"a", "b"} and all(v.suspects == [] for vs in voters.values() for v in vs)
