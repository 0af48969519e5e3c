"""The ``uwb-swarm`` command line: one parser per subcommand, thin runners over the library.

Known errors (bad input files, bad options) become one line on stderr and exit code 2; nothing here
does estimation work itself.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence
from importlib import resources
from pathlib import Path

from agent.argtypes import non_negative_int, positive_float
from agent.estimation import AUTO, EstimationError, EstimatorConfig, Loss, Method

log = logging.getLogger("uwb_swarm")

BUNDLED_LOG = "tiers-uwb-relloc-case4"
"""Folder of the bundled real recording (TIERS UWB dataset, case 4 test1, MIT licence)."""


def bundled_path(*parts: str) -> Path:
    """Path of a file shipped with the package (the bundled real recording)."""
    return Path(str(resources.files("sim_harness").joinpath("data", *parts)))


DEFAULT_EVIDENCE = "on"
"""Whether replay accumulates evidence over frames unless told otherwise."""


class CliError(Exception):
    """A problem the user can fix: printed as one line, exit code 2."""


def _offset(value: str) -> float | str:
    if value == AUTO:
        return AUTO
    try:
        return float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected metres or 'auto', got {value!r}") from exc


def add_estimator_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that estimates frames; their defaults are those of
    :class:`agent.estimation.EstimatorConfig` and :class:`agent.tracker.FrameConfig`."""
    from agent.tracker import FrameConfig

    est, frame = EstimatorConfig(), FrameConfig()
    group = parser.add_argument_group("estimation")
    group.add_argument(
        "--method",
        choices=[m.value for m in Method],
        default=est.method.value,
        help="mlat: the paper's multilateration and dispersion test; mlat+refine: least squares with a "
        "per-node bias test; glrt: that test alone, without telling a node from a few bad links; gd: the "
        f"paper's gradient-descent baseline (default {est.method.value})",
    )
    group.add_argument(
        "--period",
        type=positive_float,
        default=frame.period_s,
        help=f"frame period in seconds (default {frame.period_s})",
    )
    group.add_argument(
        "--max-age",
        type=positive_float,
        default=frame.max_age_s,
        help=f"use a pair's latest range while it is at most this old, seconds (default {frame.max_age_s})",
    )
    group.add_argument(
        "--sigma",
        type=positive_float,
        default=est.sigma,
        help="range noise standard deviation in metres (default: estimated from the data)",
    )
    group.add_argument(
        "--range-offset",
        type=_offset,
        default=est.range_offset,
        help="common range offset in metres subtracted from every range, or 'auto' to estimate it with the "
        f"positions (uncalibrated antenna delays read long on every pair); default {est.range_offset}",
    )
    group.add_argument(
        "--loss",
        choices=[x.value for x in Loss],
        default=est.loss.value,
        help=f"robust loss of the final refinement (default {est.loss.value})",
    )
    group.add_argument(
        "--evidence",
        choices=["on", "off"],
        default=DEFAULT_EVIDENCE,
        help="on: accumulate evidence over frames (a node whose links all step by one bias at once, or "
        "that reads long or short on all its links, is alarmed; catches faults one frame cannot see); "
        f"off: every frame decides alone (default {DEFAULT_EVIDENCE})",
    )
    group.add_argument(
        "--repair",
        action="store_true",
        help="with --evidence on: keep alarmed nodes localised with their ranges corrected by the "
        "estimated bias instead of dropping their ranges",
    )
    group.add_argument(
        "--false-alarm",
        type=positive_float,
        default=est.false_alarm,
        help=f"per-frame false-exclusion probability of the node-bias test (default {est.false_alarm})",
    )


def estimator_config(args: argparse.Namespace) -> EstimatorConfig:
    """The estimator configuration the shared options describe."""
    return EstimatorConfig(
        method=Method(args.method),
        sigma=args.sigma,
        range_offset=args.range_offset,
        loss=Loss(args.loss),
        false_alarm=args.false_alarm,
    )


def frame_config(args: argparse.Namespace):
    """Frame timing and estimator configuration from the shared options."""
    from agent.estimation.temporal import EvidenceConfig
    from agent.tracker import FrameConfig

    return FrameConfig(
        period_s=args.period,
        max_age_s=args.max_age,
        estimator=estimator_config(args),
        evidence=EvidenceConfig() if args.evidence == "on" else None,
        repair=bool(args.repair),
    )


def default_frame_config():
    """The frame configuration ``uwb-swarm replay`` uses when given no estimation options."""
    parser = argparse.ArgumentParser(add_help=False)
    add_estimator_options(parser)
    return frame_config(parser.parse_args([]))


# ----------------------------------------------------------------------------------------------- replay


def _progress(total_label: str, enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=0, unit="frame", desc=total_label, leave=False, file=sys.stderr)

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh() if done % 50 == 0 or done == total else None

    return update, bar.close


def run_replay(args: argparse.Namespace) -> int:
    from agent.replay import ReplaySummary, replay
    from protocol.logs import FrameWriter, LogError, read_ranges

    source = Path(args.input) if args.input else bundled_path(BUNDLED_LOG, "test1")
    try:
        rlog = read_ranges(source, topic_pattern=args.topic) if args.topic else read_ranges(source)
    except LogError as exc:
        raise CliError(str(exc)) from exc
    summary = ReplaySummary(str(source), nodes=rlog.ids, bad_rows=dict(rlog.bad))
    update, close = _progress("replay", not args.quiet and sys.stderr.isatty())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with FrameWriter(out) as writer:
            for record in replay(rlog, frame_config(args), progress=update):
                writer.write(record)
                summary.add(record)
    finally:
        close()
    print(summary.format())
    print(f"wrote {summary.frames} frames to {out}")
    return 0


def add_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
        help="estimate frames over a recorded range log",
        description="Replay a range log (CSV per docs/formats.md, or a ROS 2 bag directory whose "
        "sensor_msgs/Range "
        "topics carry pairwise ranges) and write one estimate per frame as JSON lines. Without INPUT, the "
        "bundled real recording (8 static TurtleBots, TIERS dataset) is replayed.",
    )
    p.add_argument("input", nargs="?", help="ranges.csv, a ROS 2 bag directory or .db3 file")
    p.add_argument("--out", default="frames.jsonl", help="output JSON-lines file (default frames.jsonl)")
    p.add_argument(
        "--topic",
        default=None,
        help="regular expression with named groups src and dst selecting range topics in a bag "
        r"(default ^/uwb/tof/n_(?P<src>[^/]+)/n_(?P<dst>[^/]+)/distance$)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_estimator_options(p)
    p.set_defaults(run=run_replay)


# ------------------------------------------------------------------------------------------- simulate


def run_simulate(args: argparse.Namespace) -> int:
    from sim_harness.scenarios import get_scenario
    from sim_harness.simulate import simulate, write_run

    try:
        scenario = get_scenario(args.scenario)
    except (KeyError, ValueError) as exc:
        raise CliError(str(exc.args[0] if exc.args else exc)) from exc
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
        help="simulate a named scenario and write its range log, truth and labels",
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
        raise CliError(str(exc)) from exc
    if args.json:
        print(json.dumps(score.to_dict(), indent=2))
    else:
        print(format_table(score))
    return 0


def add_score(sub) -> None:
    p = sub.add_parser(
        "score",
        help="score estimated frames against a simulated or recorded run",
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
    if args.what == "codec":
        from agent import bench_codec

        return bench_codec.main(args)
    if args.what == "swarm":
        from agent import bench_swarm

        return bench_swarm.main(args)
    if args.what == "soak":
        from agent import bench_soak

        return bench_soak.main(args)
    if args.what == "processes":
        from agent import bench_processes

        return bench_processes.main(args)
    from agent import bench

    return bench.main(args)


def add_bench(sub) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks that print a table",
        description="estimation: median per-frame time per method for N = 4..64 nodes, and the speed-up over "
        "a straightforward implementation (Python loops over layouts, scipy least squares with numeric "
        "derivatives) measured in the same run. swarm: N = 8, 16, 32 agents over Zenoh on loopback, in one "
        "and in two processes (frame compute, frames missed, CPU, decision latency, traffic); each run lasts "
        "at least 300 frame periods. codec: encode and decode time and size of every message, and of signed "
        "envelopes. soak: a signed swarm of 8 agents (--sizes N) for 30 minutes (--frames F periods): "
        "memory, tasks, file descriptors and missed frames. processes: one uwb-swarm agent process per robot "
        "(8, --sizes N) for 60 s (--frames F periods) in the nominal and paper-like scenarios: honest nodes "
        "excluded, faults agreed, frames missed, frame time, CPU and memory per agent.",
    )
    p.add_argument(
        "what",
        nargs="?",
        default="estimation",
        choices=["estimation", "swarm", "codec", "soak", "processes"],
        help="what to benchmark",
    )
    p.add_argument("--sizes", default="4,8,16,32,64", help="comma-separated node counts")
    p.add_argument(
        "--frames",
        type=int,
        default=30,
        help="estimation: frames per size and method (default 30); swarm: frame periods per run "
        "(at least 300)",
    )
    p.add_argument(
        "--profile",
        action="store_true",
        help="estimation: print where a tracking frame (evidence over frames on) spends its time, per stage "
        "(fit, node tests, link tests, evidence, bookkeeping), instead of the timing table",
    )
    p.add_argument(
        "--outputs",
        choices=["ros2", "foxglove", "ros2+foxglove"],
        default=None,
        help="swarm: run 8 and 16 agents in one process without and with these outputs on, alternating, each "
        "read by a consumer (a Zenoh subscriber of the ROS 2 topics, a Foxglove WebSocket client)",
    )
    p.set_defaults(run=run_bench)


# ----------------------------------------------------------------------------------------------- main


def add_report(sub) -> None:
    from sim_harness.report import add_report as add

    add(sub)


def add_experiment(sub) -> None:
    from sim_harness.experiment import add_experiment as add

    add(sub)


from agent.agent_cli import add_agent, add_demo, add_keygen, add_query, add_sim  # noqa: E402 (the agents')

COMMANDS: tuple[Callable, ...] = (
    add_replay,
    add_simulate,
    add_score,
    add_report,
    add_experiment,
    add_bench,
    add_agent,
    add_sim,
    add_query,
    add_demo,
    add_keygen,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uwb-swarm",
        description="Infrastructure-free UWB relative localization for robot swarms, with detection and "
        "exclusion of nodes whose ranging has gone wrong.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in COMMANDS:
        add(sub)
    return parser


def limit_blas_threads() -> None:
    """Run BLAS on one thread (``UWB_SWARM_BLAS_THREADS`` overrides).

    Every matrix of a frame is small (a few hundred rows at most); a multi-threaded BLAS spends more on
    waking threads than on arithmetic and, with one agent per core, competes with the other agents.
    """
    import os

    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=int(os.environ.get("UWB_SWARM_BLAS_THREADS", "1")), user_api="blas")


def main(argv: Sequence[str] | None = None) -> int:
    limit_blas_threads()
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    try:
        return int(args.run(args) or 0)
    except (CliError, EstimationError) as exc:
        print(f"uwb-swarm {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
