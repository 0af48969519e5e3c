"""Subcommands of the decentralised agents: ``agent``, ``sim``, ``query`` and ``demo``.

Each ``add_*`` function declares one subparser and its runner; the runners are thin: they build
configurations, run :class:`agent.node.Agent`, :class:`sim_harness.swarm.Swarm` or
:class:`sim_harness.swarm_processes.ProcessSwarm` (``sim --processes K``), and print.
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
from agent.cli import CliError, add_estimator_options, frame_config

log = logging.getLogger("uwb_swarm")


def cli_error(message: str) -> Exception:
    """A :class:`agent.cli.CliError`: one line on stderr, exit code 2."""
    return CliError(message)


def add_agent_options(parser: argparse.ArgumentParser) -> None:
    """The estimation and voting options of every command that runs agents; their defaults are those of
    :class:`agent.voting.VotingConfig` and :class:`agent.core.AgentConfig`."""
    from agent.core import AgentConfig
    from agent.voting import VotingConfig

    add_estimator_options(parser)
    voting, agent = VotingConfig(), AgentConfig()
    group = parser.add_argument_group("voting")
    group.add_argument(
        "--readmit-after",
        type=positive_int,
        default=voting.readmit_after,
        help=f"clean epochs before an excluded node is re-admitted (default {voting.readmit_after})",
    )
    hold = agent.suspect_hold_frames
    group.add_argument(
        "--hold-frames",
        type=positive_int,
        default=hold,
        help="frames a node stays in this agent's ballots after its estimator last excluded it (default "
        + (
            f"{hold})"
            if hold is not None
            else "3 with --evidence off, 1 with --evidence on: evidence over frames has its own hysteresis)"
        ),
    )


def agent_config(args: argparse.Namespace, sigma: float | None = None):
    """The agents' configuration from the shared options (``sigma``: the range noise to assume when
    ``--sigma`` is not given; None: estimated)."""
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
        raise cli_error(str(exc)) from exc


def stop_event() -> asyncio.Event:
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
        raise cli_error(str(exc)) from exc
    if args.print_config:
        header = "uwb-swarm agent configuration: uwb-swarm agent --config FILE (flags override it)"
        print(format_config(args, header=header), end="")
        return 0
    return asyncio.run(_agent_main(args))


async def _agent_main(args: argparse.Namespace) -> int:
    from agent.errors import AgentError
    from agent.node import Agent, frozen_heap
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
        raise cli_error(f"invalid node id {args.id!r}: use 1-32 of A-Z a-z 0-9 _ . -")
    clock = WallClock()
    options: dict[str, object] = {"seed": args.seed, "t0": args.t0, "scenario": args.scenario}
    if args.nodes is not None:
        options["nodes"] = args.nodes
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
        raise cli_error(str(exc)) from exc
    except Exception as exc:
        raise cli_error(f"cannot open a Zenoh session: {exc}") from exc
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
            raise cli_error(str(exc)) from exc
        outputs = _agent_outputs(args, ros if ros_out else None, ros_node)
        config = agent_config(args, source.noise_sigma)
        files, sealer, verifier, security_line = _security_from_args(args)
        stop = stop_event()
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
            raise cli_error(str(exc)) from exc
        recorder = open_recorder(args.record)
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
            raise cli_error(str(exc)) from exc
    finally:
        close_recorder(recorder)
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


def open_recorder(path: str | None):
    """An MCAP recorder writing to ``path`` (None: no recording)."""
    if not path:
        return None
    from agent.recording import McapRecorder

    try:
        return McapRecorder(path)
    except OSError as exc:
        raise cli_error(f"cannot record to {path}: {exc}") from exc


def close_recorder(recorder) -> None:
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
            raise cli_error(f"ROS_DOMAIN_ID must be an integer, got {raw!r}")
        domain = int(raw) if raw else 0
    try:
        return Ros2Options(domain=domain, distro=RosDistro(args.ros_distro))
    except RmwError as exc:
        raise cli_error(str(exc)) from exc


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
            raise cli_error(f"agent task failed: {agent.failure!r}")


def add_agent(sub) -> None:
    from agent.config_file import make_configurable
    from agent.zenoh_config import add_zenoh_options

    p = sub.add_parser(
        "agent",
        description="Run one agent: it publishes its own ranges, estimates the swarm's layout every frame, "
        "votes on suspects and answers state queries. The simulated source (sim) comes from the test "
        "harness (sim_harness, installed with uwb-swarm): it builds the scenario's seeded world in every "
        "process (world time = wall clock - t0, looped forwards and backwards over the scenario's length), "
        "so agents started separately see the same robots.",
    )
    p.add_argument("--id", required=True, help="this robot's node id (required: here or as id in --config)")
    p.add_argument("--swarm", default="swarm", help="swarm name (default swarm)")
    p.add_argument("--prefix", default="uwb", help="key prefix (default uwb)")
    p.add_argument(
        "--source",
        default="sim",
        help="sim (default; the test harness's simulated world), replay:FILE[?at=T&own=1&speed=X] "
        "(ranges.csv, a ROS 2 bag or .mcap; at: Unix time at which the log's first row plays, default "
        "when the agent starts; own=1: only the rows this node initiated, as agents replaying one log "
        "together publish them), "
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
    add_foxglove_option(p, "this agent's view")
    add_agent_options(p)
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
        raise cli_error(f"roster {args.roster} is for swarm {roster.swarm!r}, not {args.swarm!r}")
    entry = roster.entries.get(args.id)
    if entry is None:
        raise cli_error(f"roster {args.roster} does not list node {args.id!r}")
    if key is not None and key.public_raw not in entry.keys:
        raise cli_error(f"roster {args.roster} does not list the key in {args.key} for node {args.id!r}")


def _security_from_args(args: argparse.Namespace):
    """``(files, sealer, verifier, line)``: what ``--key`` and ``--roster`` ask for, and the start-up line
    that says how the swarm runs."""
    import time

    from agent.roster import SecurityFileError, SecurityFiles
    from protocol.signing import Sealer, Verifier

    if args.roster is not None and args.key is None:
        raise cli_error("--roster needs --key FILE: the peers would refuse this agent's unsigned messages")
    if args.roster is None and args.key is None:
        line = "OPEN swarm (no --roster): messages are neither signed nor verified; anyone who reaches the "
        return None, None, None, line + "network can publish as any node"
    files = SecurityFiles(
        Path(args.roster) if args.roster is not None else None, Path(args.key) if args.key else None
    )
    try:
        roster, key = files.load()
    except SecurityFileError as exc:
        raise cli_error(str(exc)) from exc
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
        raise cli_error(f"invalid node id {args.id!r}: use 1-32 of A-Z a-z 0-9 _ . -")
    key = SigningKey.generate()
    try:
        private_path, public_path = write_key_pair(args.out, args.id, key)
    except SecurityFileError as exc:
        raise cli_error(str(exc)) from exc
    print(f"wrote {private_path} (private, keep it on robot {args.id}) and {public_path}")
    print(f"key id {key.kid.hex()}; roster entry:\n")
    print(roster_toml({args.id: ([key.public_text], None)}), end="")
    return 0


def add_keygen(sub) -> None:
    p = sub.add_parser(
        "keygen",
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


def add_foxglove_option(p: argparse.ArgumentParser, what: str) -> None:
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
        raise cli_error(
            "give --connect EP (an agent's endpoint), --multicast or --zenoh-config FILE to find the swarm"
        )
    try:
        keys = SwarmKeys(args.swarm, args.prefix)
        if args.id is not None:
            keys.state(args.id)
        config = build_config(replace(options_from_args(args), listen=()))
    except (KeySchemeError, ZenohConfigError) as exc:
        raise cli_error(str(exc)) from exc
    session = open_session(config)
    try:
        if not wait_for_peers(session, args.timeout):
            raise cli_error(f"no peer reachable within {args.timeout:g} s")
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
