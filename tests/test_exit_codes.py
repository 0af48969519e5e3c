"""The command line turns each package's known errors into one line and an exit code, in one place."""

from __future__ import annotations

import pytest

from agent.cli import CliError, command_sets, exit_code, main
from agent.errors import AgentError
from agent.estimation import EstimationError
from agent.sources import SourceError
from firmware.twr import FirmwareError
from protocol.errors import KeySchemeError, ProtocolError
from protocol.logs import LogError
from sim_harness.errors import HarnessError
from sim_harness.report import ReportError
from sim_harness.scenarios import ScenarioError


@pytest.mark.parametrize(
    "error",
    [
        CliError("x"),
        SourceError("x"),
        AgentError("x"),
        EstimationError("x"),
        KeySchemeError("x"),
        LogError("x"),
        FirmwareError("x"),
    ],
)
def test_known_errors_of_the_packages_below_the_command_line_should_exit_with_2(error) -> None:
    assert exit_code(error) == 2


@pytest.mark.parametrize("error", [HarnessError("x"), ReportError("x"), ScenarioError("x")])
def test_the_harness_errors_should_exit_with_2_through_its_command_set(error) -> None:
    assert exit_code(error) is None  # the agent alone does not know them
    assert exit_code(error, command_sets()) == 2


def test_an_unknown_error_should_not_be_mapped() -> None:
    assert exit_code(RuntimeError("x"), command_sets()) is None


def test_every_error_should_subclass_its_package_root() -> None:
    from agent.config_file import ConfigFileError
    from agent.core import AgentConfigError
    from agent.node import AgentRunError
    from sim_harness.experiment import ExperimentError
    from sim_harness.score import ScoreError
    from sim_harness.swarm import SwarmError
    from sim_harness.world import WorldError

    for cls in (CliError, SourceError, ConfigFileError, AgentConfigError, AgentRunError):
        assert issubclass(cls, AgentError)
    for cls in (ReportError, ExperimentError, ScoreError, SwarmError, WorldError, ScenarioError):
        assert issubclass(cls, HarnessError)
    for cls in (KeySchemeError, LogError):
        assert issubclass(cls, ProtocolError) and issubclass(cls, ValueError)
    assert str(LogError("ranges.csv: empty")) == "ranges.csv: empty" and LogError("x").reason is None
    assert issubclass(SourceError, ValueError) and issubclass(ScenarioError, ValueError)


def test_a_harness_command_that_fails_should_print_one_line_and_exit_with_2(tmp_path, capsys) -> None:
    code = main(["report", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uwb-swarm report: ")


def test_an_agent_command_that_fails_should_print_one_line_and_exit_with_2(tmp_path, capsys) -> None:
    assert main(["keygen", "--id", "bad id!", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uwb-swarm keygen: ")
