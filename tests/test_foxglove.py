"""The Foxglove view: the scene of a frame, and a real foxglove-sdk server read by a WebSocket client."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import struct
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from agent.cli import build_parser
from agent.config_file import apply_config
from agent.core import AgentConfig
from agent.estimation import EstimatorConfig
from agent.foxglove import (
    FRAME_ID,
    SCENE_TOPIC,
    VERDICT_TOPIC,
    FoxgloveAddress,
    FoxgloveError,
    FoxgloveSink,
    _scene_update,
    dashes,
    scene_view,
)
from agent.outputs import FrameOutput, NodeStatus
from agent.tracker import FrameConfig
from protocol.logs import FrameRecord
from sim_harness.scenarios import Scenario
from sim_harness.swarm import Swarm
from sim_harness.swarm_outputs import OutputSpec

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def frame_output(positions, *, excluded=(), links=(), suspects=()) -> FrameOutput:
    ids = tuple(positions)
    record = FrameRecord(
        t=3.5,
        positions=positions,
        excluded=tuple(excluded),
        scores={n: float(k) for k, n in enumerate(ids)},
        links=tuple(links),
    )
    return FrameOutput(
        agent="1",
        swarm="sim",
        t=3.5,
        epoch=35,
        ids=ids,
        record=record,
        estimator_excluded=tuple(excluded) + tuple(suspects),
        support={n: (3, 3) for n in excluded},
        compute_ms=1.0,
        voters=frozenset(ids),
    )


def test_an_address_should_parse_from_host_port_host_or_port():
    assert FoxgloveAddress.parse("0.0.0.0:9000") == FoxgloveAddress("0.0.0.0", 9000)
    assert FoxgloveAddress.parse("localhost") == FoxgloveAddress("localhost", 8765)
    assert FoxgloveAddress.parse(":0") == FoxgloveAddress("127.0.0.1", 0)
    assert FoxgloveAddress.parse("9001") == FoxgloveAddress("127.0.0.1", 9001)
    for bad in ("host:port", "h:70000", "a b:1"):
        with pytest.raises(FoxgloveError):
            FoxgloveAddress.parse(bad)
    parser = build_parser()
    assert parser.parse_args(["sim", "--foxglove"]).foxglove == FoxgloveAddress()
    assert parser.parse_args(["demo", "--foxglove", ":9100"]).foxglove.port == 9100
    assert parser.parse_args(["agent", "--id", "1", "--foxglove", "0.0.0.0:9"]).foxglove.host == "0.0.0.0"
    assert apply_config(parser.parse_args(["agent", "--id", "1"])).foxglove is None


def test_a_link_should_be_drawn_as_dashes_along_it():
    segments = dashes((0.0, 0.0), (1.0, 0.0), dash=0.15, gap=0.1)
    assert len(segments) == 4  # dashes at 0, 0.25, 0.5, 0.75
    assert segments[0] == ((0.0, 0.0), (0.15, 0.0)) and segments[-1][1] == (0.9, 0.0)
    assert all(math.isclose(e[0] - s[0], 0.15) for s, e in segments)
    assert dashes((1.0, 1.0), (1.0, 1.0)) == []


def test_the_scene_should_align_the_estimate_onto_the_truth_on_nodes_neither_excluded_nor_faulty():
    truth = {"1": (0.0, 0.0), "2": (4.0, 0.0), "3": (4.0, 3.0), "4": (0.0, 3.0), "5": (2.0, 1.0)}
    angle = 0.7
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]]) @ np.diag(
        [1, -1]
    )
    est = {n: tuple(rot @ np.array(p) + [10.0, -2.0]) for n, p in truth.items()}
    est["5"] = (est["5"][0] + 3.0, est["5"][1])  # the excluded node is placed far off; it must not pull
    frame = frame_output(est, excluded=("5",), links=(("2", "3"),), suspects=("4",))
    view = scene_view(frame, truth, faulty=frozenset({"5"}))
    for node in "1234":
        assert np.allclose(view.position(node), truth[node], atol=1e-9)
    assert not np.allclose(view.position("5"), truth["5"], atol=0.5)
    status = {v.node: v.status for v in view.nodes}
    assert status == {
        "1": NodeStatus.OK,
        "2": NodeStatus.OK,
        "3": NodeStatus.OK,
        "4": NodeStatus.SUSPECTED,
        "5": NodeStatus.EXCLUDED,
    }
    assert view.links == (("2", "3"),) and view.faulty == {"5"}
    # without truth the estimate is shown as it is
    assert scene_view(frame).position("2") == pytest.approx(est["2"])


def read_until(ws, want, timeout_s: float = 5.0):
    """Messages from the server until ``want(messages)``: JSON ops by op, binary messages as
    ``(subscription, payload)``."""
    got: list = []
    deadline = time.monotonic() + timeout_s
    while not want(got):
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"not received in time: {[g if isinstance(g, dict) else g[0] for g in got]}")
        msg = ws.recv(timeout=left)
        if isinstance(msg, bytes):
            assert msg[0] == 0x01  # message data
            sub, _ = struct.unpack_from("<IQ", msg, 1)
            got.append((sub, msg[13:]))
        else:
            got.append(json.loads(msg))
    return got


def channels_of(messages) -> dict[str, dict]:
    return {
        c["topic"]: c
        for m in messages
        if isinstance(m, dict) and m.get("op") == "advertise"
        for c in m["channels"]
    }


class FakeAgent:
    node = "1"


def test_a_websocket_client_should_see_the_channels_and_decode_the_frames_messages():
    sink = FoxgloveSink(FoxgloveAddress(port=0))
    sink.open(FakeAgent())
    try:
        assert sink.port and sink.url == f"ws://127.0.0.1:{sink.port}"
        with connect(sink.url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
            first = read_until(ws, lambda g: len(channels_of(g)) >= 2)
            assert first[0]["op"] == "serverInfo"
            chans = channels_of(first)
            assert chans[SCENE_TOPIC]["schemaName"] == "foxglove.SceneUpdate"
            assert chans[SCENE_TOPIC]["encoding"] == "protobuf"
            assert chans[VERDICT_TOPIC]["encoding"] == "json"
            frame = frame_output(
                {"1": (0.0, 0.0), "2": (3.0, 0.0), "3": (0.0, 4.0)}, excluded=("3",), links=(("1", "2"),)
            )
            sink.submit(frame)  # advertises the per-node score channels
            more = read_until(ws, lambda g: {f"/uwb/score/n_{n}" for n in "123"} <= set(channels_of(g)))
            chans |= channels_of(more)
            subs: dict[int, str] = {}
            data: list = []
            deadline = time.monotonic() + 10.0
            while (seen := {subs[m[0]] for m in data if isinstance(m, tuple)}) < set(chans):
                assert time.monotonic() < deadline, (sorted(seen), [m for m in data if isinstance(m, dict)])
                # (re)subscribe to what has not come yet: a subscription sent right after a channel's
                # advertisement can be refused as an unknown channel
                wanted = [t for t in sorted(chans) if t not in seen and t not in subs.values()]
                if any(isinstance(m, dict) and m.get("op") == "status" for m in data):
                    wanted = [t for t in sorted(chans) if t not in seen]
                    data = [m for m in data if not isinstance(m, dict)]
                new = {len(subs) + 1 + k: t for k, t in enumerate(wanted)}
                if new:
                    request = [{"id": i, "channelId": chans[t]["id"]} for i, t in new.items()]
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": request}))
                    subs |= new
                time.sleep(0.1)
                sink.submit(frame)
                with contextlib.suppress(TimeoutError):
                    data += read_until(ws, lambda g: len(g) >= len(chans), timeout_s=0.5)
        by_topic = {subs[sub]: payload for sub, payload in (m for m in data if isinstance(m, tuple))}
        score = json.loads(by_topic["/uwb/score/n_3"])
        assert score == {
            "t": 3.5, "status": "excluded", "excluded": 1, "votes": 3, "voters": 3, "score": 2.0,
            "x": 0.0, "y": 4.0,
        }  # fmt: skip
        assert json.loads(by_topic["/uwb/score/n_1"])["status"] == "ok"
        verdict = json.loads(by_topic[VERDICT_TOPIC])
        assert verdict["excluded"] == ["3"] and verdict["links"] == [["1", "2"]] and "faulty" not in verdict
        scene = by_topic[SCENE_TOPIC]
        assert scene == _scene_update(scene_view(frame), frame.wall_ns).encode()
        assert FRAME_ID.encode() in scene and b"nodes" in scene
    finally:
        sink.close()
    assert sink.offload.failed == 0


@pytest.mark.slow
@pytest.mark.flaky(reruns=2, reruns_delay=1)
async def test_a_simulated_swarm_should_show_the_reference_agents_view_with_the_true_positions(key_prefix):
    scenario = Scenario(name="foxglove", description="test", n_nodes=5, duration_s=2.0)
    config = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=scenario.sigma)))
    spec = OutputSpec(foxglove=FoxgloveAddress(port=0))
    async with Swarm(scenario, seed=4, prefix=key_prefix, config=config, outputs=spec) as swarm:
        assert swarm.outputs is not None
        (sink,) = swarm.outputs.sinks[swarm.reference]
        assert all(not swarm.outputs.sinks[a] for a in swarm.agent_ids if a != swarm.reference)

        def watch():
            with connect(sink.url, subprotocols=SUBPROTOCOLS, open_timeout=5) as ws:
                chans = channels_of(
                    read_until(ws, lambda g: "/uwb/score/n_5" in channels_of(g), timeout_s=8.0)
                )
                subs = {1: SCENE_TOPIC, 2: "/uwb/score/n_5", 3: VERDICT_TOPIC}
                request = [{"id": i, "channelId": chans[t]["id"]} for i, t in subs.items()]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": request}))
                got = read_until(ws, lambda g: sum(isinstance(m, tuple) and m[0] == 2 for m in g) >= 5)
            return [(subs[s], p) for s, p in (m for m in got if isinstance(m, tuple))]

        watching = asyncio.ensure_future(asyncio.to_thread(watch))
        await swarm.run()
        got = await watching
    scores = [json.loads(p) for topic, p in got if topic == "/uwb/score/n_5"]
    assert all("error_m" in s and s["faulty"] == 0 for s in scores)
    assert np.median([s["error_m"] for s in scores]) < 0.3  # aligned onto the truth
    scenes = [p for topic, p in got if topic == SCENE_TOPIC]
    assert scenes and all(b"truth" in p for p in scenes)
    verdicts = [json.loads(p) for topic, p in got if topic == VERDICT_TOPIC]
    assert verdicts and all(v["faulty"] == [] and v["agent"] == swarm.reference for v in verdicts)


def test_bench_outputs_should_name_a_namespace_of_the_run_and_a_free_port():
    from sim_harness.bench_swarm import output_spec

    spec = output_spec("ros2+foxglove", "bench/abc123/uwb")
    assert spec.ros2.prefix == "/bench_abc123_uwb" and spec.foxglove.port == 0
    assert spec.describe() == "ros2+foxglove" and output_spec("foxglove").ros2 is None
    assert output_spec(None) is None
    with pytest.raises(ValueError):
        output_spec("ros2+mcap")
