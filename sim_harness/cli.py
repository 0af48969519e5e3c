"""The test harness's subcommands of ``uwb-swarm``: ``simulate``, ``score``, ``experiment``, ``bench``,
``sim`` and ``demo`` (``report`` is declared in :mod:`sim_harness.report`).

:mod:`sim_harness.commands` lists them for the ``uwb_swarm.commands`` entry point; :mod:`agent.cli` builds
a command's parser from here only when that command runs. The runners are thin: they build scenarios and
configurations, run :class:`sim_harness.swarm.Swarm`, :class:`sim_harness.swarm_processes.ProcessSwarm`
(``sim --processes K``) or :class:`sim_harness.log_swarm.LogSwarm` (``sim --source replay:FILE``), and
print.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import sys
from dataclasses import replace
from pathlib import Path

from agent.agent_cli import (
    add_agent_options,
    add_foxglove_option,
    agent_config,
    cli_error,
    close_recorder,
    open_recorder,
    stop_event,
)
from agent.argtypes import non_negative_int, positive_float, positive_int
from agent.cli import BUNDLED_LOG, bundled_path
from sim_harness import experiment


def _scenario(name: str, duration: float | None = None):
    from sim_harness.scenarios import ScenarioError, get_scenario

    try:
        scenario = get_scenario(name)
    except ScenarioError as exc:
        raise cli_error(str(exc)) from exc
    if duration is not None:
        scenario = replace(scenario, duration_s=duration)
    return scenario


# ------------------------------------------------------------------------------------------- simulate


def run_simulate(args: argparse.Namespace) -> int:
    from sim_harness.scenarios import get_scenario
    from sim_harness.simulate import simulate, write_run

    try:
        scenario = get_scenario(args.scenario)
    except (KeyError, ValueError) as exc:
        raise cli_error(str(exc.args[0] if exc.args else exc)) from exc
    if args.duration is not None:
        import dataclasses

        scenario = dataclasses.replace(scenario, duration_s=args.duration)
    result = simulate(scenario, args.seed)
    files = write_run(result, Path(args.out))
    print(f"scenario {scenario.name} (seed {args.seed}): wrote {files.directory}")
    return 0


def add_simulate(sub) -> None:
    p = sub.add_parser(
        "simulate",
        description="Simulate robots in an arena ranging over a DW1000-style radio model with injected "
        "faults, and write ranges.csv, truth.csv, labels.csv (docs/formats.md) plus observability.csv, "
        "links.csv and meta.json to DIR.",
    )
    p.add_argument("--scenario", default="paper-like", help="scenario name (default paper-like)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--duration", type=positive_float, default=None, help="override the scenario's duration (s)"
    )
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(run=run_simulate)


# ---------------------------------------------------------------------------------------------- score


def run_score(args: argparse.Namespace) -> int:
    import json

    from protocol.logs import LogError
    from sim_harness.score import ScoreError, format_table, score_run
    from sim_harness.simulate import LINKS_FILE, read_links

    run_dir = Path(args.dir)
    bad_links = None
    if (run_dir / LINKS_FILE).exists():  # simulated runs record their true bad links (NLOS and faults)
        bad_links = read_links(run_dir / LINKS_FILE).at
    try:
        score = score_run(run_dir, Path(args.frames), sigma=args.sigma, bad_links=bad_links)
    except (LogError, ScoreError, FileNotFoundError) as exc:
        raise cli_error(str(exc)) from exc
    if args.json:
        print(json.dumps(score.to_dict(), indent=2))
    else:
        print(format_table(score))
    return 0


def add_score(sub) -> None:
    p = sub.add_parser(
        "score",
        description="Score frames.jsonl against DIR/truth.csv and DIR/labels.csv: the paper's classes on "
        "fault frames, false alarms, detection latency, honest nodes' position error after rigid alignment "
        "(and over the Cramer-Rao bound), ROC AUC, and detection by observability of the fault.",
    )
    p.add_argument("dir", help="run directory with truth.csv and labels.csv")
    p.add_argument("frames", help="frames.jsonl to score")
    p.add_argument(
        "--sigma", type=positive_float, default=None, help="range noise for the CRB (default meta.json)"
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(run=run_score)


# ---------------------------------------------------------------------------------------------- bench


def run_bench(args: argparse.Namespace) -> int:
    if getattr(args, "source", None) and args.what != "processes":
        raise cli_error(f"--source is an option of bench processes, not of bench {args.what}")
    if args.what == "codec":
        from sim_harness import bench_codec

        return bench_codec.main(args)
    if args.what == "swarm":
        from sim_harness import bench_swarm

        return bench_swarm.main(args)
    if args.what == "soak":
        from sim_harness import bench_soak

        return bench_soak.main(args)
    if args.what == "processes":
        from sim_harness import bench_processes

        return bench_processes.main(args)
    if args.what == "replay":
        from sim_harness import bench_replay

        return bench_replay.main(args)
    from sim_harness import bench

    return bench.main(args)


def add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        description="estimation: median per-frame time per method for N = 4..64 nodes, and the speed-up "
        "over a straightforward implementation (Python loops over layouts, scipy least squares with numeric "
        "derivatives) measured in the same run. swarm: N = 8, 16, 32 agents over Zenoh on loopback, in "
        "one and in two processes (frame compute, frames missed, CPU, decision latency, traffic), and for"
        " 8 and 16 as uwb-swarm agent processes, one per robot, fed by one replayed log (per-agent CPU, "
        "memory and frame-time percentiles); each run lasts at least 300 frame periods. codec: encode and"
        " decode time and size of every message, and of signed envelopes. soak: a signed swarm of 8 "
        "agents (--sizes N) for 30 minutes (--frames F periods): memory, tasks, file descriptors and "
        "missed frames. processes: one uwb-swarm agent process per robot (8, --sizes N) for 60 s "
        "(--frames F periods) in the nominal and paper-like scenarios, each process simulating the world "
        "or all playing one simulated log (--source): honest nodes excluded, faults agreed, frames "
        "missed, frame time, CPU (per agent, in all, per frame) and memory per agent. replay: a simulated"
        " paper-like log (16 nodes, --sizes N; 600 frames, --frames F) replayed by `uwb-swarm replay` as "
        "a whole process and in process, against a plain implementation of the paper's multilateration "
        "over the same log (latest range per pair each frame, every base pair's layout, Procrustes "
        "alignment, average), medians of 3 alternating runs.",
    )
    p.add_argument(
        "what",
        nargs="?",
        default="estimation",
        choices=["estimation", "swarm", "codec", "soak", "processes", "replay"],
        help="what to benchmark",
    )
    p.add_argument("--sizes", default="4,8,16,32,64", help="comma-separated node counts")
    p.add_argument(
        "--frames",
        type=int,
        default=30,
        help="estimation: frames per size and method (default 30); swarm: frame periods per run "
        "(at least 300); processes: frame periods per run (default 600, at least 100); replay: frames of "
        "the simulated log (default 600, at least 10)",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="estimation: print where a tracking frame (evidence over frames on) spends its time, per stage "
        "(fit, node tests, link tests, evidence, bookkeeping) under cProfile, then quiet frames' stages by "
        "the wall clock (estimate, frame evidence, detector, rest), instead of the timing table",
    )
    p.add_argument(
        "--source",
        choices=["sim", "replay", "both"],
        default=None,
        help="processes: where the agent processes' ranges come from: sim (each process simulates the "
        "world), replay (the scenario simulated once and played by every process from one wall-clock "
        "origin, as robots take ranges from their radios) or both (default)",
    )
    p.add_argument(
        "--outputs",
        choices=["ros2", "foxglove", "ros2+foxglove"],
        default=None,
        help="swarm: run 8 and 16 agents in one process without and with these outputs on, alternating, each "
        "read by a consumer (a Zenoh subscriber of the ROS 2 topics, a Foxglove WebSocket client)",
    )
    p.set_defaults(run=run_bench)


# ------------------------------------------------------------------------------------------- experiment


DEFAULT_OUT = "experiment-paper"


def run_experiment(args: argparse.Namespace) -> int:
    """Runner of ``uwb-swarm experiment``."""
    if args.what == "stress":
        from sim_harness import stress  # the stress matrix and the evidence study load only when run

        return stress.run_cli(args)
    if args.what == "evidence":
        from sim_harness import evidence_study

        out = args.out if args.out != DEFAULT_OUT else "experiment-evidence"
        argv = [str(out), "--seeds", str(args.seed)] if args.seed else [str(out)]
        if args.duration is not None:
            argv += ["--duration", str(args.duration)]
        if args.quick:
            argv += ["--duration", "15", "--sweep-repetitions", "1", "--scenarios", "paper-like"]
        return evidence_study.main(argv)
    result = experiment.run_paper_experiment(
        args.out,
        seed=args.seed,
        duration_s=args.duration,
        progress=not args.quiet,
        quick=args.quick,
        sigma_auto=args.sigma_auto,
    )
    print(result.table)
    print()
    print(
        f"wrote {len(result.figures)} figures, {result.summary_json.name} and {result.summary_md.name} to "
        f"{result.out_dir} in {result.elapsed_s:.1f} s"
    )
    return 0


def add_experiment(sub) -> None:
    """Add the ``experiment`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "experiment",
        description="paper: simulate the paper-like scenario, replay it with mlat, mlat+refine and gd, score "
        "each, write the report figures, a sweep of detection against fault bias (detection_vs_bias.png), "
        "summary.json and summary.md, and print our confusion matrix and errors beside the paper's.",
    )
    p.add_argument(
        "what",
        choices=["paper", "evidence", "stress"],
        help="paper: the paper's comparison; evidence: one-frame detection against evidence accumulated "
        "over frames on several scenarios, with detection against bias/sigma (detection_vs_bias.png); "
        "stress: the detection stress matrix (both simulators, fault sizes, onsets, NLOS models, offsets, "
        "swarm sizes; worst cell first; stress.csv, stress.json, stress.md, stress.png)",
    )
    p.add_argument(
        "--out",
        default=DEFAULT_OUT,
        help="output directory (default experiment-paper, experiment-evidence or experiment-stress)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--duration",
        type=positive_float,
        default=None,
        help="length of the main run, s (default 60); stress: of each run (default 40, 20 with --quick)",
    )
    p.add_argument("--quick", action="store_true", help="a short run and a small sweep (smoke test)")
    p.add_argument(
        "--sigma-auto",
        action="store_true",
        help="estimate the range noise per frame instead of giving the scenario's 0.07 m",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    stress = p.add_argument_group("stress")
    stress.add_argument(
        "--processes", type=positive_int, default=2, help="worker processes for the cells (default 2)"
    )
    stress.add_argument(
        "--cells", default=None, metavar="REGEX", help="run only the cells whose name matches REGEX"
    )
    stress.add_argument(
        "--seeds", type=positive_int, default=None, help="runs per cell (default 3, 2 with --quick)"
    )
    stress.add_argument(
        "--keep-runs", action="store_true", help="also write every run directory and its frames under runs/"
    )
    p.set_defaults(run=run_experiment)


# -------------------------------------------------------------------------------------------- sim, demo


def run_sim(args: argparse.Namespace) -> int:
    return asyncio.run(_sim_main(args, demo=False))


def run_demo(args: argparse.Namespace) -> int:
    return asyncio.run(_sim_main(args, demo=True))


async def _sim_main(args: argparse.Namespace, *, demo: bool) -> int:
    if getattr(args, "source", "sim") != "sim":
        return await _log_sim_main(args)
    from sim_harness.scenarios import ScenarioError
    from sim_harness.swarm import LiveTable, Swarm, SwarmError, format_decision, scenario_for_agents
    from sim_harness.swarm_processes import ProcessSwarm

    scenario = scenario_for_agents(_scenario(args.scenario, args.duration), args.agents)
    n_agents = args.agents or scenario.n_nodes
    agent_ids = scenario.ids[:n_agents]
    config = agent_config(args, scenario.sigma)
    processes = args.processes
    if processes > n_agents:
        raise cli_error(
            f"--processes {processes} is more than the {n_agents} agents (one agent per process at most)"
        )
    workers = args.estimate_workers
    if workers < 0 or (workers and processes > 1):
        raise cli_error(f"--estimate-workers must be >= 0 and works with --processes 1, got {workers}")
    record = getattr(args, "record", None)
    if record and processes > 1:
        raise cli_error("--record works with --processes 1 (the agents of one process are recorded)")
    table = LiveTable(sys.stdout)
    out = Path(args.out)
    swarm: Swarm | ProcessSwarm | None = None

    def on_decision(decision) -> None:
        if swarm is not None and decision.agent == swarm.reference:
            print(format_decision(swarm, decision), flush=True)
            table.forget()

    from sim_harness.swarm_outputs import OutputSpec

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
    recorder = open_recorder(record)
    try:
        if processes > 1:
            swarm = ProcessSwarm(scenario, args.seed, processes=processes, **common)
        else:
            swarm = Swarm(scenario, args.seed, estimate_workers=workers, recorder=recorder, **common)
    except (ScenarioError, SwarmError) as exc:
        close_recorder(recorder)
        raise cli_error(str(exc)) from exc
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
    stop = stop_event()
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
        raise cli_error(str(exc)) from exc
    finally:
        close_recorder(recorder)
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
    _print_counters(counters)
    if not _print_score(run_dir, frames):
        return 0
    if demo:
        _figures(run_dir, frames, Path(args.out))
    return 0


def _print_counters(counters) -> None:
    """The frames missed and the messages rejected by all agents of a run."""
    missed = sum(c.get("frames.missed", 0) for c in counters.values())
    rejected = sum(v for c in counters.values() for k, v in c.items() if k.startswith("invalid."))
    print(f"frames missed (all agents): {missed}; rejected messages: {rejected}")


def _print_score(run_dir, frames) -> bool:
    """Score a run's frames and print the table; False when the run cannot be scored (reported, not fatal:
    a run may be too short)."""
    from sim_harness.score import format_table, score_run

    try:
        score = score_run(run_dir, frames)
    except Exception as exc:
        print(f"cannot score the run: {exc}")
        return False
    print(format_table(score))
    print(f"re-score with: uwb-swarm score {run_dir} {frames}")
    return True


async def _log_sim_main(args: argparse.Namespace) -> int:
    """``sim --source replay:FILE``: one agent per node of a recorded log."""
    from protocol.logs import LogError, natural_key
    from sim_harness.log_swarm import LogSwarm, run_log_swarm, summary_lines
    from sim_harness.swarm import SwarmError

    if not args.source.startswith("replay:"):
        raise cli_error(f"unknown source {args.source!r}: use sim or replay:FILE")
    path = args.source.removeprefix("replay:") or str(bundled_path(BUNDLED_LOG, "test1"))
    for flag, bad in (
        ("--processes", args.processes != 1),
        ("--estimate-workers", args.estimate_workers != 0),
        ("--agents", args.agents is not None),
    ):
        if bad:
            raise cli_error(
                f"{flag} does not apply to --source replay: (one agent per node of the log here)"
            )
    config = agent_config(args)
    recorder = open_recorder(args.record)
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
            raise cli_error(str(exc)) from exc
        print(
            f"sim: {len(swarm.ids)} agents over the log {path} ({len(swarm.rows)} ranges, "
            f"{swarm.t_last - swarm.t0:.1f} s at speed {swarm.speed:g}), over Zenoh on loopback; "
            f"swarm record from agent {swarm.reference}",
            flush=True,
        )
        stop = stop_event()
        try:
            async with swarm:
                if not await run_log_swarm(swarm, stop):
                    print("interrupted: writing what was recorded", flush=True)
                counters = swarm.agent_counters()
        except SwarmError as exc:
            raise cli_error(str(exc)) from exc
    finally:
        close_recorder(recorder)
    run_dir = swarm.write(Path(args.out), sigma=args.sigma)
    frames = run_dir / "frames.jsonl"
    print(f"wrote {run_dir} (ranges.csv, meta.json, frames.jsonl{', truth.csv' if swarm.truth else ''})")
    for line in summary_lines(swarm):
        print(line)
    _print_counters(counters)
    if swarm.truth is None:
        print("the log has no ground truth: frames written, not scored")
        return 0
    _print_score(run_dir, frames)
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
    add_foxglove_option(p, "the reference agent's view, with the true positions,")
    add_agent_options(p)
    # In one process the agents share one interpreter: per-frame estimation lets identical frames be
    # computed once (sim_harness.shared_estimates.SharedEstimates) and keeps 10 Hz; evidence accumulated over
    # frames is computed by every agent on its own and cannot keep up with many agents on a small machine.
    p.set_defaults(evidence="off")


def add_sim(sub) -> None:
    p = sub.add_parser(
        "sim",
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
        description="The paper-like scenario with 8 agents for 30 s: prints the swarm's decisions as they "
        "happen and the score at the end, and writes the run and its figures to --out. Every agent "
        "accumulates evidence over frames (--evidence on), the detector that catches faults a single "
        "frame cannot see; that costs more than one Python process has for 8 agents, so by default the "
        f"agents run in {DEMO_PROCESSES} worker process(es) of 8/{DEMO_PROCESSES} agents each "
        "(--processes 1 --evidence off: all in this process, each frame judged alone).",
    )
    _add_sim_options(p, scenario="paper-like", duration=30.0, out="out/demo")
    p.set_defaults(run=run_demo, evidence="on", processes=DEMO_PROCESSES)


