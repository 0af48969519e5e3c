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

from agent.argtypes import positive_float, positive_int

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
    from agent.config_file import ConfigFileError, apply_config, format_config

    try:
        args = apply_config(args)  # flags, then --config FILE, then defaults
    except ConfigFileError as exc:
        raise _cli_error(str(exc)) from exc
    if args.print_config:
        header = "uwb-swarm agent configuration: uwb-swarm agent --config FILE (flags override it)"
        print(format_config(args, header=header), end="")
        return 0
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
        if args.nodes is not None:
            scenario = replace(scenario, n_nodes=args.nodes)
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
    recorder = None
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
        files, sealer, verifier, security_line = _security_from_args(args)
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
                sealer=sealer,
                verifier=verifier,
            )
        except (KeySchemeError, ValueError) as exc:
            source.close()
            raise _cli_error(str(exc)) from exc
        recorder = _recorder(args.record)
        recording = _recording(agent, recorder)  # before the agent starts: it wraps the agent's source
        try:
            async with agent, recording:
                print(
                    f"agent {args.id} up: swarm {args.swarm!r}, keys {agent.keys.root}/..., "
                    f"source {args.source}",
                    flush=True,
                )
                print(f"agent {args.id}: {security_line}", flush=True)
                for sink in outputs:
                    print(f"agent {args.id}: {_describe_output(sink)}", flush=True)
                watcher = _watch_security(agent, args, files)
                try:
                    with frozen_heap():
                        await _serve_until(agent, args, stop)
                finally:
                    if watcher is not None:
                        watcher.cancel()
                        with contextlib.suppress(asyncio.CancelledError):
                            await watcher
        except AgentError as exc:
            raise _cli_error(str(exc)) from exc
    finally:
        _close_recorder(recorder)
        if ros_node is not None:
            ros_node.close()
        if session is not None:
            await asyncio.to_thread(close_session, session)
    print(f"agent {args.id} stopped", flush=True)
    return 0


def _recording(agent, recorder):
    """Record ``agent``'s own ranges, frames and ballots and what its peers send (nothing without one)."""
    from agent.recording import AgentRecording

    return AgentRecording(agent, recorder) if recorder is not None else contextlib.nullcontext()


def _recorder(path: str | None):
    """An MCAP recorder writing to ``path`` (None: no recording)."""
    if not path:
        return None
    from agent.recording import McapRecorder

    try:
        return McapRecorder(path)
    except OSError as exc:
        raise _cli_error(f"cannot record to {path}: {exc}") from exc


def _close_recorder(recorder) -> None:
    if recorder is None:
        return
    counts = recorder.close()
    done = ", ".join(f"{counts.get(k, 0)} {k}" for k in ("ranges", "frames", "ballots"))
    lost = ", ".join(f"{counts[k]} {k}" for k in ("dropped", "invalid", "errors") if counts.get(k))
    print(f"recorded {recorder.path}: {done}" + (f" ({lost})" if lost else ""), flush=True)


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
            alone = len(s.members) <= 1 and s.counters.get("members.left", 0) > 0
            print(
                f"agent {args.id}: members {','.join(s.members)}  "
                f"excluded {','.join(s.excluded) or '-'}  "
                f"frames {s.counters.get('frames', 0)}  p99 {s.frame_ms.get('p99', 0.0):.1f} ms"
                + ("  PARTITIONED: no peer in sight, estimating from own ranges" if alone else ""),
                flush=True,
            )
        if agent.failure is not None:
            raise _cli_error(f"agent task failed: {agent.failure!r}")


def add_agent(sub) -> None:
    from agent.config_file import make_configurable
    from agent.zenoh_config import add_zenoh_options

    p = sub.add_parser(
        "agent",
        help="run one robot's agent until SIGINT/SIGTERM",
        description="Run one agent: it publishes its own ranges, estimates the swarm's layout every frame, "
        "votes on suspects and answers state queries. The simulated source builds the scenario's seeded "
        "world in every process (world time = (wall clock - t0) mod duration), so agents started "
        "separately see the same robots.",
    )
    p.add_argument("--id", required=True, help="this robot's node id (required: here or as id in --config)")
    p.add_argument("--swarm", default="swarm", help="swarm name (default swarm)")
    p.add_argument("--prefix", default="uwb", help="key prefix (default uwb)")
    p.add_argument(
        "--source",
        default="sim",
        help="sim (default), replay:FILE (ranges.csv, a ROS 2 bag or .mcap), "
        "serial:PORT[?baud=115200&format=plain|qorvo-cli] (a UWB module's range lines) or ros2[:REGEX] "
        "(sensor_msgs/msg/Range topics over rmw_zenoh whose names match REGEX, with named groups src and "
        r"dst; default ^/uwb/tof/n_(?P<src>[^/]+)/n_(?P<dst>[^/]+)/distance$)",
    )
    p.add_argument("--scenario", default="nominal", help="scenario of the sim source (default nominal)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sim source (default 0)")
    p.add_argument(
        "--nodes",
        type=positive_int,
        default=None,
        help="robots in the sim source's world (default: the scenario's), e.g. as many as there are agents",
    )
    p.add_argument("--t0", type=float, default=0.0, help="wall-clock time of the sim's time zero (default 0)")
    p.add_argument(
        "--status-every", type=float, default=0.0, metavar="S", help="print a status line every S seconds"
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="FILE.mcap",
        help="record the ranges in, the poses and verdicts out and the ballots to an MCAP file (ROS 2 "
        "messages; uwb-swarm replay FILE.mcap reads the ranges back)",
    )
    add_zenoh_options(p)
    _add_security_options(p)
    _add_ros_options(p)
    _add_foxglove_option(p, "this agent's view")
    _add_agent_options(p)
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="robot configuration file (TOML): every option of this command, named as its flag without "
        "the dashes, at the top level or in the table of its group ([estimation], [voting], [zenoh]); "
        "flags given here override it",
    )
    p.add_argument(
        "--print-config", action="store_true", help="print the effective configuration as TOML and exit"
    )
    p.set_defaults(run=run_agent)
    make_configurable(p)  # the options the parser has when it parses, including ones added after this


# ------------------------------------------------------------------------------- signed swarms, keygen


def _add_security_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("signed swarm")
    group.add_argument(
        "--key",
        default=None,
        metavar="FILE",
        help="this robot's Ed25519 private key (uwb-swarm keygen): every report and ballot is signed",
    )
    group.add_argument(
        "--roster",
        default=None,
        metavar="FILE",
        help="the swarm's roster (TOML: node id -> public keys, roles): only messages signed by its members "
        "are accepted; re-read when the file changes or on SIGHUP. Without it the swarm is open",
    )


def _check_roster(roster, args: argparse.Namespace, key) -> None:
    """Raises CliError when ``roster`` cannot serve this agent (another swarm, not listing its key)."""
    if roster.swarm is not None and roster.swarm != args.swarm:
        raise _cli_error(f"roster {args.roster} is for swarm {roster.swarm!r}, not {args.swarm!r}")
    entry = roster.entries.get(args.id)
    if entry is None:
        raise _cli_error(f"roster {args.roster} does not list node {args.id!r}")
    if key is not None and key.public_raw not in entry.keys:
        raise _cli_error(f"roster {args.roster} does not list the key in {args.key} for node {args.id!r}")


def _security_from_args(args: argparse.Namespace):
    """``(files, sealer, verifier, line)``: what ``--key`` and ``--roster`` ask for, and the start-up line
    that says how the swarm runs."""
    import time

    from agent.roster import SecurityFileError, SecurityFiles
    from protocol.signing import Sealer, Verifier

    if args.roster is not None and args.key is None:
        raise _cli_error("--roster needs --key FILE: the peers would refuse this agent's unsigned messages")
    if args.roster is None and args.key is None:
        line = "OPEN swarm (no --roster): messages are neither signed nor verified; anyone who reaches the "
        return None, None, None, line + "network can publish as any node"
    files = SecurityFiles(
        Path(args.roster) if args.roster is not None else None, Path(args.key) if args.key else None
    )
    try:
        roster, key = files.load()
    except SecurityFileError as exc:
        raise _cli_error(str(exc)) from exc
    sealer = Sealer(args.id, args.swarm, key, time.time_ns() // 1000)
    if roster is None:
        line = f"signing with key {key.kid.hex()}, OPEN swarm (no --roster): nothing received is verified"
        return files, sealer, None, line
    _check_roster(roster, args, key)
    voters = len(roster.voters)
    line = (
        f"signed swarm: roster {args.roster} ({len(roster.entries)} members, {voters} voters), "
        f"key {key.kid.hex()}; unsigned and unknown senders are dropped"
    )
    return files, sealer, Verifier(args.swarm, roster), line


def _watch_security(agent, args: argparse.Namespace, files) -> asyncio.Task | None:
    """Re-read the roster and key files when they change and on SIGHUP (None: nothing to watch)."""
    from agent.roster import watch_security

    if files is None:
        return None
    reload_now = asyncio.Event()
    with contextlib.suppress(NotImplementedError, RuntimeError, AttributeError):
        asyncio.get_running_loop().add_signal_handler(signal.SIGHUP, reload_now.set)

    def apply(roster, key) -> None:
        if roster is not None:
            try:
                _check_roster(roster, args, key or agent.core.signing_key)
            except Exception as exc:
                log.error("agent %s: new roster refused (keeping the previous one): %s", args.id, exc)
            else:
                if agent.core.signed:
                    agent.core.set_roster(roster)
                log.info("agent %s: roster reloaded: %d members", args.id, len(roster.entries))
        if key is not None:
            agent.core.set_signing_key(key)
            log.info("agent %s: signing with key %s", args.id, key.kid.hex())

    watcher = watch_security(files, apply, 1.0, reload_now)
    return asyncio.create_task(watcher, name=f"agent-{args.id}-security")


def run_keygen(args: argparse.Namespace) -> int:
    from agent.roster import SecurityFileError, roster_toml, write_key_pair
    from protocol.signing import SigningKey
    from protocol.types import is_valid_node_id

    if not is_valid_node_id(args.id):
        raise _cli_error(f"invalid node id {args.id!r}: use 1-32 of A-Z a-z 0-9 _ . -")
    key = SigningKey.generate()
    try:
        private_path, public_path = write_key_pair(args.out, args.id, key)
    except SecurityFileError as exc:
        raise _cli_error(str(exc)) from exc
    print(f"wrote {private_path} (private, keep it on robot {args.id}) and {public_path}")
    print(f"key id {key.kid.hex()}; roster entry:\n")
    print(roster_toml({args.id: ([key.public_text], None)}), end="")
    return 0


def add_keygen(sub) -> None:
    p = sub.add_parser(
        "keygen",
        help="make a robot's Ed25519 key pair for a signed swarm",
        description="Write DIR/node-ID.key (the private key, PKCS#8 PEM, mode 0600) and DIR/node-ID.pub "
        "(ed25519:<base64>), and print the roster entry to add to the swarm's roster file.",
    )
    p.add_argument("--id", required=True, help="the robot's node id")
    p.add_argument("--out", required=True, metavar="DIR", help="directory to write the key files into")
    p.set_defaults(run=run_keygen)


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
    if getattr(args, "source", "sim") != "sim":
        return await _log_sim_main(args)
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
    record = getattr(args, "record", None)
    if record and processes > 1:
        raise _cli_error("--record works with --processes 1 (the agents of one process are recorded)")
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
    recorder = _recorder(record)
    try:
        if processes > 1:
            swarm = ProcessSwarm(scenario, args.seed, processes=processes, **common)
        else:
            swarm = Swarm(scenario, args.seed, estimate_workers=workers, recorder=recorder, **common)
    except (ScenarioError, SwarmError) as exc:
        _close_recorder(recorder)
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
    finally:
        _close_recorder(recorder)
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


async def _log_sim_main(args: argparse.Namespace) -> int:
    """``sim --source replay:FILE``: one agent per node of a recorded log."""
    from agent.cli import BUNDLED_LOG, bundled_path
    from agent.log_swarm import LogSwarm, run_log_swarm, summary_lines
    from agent.swarm import SwarmError
    from protocol.logs import LogError, natural_key
    from sim_harness.score import format_table, score_run

    if not args.source.startswith("replay:"):
        raise _cli_error(f"unknown source {args.source!r}: use sim or replay:FILE")
    path = args.source.removeprefix("replay:") or str(bundled_path(BUNDLED_LOG, "test1"))
    for flag, bad in (
        ("--processes", args.processes != 1),
        ("--estimate-workers", args.estimate_workers != 0),
        ("--agents", args.agents is not None),
    ):
        if bad:
            raise _cli_error(
                f"{flag} does not apply to --source replay: (one agent per node of the log here)"
            )
    config = _agent_config(args)
    recorder = _recorder(args.record)
    swarm = None

    def on_decision(d) -> None:
        if swarm is not None and d.agent == swarm.reference:
            parts = [f"excluded {','.join(sorted(d.excluded, key=natural_key))}"] if d.excluded else []
            parts += (
                [f"re-admitted {','.join(sorted(d.readmitted, key=natural_key))}"] if d.readmitted else []
            )
            print(f"log t={d.t - swarm.t0:6.2f} s  swarm {' and '.join(parts)} (epoch {d.epoch})", flush=True)

    try:
        try:
            swarm = LogSwarm(
                path,
                config=config,
                swarm=args.swarm,
                prefix=args.prefix,
                speed=args.speed,
                duration_s=args.duration,
                all_frames=args.all_frames,
                on_decision=on_decision,
                share_estimates=not args.no_share,
                share_session=args.share_session,
                recorder=recorder,
            )
        except (LogError, SwarmError, OSError) as exc:
            raise _cli_error(str(exc)) from exc
        print(
            f"sim: {len(swarm.ids)} agents over the log {path} ({len(swarm.rows)} ranges, "
            f"{swarm.t_last - swarm.t0:.1f} s at speed {swarm.speed:g}), over Zenoh on loopback; "
            f"swarm record from agent {swarm.reference}",
            flush=True,
        )
        stop = _stop_event()
        try:
            async with swarm:
                if not await run_log_swarm(swarm, stop):
                    print("interrupted: writing what was recorded", flush=True)
                counters = swarm.agent_counters()
        except SwarmError as exc:
            raise _cli_error(str(exc)) from exc
    finally:
        _close_recorder(recorder)
    run_dir = swarm.write(Path(args.out), sigma=args.sigma)
    frames = run_dir / "frames.jsonl"
    print(f"wrote {run_dir} (ranges.csv, meta.json, frames.jsonl{', truth.csv' if swarm.truth else ''})")
    for line in summary_lines(swarm):
        print(line)
    missed = sum(c.get("frames.missed", 0) for c in counters.values())
    rejected = sum(v for c in counters.values() for k, v in c.items() if k.startswith("invalid."))
    print(f"frames missed (all agents): {missed}; rejected messages: {rejected}")
    if swarm.truth is None:
        print("the log has no ground truth: frames written, not scored")
        return 0
    try:
        score = score_run(run_dir, frames)
    except Exception as exc:  # a run too short to score is reported, not fatal
        print(f"cannot score the run: {exc}")
        return 0
    print(format_table(score))
    print(f"re-score with: uwb-swarm score {run_dir} {frames}")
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
    p.add_argument(
        "--source",
        default="sim",
        help="sim (default): the scenario's simulated world; replay:FILE: one agent per node of a recorded "
        "log (ranges.csv, a ROS 2 bag or .mcap; replay: alone is the bundled TIERS recording), each "
        "publishing the measurements its node initiated; --duration then plays that much of the log",
    )
    p.add_argument(
        "--speed",
        type=positive_float,
        default=1.0,
        help="with --source replay: play the log this many times faster (default 1: log speed)",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="FILE.mcap",
        help="record every measurement, every agent's poses and verdicts and their ballots to an MCAP file "
        "(ROS 2 messages; uwb-swarm replay FILE.mcap reads the ranges back); with --processes 1",
    )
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

    if not args.connect and not args.multicast and not args.zenoh_config:
        raise _cli_error(
            "give --connect EP (an agent's endpoint), --multicast or --zenoh-config FILE to find the swarm"
        )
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
