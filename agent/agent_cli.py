"""Subcommands of the decentralised agents: ``agent``, ``sim``, ``query`` and ``demo``.

Each ``add_*`` function declares one subparser and its runner; the runners are thin: they build
configurations, run :class:`agent.node.Agent`, :class:`agent.swarm.Swarm` or
:class:`agent.swarm_processes.ProcessSwarm` (``sim --processes K``), and print.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import signal
import sys
from dataclasses import replace
from pathlib import Path

from agent.argtypes import positive_int

log = logging.getLogger("uwb_swarm")


def _cli_error(message: str) -> Exception:
    from agent.cli import CliError

    return CliError(message)


def _add_agent_options(parser: argparse.ArgumentParser) -> None:
    from agent.cli import add_estimator_options

    add_estimator_options(parser)
    group = parser.add_argument_group("voting")
    group.add_argument(
        "--readmit-after",
        type=positive_int,
        default=2,
        help="clean epochs before an excluded node is re-admitted (default 2)",
    )
    group.add_argument(
        "--hold-frames",
        type=positive_int,
        default=1,
        help="frames a node stays in this agent's ballots after its estimator last excluded it (default 1)",
    )


def _agent_config(args: argparse.Namespace, sigma: float | None = None):
    from agent.cli import frame_config
    from agent.core import AgentConfig, AgentConfigError
    from agent.voting import VotingConfig

    frame = frame_config(args)
    if args.sigma is None and sigma is not None:
        frame = replace(frame, estimator=replace(frame.estimator, sigma=sigma))
    try:
        return AgentConfig(
            frame=frame,
            voting=VotingConfig(readmit_after=args.readmit_after),
            suspect_hold_frames=args.hold_frames,
        )
    except AgentConfigError as exc:
        raise _cli_error(str(exc)) from exc


def _scenario(name: str, duration: float | None = None):
    from sim_harness.scenarios import ScenarioError, get_scenario

    try:
        scenario = get_scenario(name)
    except ScenarioError as exc:
        raise _cli_error(str(exc)) from exc
    if duration is not None:
        scenario = replace(scenario, duration_s=duration)
    return scenario


def _stop_event() -> asyncio.Event:
    """Set on SIGINT or SIGTERM."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    return stop


# ------------------------------------------------------------------------------------------------ agent


def run_agent(args: argparse.Namespace) -> int:
    return asyncio.run(_agent_main(args))


async def _agent_main(args: argparse.Namespace) -> int:
    from agent.node import Agent, AgentError, frozen_heap
    from agent.sources import SourceContext, SourceError, WallClock, needs_session, open_source, source_kind
    from agent.zenoh_config import (
        ZenohConfigError,
        build_config,
        close_session,
        open_session,
        options_from_args,
    )
    from protocol.errors import KeySchemeError
    from protocol.types import is_valid_node_id

    if not is_valid_node_id(args.id):
        raise _cli_error(f"invalid node id {args.id!r}: use 1-32 of A-Z a-z 0-9 _ . -")
    clock = WallClock()
    sigma = None
    options: dict[str, object] = {"seed": args.seed, "t0": args.t0}
    if source_kind(args.source) == "sim":
        scenario = _scenario(args.scenario)
        options["scenario"] = scenario
        sigma = scenario.sigma
    ros_out = args.ros_out if args.ros_out is not None else source_kind(args.source) == "ros2"
    ros = _ros_options(args) if ros_out or needs_session(args.source) else None
    if ros is not None:
        options["ros_domain"] = ros.domain
    try:
        zenoh_options = options_from_args(args)
        # sources that subscribe (ROS 2) share the agent's session: one set of links for the swarm and ROS
        session = (
            await asyncio.to_thread(open_session, build_config(zenoh_options))
            if needs_session(args.source) or ros_out
            else None
        )
    except ZenohConfigError as exc:
        raise _cli_error(str(exc)) from exc
    except Exception as exc:
        raise _cli_error(f"cannot open a Zenoh session: {exc}") from exc
    ros_node = None
    try:
        if session is not None and ros is not None:
            from agent.ros2.graph import RosNode
            from agent.ros2.sink import NODE_NAME, agent_namespace

            ros_node = RosNode(
                session, NODE_NAME, namespace=agent_namespace(args.id, ros.prefix), domain=ros.domain
            )
            options["ros_node"] = ros_node
        try:
            source = open_source(args.source, SourceContext(args.id, clock, session, options))
        except SourceError as exc:
            raise _cli_error(str(exc)) from exc
        outputs = _agent_outputs(args, ros if ros_out else None, ros_node)
        config = _agent_config(args, sigma)
        stop = _stop_event()
        try:
            agent = Agent(
                args.id,
                args.swarm,
                source=source,
                zenoh_config=zenoh_options,
                session=session,
                config=config,
                keys_prefix=args.prefix,
                clock=clock,
                outputs=outputs,
            )
        except (KeySchemeError, ValueError) as exc:
            source.close()
            raise _cli_error(str(exc)) from exc
        try:
            async with agent:
                print(
                    f"agent {args.id} up: swarm {args.swarm!r}, keys {agent.keys.root}/..., "
                    f"source {args.source}",
                    flush=True,
                )
                for sink in outputs:
                    print(f"agent {args.id}: {_describe_output(sink)}", flush=True)
                with frozen_heap():
                    await _serve_until(agent, args, stop)
        except AgentError as exc:
            raise _cli_error(str(exc)) from exc
    finally:
        if ros_node is not None:
            ros_node.close()
        if session is not None:
            await asyncio.to_thread(close_session, session)
    print(f"agent {args.id} stopped", flush=True)
    return 0


def _ros_options(args: argparse.Namespace):
    from agent.ros2.messages import RosDistro
    from agent.ros2.rmw import RmwError
    from agent.ros2.sink import Ros2Options

    domain = args.ros_domain
    if domain is None:
        raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
        if raw and not raw.isdigit():
            raise _cli_error(f"ROS_DOMAIN_ID must be an integer, got {raw!r}")
        domain = int(raw) if raw else 0
    try:
        return Ros2Options(domain=domain, distro=RosDistro(args.ros_distro))
    except RmwError as exc:
        raise _cli_error(str(exc)) from exc


def _agent_outputs(args: argparse.Namespace, ros, ros_node) -> tuple:
    """The sinks of a standalone agent: ROS 2 topics (``ros``: options, or None) and a Foxglove server."""
    sinks: list = []
    if ros is not None:
        from agent.ros2.sink import Ros2Sink

        sinks.append(Ros2Sink(ros, node=ros_node))
    if args.foxglove is not None:
        from agent.foxglove import FoxgloveSink

        sinks.append(FoxgloveSink(args.foxglove))
    return tuple(sinks)


def _describe_output(sink) -> str:
    from agent.foxglove import FoxgloveSink

    if isinstance(sink, FoxgloveSink):
        return f"Foxglove view on {sink.url} (open Foxglove, Open connection, Foxglove WebSocket)"
    poses = getattr(sink, "poses", None)
    diagnostics = getattr(sink, "diagnostics", None)
    topics = ", ".join(p.topic for p in (poses, diagnostics) if p is not None)
    return f"ROS 2 topics {topics} (domain {sink.options.domain}, {sink.options.distro.value})"


async def _serve_until(agent, args: argparse.Namespace, stop: asyncio.Event) -> None:
    """Run until ``stop`` is set, printing the agent's status every ``--status-every`` seconds."""
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=args.status_every or None)
        if args.status_every and not stop.is_set():
            s = agent.state()
            print(
                f"agent {args.id}: members {','.join(s.members)}  "
                f"excluded {','.join(s.excluded) or '-'}  "
                f"frames {s.counters.get('frames', 0)}  p99 {s.frame_ms.get('p99', 0.0):.1f} ms",
                flush=True,
            )
        if agent.failure is not None:
            raise _cli_error(f"agent task failed: {agent.failure!r}")


def add_agent(sub) -> None:
    from agent.zenoh_config import add_zenoh_options

    p = sub.add_parser(
        "agent",
        help="run one robot's agent until SIGINT/SIGTERM",
        description="Run one agent: it publishes its own ranges, estimates the swarm's layout every frame, "
        "votes on suspects and answers state queries. The simulated source builds the scenario's seeded "
        "world in every process (world time = (wall clock - t0) mod duration), so agents started "
        "separately see the same robots.",
    )
    p.add_argument("--id", required=True, help="this robot's node id")
    p.add_argument("--swarm", default="swarm", help="swarm name (default swarm)")
    p.add_argument("--prefix", default="uwb", help="key prefix (default uwb)")
    p.add_argument(
        "--source",
        default="sim",
        help="sim (default), replay:FILE (ranges.csv or a ROS 2 bag) or ros2[:REGEX] (sensor_msgs/msg/Range "
        "topics over rmw_zenoh whose names match REGEX, with named groups src and dst; default "
        r"^/uwb/tof/n_(?P<src>[^/]+)/n_(?P<dst>[^/]+)/distance$)",
    )
    p.add_argument("--scenario", default="nominal", help="scenario of the sim source (default nominal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sim source (default 0)")
    p.add_argument("--t0", type=float, default=0.0, help="wall-clock time of the sim's time zero (default 0)")
    p.add_argument(
        "--status-every", type=float, default=0.0, metavar="S", help="print a status line every S seconds"
    )
    add_zenoh_options(p)
    _add_ros_options(p)
    _add_foxglove_option(p, "this agent's view")
    _add_agent_options(p)
    p.set_defaults(run=run_agent)


def _add_ros_options(p: argparse.ArgumentParser) -> None:
    group = p.add_argument_group("ROS 2 over rmw_zenoh")
    group.add_argument(
        "--ros-domain",
        type=int,
        default=None,
        metavar="ID",
        help="ROS domain id of the ros2 source and the ROS 2 outputs (default: $ROS_DOMAIN_ID, else 0)",
    )
    group.add_argument(
        "--ros-out",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="publish every frame's poses (geometry_msgs/msg/PoseArray on /uwb/n_<id>/poses) and the swarm's "
        "verdict (diagnostic_msgs/msg/DiagnosticArray on /uwb/n_<id>/diagnostics) as ROS 2 topics "
        "(default: on with --source ros2)",
    )
    group.add_argument(
        "--ros-distro",
        choices=["humble", "jazzy", "kilted"],
        default="jazzy",
        help="ROS 2 release whose message definitions and type hashes the outputs use (default jazzy)",
    )


def _foxglove_address(value: str):
    from agent.foxglove import FoxgloveAddress, FoxgloveError

    try:
        return FoxgloveAddress.parse(value)
    except FoxgloveError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _add_foxglove_option(p: argparse.ArgumentParser, what: str) -> None:
    from agent.foxglove import FoxgloveAddress

    p.add_argument(
        "--foxglove",
        nargs="?",
        type=_foxglove_address,
        const=FoxgloveAddress(),
        default=None,
        metavar="HOST:PORT",
        help=f"serve {what} over the Foxglove WebSocket protocol (default address 127.0.0.1:8765); in "
        "Foxglove: Open connection, Foxglove WebSocket, ws://HOST:PORT",
    )


# -------------------------------------------------------------------------------------------- sim, demo


def run_sim(args: argparse.Namespace) -> int:
    return asyncio.run(_sim_main(args, demo=False))


def run_demo(args: argparse.Namespace) -> int:
    return asyncio.run(_sim_main(args, demo=True))


async def _sim_main(args: argparse.Namespace, *, demo: bool) -> int:
    from agent.swarm import LiveTable, Swarm, SwarmError, format_decision, scenario_for_agents
    from agent.swarm_processes import ProcessSwarm
    from sim_harness.scenarios import ScenarioError
    from sim_harness.score import format_table, score_run

    scenario = scenario_for_agents(_scenario(args.scenario, args.duration), args.agents)
    n_agents = args.agents or scenario.n_nodes
    agent_ids = scenario.ids[:n_agents]
    config = _agent_config(args, scenario.sigma)
    processes = args.processes
    if processes > n_agents:
        raise _cli_error(
            f"--processes {processes} is more than the {n_agents} agents (one agent per process at most)"
        )
    workers = args.estimate_workers
    if workers < 0 or (workers and processes > 1):
        raise _cli_error(f"--estimate-workers must be >= 0 and works with --processes 1, got {workers}")
    table = LiveTable(sys.stdout)
    out = Path(args.out)
    swarm: Swarm | ProcessSwarm | None = None

    def on_decision(decision) -> None:
        if swarm is not None and decision.agent == swarm.reference:
            print(format_decision(swarm, decision), flush=True)
            table.forget()

    from agent.outputs import OutputSpec

    outputs = OutputSpec(foxglove=args.foxglove)
    common = {
        "outputs": outputs if outputs else None,
        "agent_ids": agent_ids,
        "swarm": args.swarm,
        "prefix": args.prefix,
        "config": config,
        "all_frames": args.all_frames,
        "on_decision": on_decision,
        "share_estimates": not args.no_share,
        "share_session": args.share_session,
    }
    try:
        if processes > 1:
            swarm = ProcessSwarm(scenario, args.seed, processes=processes, **common)
        else:
            swarm = Swarm(scenario, args.seed, estimate_workers=workers, **common)
    except (ScenarioError, SwarmError) as exc:
        raise _cli_error(str(exc)) from exc
    where = f"{processes} worker processes" if processes > 1 else "one process"
    print(
        f"{'demo' if demo else 'sim'}: scenario {scenario.name} ({scenario.description}), seed {args.seed}, "
        f"{n_agents} agents in {where} over Zenoh on loopback, {scenario.duration_s:g} s; swarm record from "
        f"agent {swarm.reference}",
        flush=True,
    )
    if args.foxglove is not None:
        print(
            f"Foxglove view of agent {swarm.reference} with the true positions on {args.foxglove.url()} "
            "(open Foxglove, Open connection, Foxglove WebSocket)",
            flush=True,
        )
    stop = _stop_event()
    try:
        async with swarm:
            run = asyncio.create_task(swarm.run(on_tick=table))
            stopper = asyncio.create_task(stop.wait())
            await asyncio.wait({run, stopper}, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            if not run.done():
                run.cancel()
                print("interrupted: writing what was recorded", flush=True)
            with contextlib.suppress(asyncio.CancelledError):
                await run
            counters = swarm.agent_counters()
    except SwarmError as exc:
        raise _cli_error(str(exc)) from exc
    run_dir = swarm.write(out)
    frames = run_dir / "frames.jsonl"
    print(f"wrote {run_dir} (ranges.csv, truth.csv, labels.csv, meta.json, frames.jsonl)")
    outcomes = swarm.outcomes()
    if outcomes:
        agreed = [o for o in outcomes if o.latency_frames is not None]
        print(
            f"faults: {len(outcomes)} onsets, swarm-wide exclusion for {len(agreed)}; frames to agreement: "
            + (", ".join(str(o.latency_frames) for o in agreed) or "-")
        )
    missed = sum(c.get("frames.missed", 0) for c in counters.values())
    rejected = sum(v for c in counters.values() for k, v in c.items() if k.startswith("invalid."))
    print(f"frames missed (all agents): {missed}; rejected messages: {rejected}")
    try:
        score = score_run(run_dir, frames)
    except Exception as exc:  # a run too short to score is reported, not fatal
        print(f"cannot score the run: {exc}")
        return 0
    print(format_table(score))
    print(f"re-score with: uwb-swarm score {run_dir} {frames}")
    if demo:
        _figures(run_dir, frames, Path(args.out))
    return 0


def _figures(run_dir: Path, frames: Path, out: Path) -> None:
    try:
        from sim_harness.report import write_report
    except ImportError:
        return
    try:
        paths = write_report(run_dir, {"swarm": frames}, out / "figures")
    except Exception as exc:  # figures are a bonus; the run and its score are already written
        print(f"figures not written: {exc}")
        return
    print("figures: " + ", ".join(str(p) for p in paths))


def _add_sim_options(p: argparse.ArgumentParser, *, scenario: str, duration: float | None, out: str) -> None:
    p.add_argument("--scenario", default=scenario, help=f"scenario name (default {scenario})")
    p.add_argument(
        "--agents",
        type=positive_int,
        default=None,
        help="number of agents (default: one per node of the scenario; more nodes grow the world)",
    )
    p.add_argument("--duration", type=float, default=duration, help="seconds of simulated time")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--out", default=out, help=f"output directory (default {out})")
    p.add_argument("--swarm", default="sim", help="swarm name (default sim)")
    p.add_argument("--prefix", default="uwb", help="key prefix (default uwb)")
    p.add_argument("--all-frames", action="store_true", help="also write every agent's frames-<id>.jsonl")
    p.add_argument(
        "--no-share",
        action="store_true",
        help="every agent computes every frame itself (no shared memo of identical frames)",
    )
    p.add_argument(
        "--share-session",
        action="store_true",
        help="the agents of a process share one Zenoh session (messages between them stay inside it) "
        "instead of one session each over loopback",
    )
    p.add_argument(
        "--processes",
        type=positive_int,
        default=1,
        metavar="K",
        help="split the agents over K worker processes on this host, over Zenoh on loopback; each builds the "
        "same seeded world and feeds its own agents (default 1: every agent in this process)",
    )
    p.add_argument(
        "--estimate-workers",
        type=int,
        default=0,
        metavar="W",
        help="with --processes 1, compute the agents' shared frame estimates (and with --evidence on their "
        "frame evidence) in W worker processes while their event loop goes on (a frame with a fault then "
        "holds up no other agent; uses another core); default 0: on the loop",
    )
    _add_foxglove_option(p, "the reference agent's view, with the true positions,")
    _add_agent_options(p)
    # In one process the agents share one interpreter: per-frame estimation lets identical frames be
    # computed once (agent.core.SharedEstimates) and keeps 10 Hz; evidence accumulated over frames is
    # computed by every agent on its own and cannot keep up with many agents on a small machine.
    p.set_defaults(evidence="off")


def add_sim(sub) -> None:
    p = sub.add_parser(
        "sim",
        help="N in-process agents over Zenoh on loopback, fed by one simulated world",
        description="Run a scenario with one agent per robot in this process (or split over --processes K "
        "worker processes), wired over Zenoh on loopback (multicast off). Prints a live table, the swarm's "
        "decisions and its score at the end, and writes "
        "DIR with ranges.csv, truth.csv, labels.csv, meta.json and frames.jsonl (the swarm's verdict as the "
        "lowest-id fault-free agent tallied it), which `uwb-swarm score DIR DIR/frames.jsonl` re-scores. "
        "Estimation defaults to per-frame (--evidence off) here, so that identical frames are shared and "
        "one process keeps up; --evidence on runs each agent's own sequential test.",
    )
    _add_sim_options(p, scenario="paper-like", duration=None, out="out/sim")
    p.set_defaults(run=run_sim)


DEMO_PROCESSES = 2 if (os.cpu_count() or 1) >= 2 else 1
"""Worker processes of the demo's agents (two on a machine with two cores or more)."""


def add_demo(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="8 agents, the paper-like scenario, 30 s: decisions as they happen, score and figures",
        description="The paper-like scenario with 8 agents for 30 s: prints the swarm's decisions as they "
        "happen and the score at the end, and writes the run and its figures to --out. Every agent "
        "accumulates evidence over frames (--evidence on), the detector that catches faults a single "
        "frame cannot see; that costs more than one Python process has for 8 agents, so by default the "
        f"agents run in {DEMO_PROCESSES} worker process(es) of 8/{DEMO_PROCESSES} agents each "
        "(--processes 1 --evidence off: all in this process, each frame judged alone).",
    )
    _add_sim_options(p, scenario="paper-like", duration=30.0, out="out/demo")
    p.set_defaults(run=run_demo, evidence="on", processes=DEMO_PROCESSES)


# ------------------------------------------------------------------------------------------------ query


def run_query(args: argparse.Namespace) -> int:
    from agent.query import format_json, format_table, query_states, wait_for_peers
    from agent.zenoh_config import (
        ZenohConfigError,
        build_config,
        close_session,
        open_session,
        options_from_args,
    )
    from protocol.errors import KeySchemeError
    from protocol.keys import SwarmKeys

    if not args.connect and not args.multicast:
        raise _cli_error("give --connect EP (an agent's endpoint) or --multicast to find the swarm")
    try:
        keys = SwarmKeys(args.swarm, args.prefix)
        if args.id is not None:
            keys.state(args.id)
        config = build_config(replace(options_from_args(args), listen=()))
    except (KeySchemeError, ZenohConfigError) as exc:
        raise _cli_error(str(exc)) from exc
    session = open_session(config)
    try:
        if not wait_for_peers(session, args.timeout):
            raise _cli_error(f"no peer reachable within {args.timeout:g} s")
        result = query_states(session, keys, args.id, args.timeout)
    finally:
        close_session(session)
    print(format_json(result.states) if args.json else format_table(result.states))
    for error in result.errors:
        print(f"warning: {error}", file=sys.stderr)
    if not result.states:
        print("no agent answered", file=sys.stderr)
        return 1
    return 0


def add_query(sub) -> None:
    from agent.zenoh_config import add_zenoh_options

    p = sub.add_parser(
        "query",
        help="ask running agents for their state",
        description="Query one agent (--id) or every agent of a swarm for its state: members, verdict, "
        "frames, compute time and rejected messages, as a table or JSON (one object per agent).",
    )
    p.add_argument("--swarm", default="swarm", help="swarm name (default swarm)")
    p.add_argument("--prefix", default="uwb", help="key prefix (default uwb)")
    p.add_argument("--id", default=None, help="one agent's node id (default: every agent)")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per agent")
    p.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for peers and replies")
    add_zenoh_options(p, with_listen=False)
    p.set_defaults(run=run_query)
