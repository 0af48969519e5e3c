"""The test harness's ``uwb-swarm`` subcommands, as the ``uwb_swarm.commands`` entry point lists them.

``pyproject.toml`` names :data:`COMMANDS` under ``[project.entry-points."uwb_swarm.commands"]``;
:func:`agent.cli.command_sets` loads it. Importing this module is cheap: each command's parser and runner
are imported only when that command runs.
"""

from __future__ import annotations

from agent.cli import Command, CommandSet
from sim_harness.errors import HarnessError

COMMANDS = CommandSet(
    (
        Command(
            "simulate",
            "simulate a named scenario and write its range log, truth and labels",
            "sim_harness.cli:add_simulate",
        ),
        Command(
            "score", "score estimated frames against a simulated or recorded run", "sim_harness.cli:add_score"
        ),
        Command("report", "write figures comparing methods on one run", "sim_harness.report:add_report"),
        Command(
            "experiment",
            "reproduce the paper's evaluation in simulation",
            "sim_harness.cli:add_experiment",
        ),
        Command("bench", "benchmarks that print a table", "sim_harness.cli:add_bench"),
        Command(
            "sim",
            "N in-process agents over Zenoh on loopback, fed by one simulated world",
            "sim_harness.cli:add_sim",
        ),
        Command(
            "demo",
            "8 agents, the paper-like scenario, 30 s: decisions as they happen, score and figures",
            "sim_harness.cli:add_demo",
        ),
    ),
    exit_codes={HarnessError: 2},
)
"""The harness's commands; its errors exit with code 2."""
