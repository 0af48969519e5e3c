"""One source of defaults: every `uwb-swarm` flag that sets a library field defaults to that field's."""

from __future__ import annotations

import argparse
import enum

from agent.cli import build_parser
from agent.core import AgentConfig
from agent.estimation import EstimatorConfig
from agent.tracker import FrameConfig
from agent.voting import VotingConfig

FIELDS = {
    "method": (EstimatorConfig, "method"),
    "sigma": (EstimatorConfig, "sigma"),
    "range_offset": (EstimatorConfig, "range_offset"),
    "loss": (EstimatorConfig, "loss"),
    "false_alarm": (EstimatorConfig, "false_alarm"),
    "period": (FrameConfig, "period_s"),
    "max_age": (FrameConfig, "max_age_s"),
    "repair": (FrameConfig, "repair"),
    "readmit_after": (VotingConfig, "readmit_after"),
    "hold_frames": (AgentConfig, "suspect_hold_frames"),
}
"""Flag destination -> the library field it sets."""

ON_PURPOSE = {
    ("*", "evidence"): "FrameConfig.evidence is None (a frame alone) for library callers; the commands "
    "accumulate evidence over frames unless told --evidence off",
    ("sim", "evidence"): "sim runs many agents in one process: per-frame estimation lets identical frames be "
    "shared, so that one process keeps up",
}
"""(command, flag destination) -> why its default differs from the library's."""


def _subcommands(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def _library_default(cls, name):
    value = getattr(cls(), name)
    return value.value if isinstance(value, enum.Enum) else value


def test_every_flag_that_sets_a_library_field_should_default_to_that_fields_default() -> None:
    checked = set()
    for command, parser in _subcommands(build_parser()):
        for action in parser._actions:
            if action.dest not in FIELDS:
                continue
            cls, name = FIELDS[action.dest]
            default = parser.get_default(action.dest)
            if default != _library_default(cls, name):
                assert (command, action.dest) in ON_PURPOSE, (command, action.dest, default)
                continue
            checked.add((command, action.dest))
    assert {"replay", "agent", "sim", "demo"} <= {c for c, _ in checked}
    assert {d for _, d in checked} == set(FIELDS)


def test_the_evidence_flag_should_differ_from_the_library_only_as_listed() -> None:
    for command, parser in _subcommands(build_parser()):
        if "evidence" not in {a.dest for a in parser._actions}:
            continue
        default = parser.get_default("evidence")
        expected = "off" if (command, "evidence") in ON_PURPOSE else "on"
        assert default == expected, command
    assert FrameConfig().evidence is None and ("*", "evidence") in ON_PURPOSE


def test_help_should_show_the_default_the_flag_has() -> None:
    for _, parser in _subcommands(build_parser()):
        for action in parser._actions:
            if action.dest in FIELDS and action.default is not None and "default " in (action.help or ""):
                shown = action.help.rsplit("default ", 1)[1].rstrip(")")
                value = action.default.value if isinstance(action.default, enum.Enum) else action.default
                assert shown.startswith(str(value)), (action.dest, action.help)
