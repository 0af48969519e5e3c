"""The ``uwb-swarm`` command line: one parser per subcommand, thin runners over the library.

The robot's commands (``replay`` here; ``agent``, ``query`` and ``keygen`` in :mod:`agent.agent_cli`) are
listed in :data:`COMMANDS`. Packages above the agent add theirs through the ``uwb_swarm.commands``
entry-point group: each entry point names a :class:`CommandSet`. The test harness registers the
simulation and evaluation commands so (:mod:`sim_harness.commands`); the agent never imports it.

Only the command being run has its parser built (:func:`build_parser`), so ``uwb-swarm --help`` loads no
numerical library. Known errors (bad input files, bad options) become one line on stderr and an exit
code (:func:`exit_code`); nothing here does estimation work itself.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from agent.argtypes import NodeHeights, node_heights, positive_float
from agent.errors import AgentError
from agent.threads import limit_blas_threads

log = logging.getLogger("uwb_swarm")

BUNDLED_LOG = "tiers-uwb-relloc-case4"
"""Folder of the bundled real recording (TIERS UWB dataset, case 4 test1, MIT licence)."""


def bundled_path(*parts: str) -> Path:
    """Path of a file shipped with the package (the bundled real recording)."""
    return Path(str(resources.files("sim_harness").joinpath("data", *parts)))


DEFAULT_EVIDENCE = "on"
"""Whether replay accumulates evidence over frames unless told otherwise."""


class CliError(AgentError):
    """A problem the user can fix, found by the command line: printed as one line, exit code 2."""


def _offset(value: str) -> float | str:
    from agent.estimation import AUTO

    if value == AUTO:
        return AUTO
    try:
        return float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected metres or 'auto', got {value!r}") from exc


def add_estimator_options(parser: argparse.ArgumentParser) -> None:
    """Options shared by every command that estimates frames; their defaults are those of
    :class:`agent.estimation.EstimatorConfig` and :class:`agent.tracker.FrameConfig`."""
    from agent.estimation import EstimatorConfig, Loss, Method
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
        "--antenna-heights",
        type=node_heights,
        default=NodeHeights(),
        metavar="NODE=M,...",
        help="antenna heights in metres of the modules that do not stand at the others' height (a tripod "
        "beside ground robots), e.g. 1=1.5,2=1.5; every range is projected onto the plane before "
        "estimation. Unlisted nodes are at 0 (default: all at one height)",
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


def estimator_config(args: argparse.Namespace):
    """The estimator configuration (:class:`agent.estimation.EstimatorConfig`) the shared options
    describe."""
    from agent.estimation import EstimatorConfig, Loss, Method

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
        antenna_heights=args.antenna_heights,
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
    config = frame_config(args)
    summary = ReplaySummary(str(source), nodes=rlog.ids, bad_rows=dict(rlog.bad), max_age_s=config.max_age_s)
    update, close = _progress("replay", not args.quiet and sys.stderr.isatty())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with FrameWriter(out) as writer:
            for record in replay(rlog, config, progress=update):
                writer.write(record)
                summary.add(record)
    finally:
        close()
    summary.look_at_rate(rlog.measurements)
    print(summary.format())
    print(f"wrote {summary.frames} frames to {out}")
    return 0


def add_replay(sub) -> None:
    p = sub.add_parser(
        "replay",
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


# ----------------------------------------------------------------------------------------------- main


@dataclass(frozen=True)
class Command:
    """One subcommand: its name, its line in ``uwb-swarm --help``, and where its parser is declared."""

    name: str
    help: str
    add: str
    """``module:function``; the function takes the subparsers object and adds the command's parser (named
    :attr:`name`, without ``help=``: it is taken from here) with its runner as the ``run`` default."""

    def declare(self, sub) -> None:
        """Add this command's full parser to ``sub``."""
        module, _, function = self.add.partition(":")
        getattr(importlib.import_module(module), function)(_WithHelp(sub, self.help))


class _WithHelp:
    """A subparsers object whose ``add_parser`` gives the command's help line from its :class:`Command`."""

    def __init__(self, sub, help: str) -> None:
        self._sub, self._help = sub, help

    def add_parser(self, name: str, **kwargs):
        kwargs.setdefault("help", self._help)
        return self._sub.add_parser(name, **kwargs)


@dataclass(frozen=True)
class CommandSet:
    """What a package adds to ``uwb-swarm`` through the ``uwb_swarm.commands`` entry-point group: its
    commands, and the exit code of each of its error classes (one line on stderr, as for the agent's)."""

    commands: tuple[Command, ...]
    exit_codes: Mapping[type[BaseException], int] = field(default_factory=dict)


COMMANDS = CommandSet(
    (
        Command("replay", "estimate frames over a recorded range log", "agent.cli:add_replay"),
        Command("agent", "run one robot's agent until SIGINT/SIGTERM", "agent.agent_cli:add_agent"),
        Command("query", "ask running agents for their state", "agent.agent_cli:add_query"),
        Command("keygen", "make a robot's Ed25519 key pair for a signed swarm", "agent.agent_cli:add_keygen"),
    ),
)
"""The robot's own commands."""

COMMANDS_GROUP = "uwb_swarm.commands"
"""Entry-point group of the :class:`CommandSet` objects of other packages."""


def command_sets() -> tuple[CommandSet, ...]:
    """The agent's commands, then those of every installed package that registers some."""
    from importlib.metadata import entry_points

    sets = [COMMANDS]
    for entry in sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name):
        try:
            sets.append(entry.load())
        except ImportError as exc:  # a package that is not fully installed offers no commands
            log.debug("commands of %s not loaded: %s", entry.value, exc)
    return tuple(sets)


def _command_name(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` runs: its first word that is not an option (None: no command given)."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word
    return None


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``uwb-swarm`` parser. Given ``argv``, only the command it runs gets its full parser (the others
    are listed with their help line), so that parsing imports only what that command needs; without, every
    command's parser is built."""
    parser = argparse.ArgumentParser(
        prog="uwb-swarm",
        description="Infrastructure-free UWB relative localization for robot swarms, with detection and "
        "exclusion of nodes whose ranging has gone wrong.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    commands = [c for s in command_sets() for c in s.commands]
    wanted = _command_name(argv) if argv is not None else None
    full = argv is None
    for command in commands:
        if full or command.name == wanted:
            command.declare(sub)
        else:
            sub.add_parser(command.name, help=command.help)
    return parser


def known_errors() -> dict[type[BaseException], int]:
    """The exit code of each known error of the packages below the command line: a problem the user can
    fix (a bad option, file, configuration or message), printed as one line.

    - 2: :class:`CliError` and every :class:`agent.errors.AgentError`;
      :class:`agent.estimation.EstimationError`; :class:`protocol.errors.ProtocolError` (with
      :class:`protocol.errors.KeySchemeError` and :class:`protocol.logs.LogError`);
      :class:`firmware.twr.FirmwareError`.

    Packages that add commands add their errors (:attr:`CommandSet.exit_codes`; the harness's
    :class:`sim_harness.errors.HarnessError` is 2). Other exit codes: 0 done, 1 a command that ran and
    found nothing (``query`` with no answer), 130 interrupted (SIGINT); an unknown error is not caught.
    """
    from agent.estimation.errors import EstimationError  # imported once a command has run
    from firmware.twr import FirmwareError
    from protocol.errors import ProtocolError

    return {AgentError: 2, CliError: 2, EstimationError: 2, ProtocolError: 2, FirmwareError: 2}


def exit_code(exc: BaseException, sets: Sequence[CommandSet] = ()) -> int | None:
    """The exit code of a known error (its most specific class that has one), None for an unknown one."""
    table = known_errors()
    for s in sets:
        table.update(s.exit_codes)
    for cls in type(exc).__mro__:
        if cls in table:
            return table[cls]
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    limit_blas_threads()
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        code = exit_code(exc, command_sets())
        if code is None:
            raise
        print(f"uwb-swarm {args.command}: {exc}", file=sys.stderr)
        return code


if __name__ == "__main__":
    sys.exit(main())
