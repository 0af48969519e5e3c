"""``uwb-swarm agent --config robot.toml``: every agent option from one TOML file, flags over the file over
the defaults, unknown keys and bad values named with the file, ``--print-config`` read back unchanged, and
the shipped example configuration."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

import pytest

from agent.argtypes import node_heights, positive_float
from agent.cli import main
from agent.config_file import (
    ConfigFileError,
    apply_config,
    format_config,
    make_configurable,
    options_of,
    read_config,
)

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def printed_config(capsys, *argv: str) -> str:
    assert main(["agent", *argv, "--print-config"]) == 0
    return capsys.readouterr().out


def effective(capsys, *argv: str) -> dict:
    return tomllib.loads(printed_config(capsys, *argv))


def test_print_config_is_read_back_to_the_same_configuration(tmp_path, capsys):
    first = printed_config(
        capsys,
        "--id",
        "7",
        "--swarm",
        "lab",
        "--connect",
        "tcp/10.1.2.3:7447",
        "--range-offset",
        "auto",
        "--sigma",
        "0.05",
        "--multicast",
        "--evidence",
        "off",
        "--antenna-heights",
        "1=1.5,tripod_2=0.8",
    )
    path = tmp_path / "robot.toml"
    path.write_text(first)
    assert printed_config(capsys, "--config", str(path)) == first
    values = tomllib.loads(first)
    assert values["id"] == "7" and values["zenoh"]["connect"] == ["tcp/10.1.2.3:7447"]
    assert values["estimation"]["range-offset"] == "auto" and values["estimation"]["sigma"] == 0.05
    assert values["estimation"]["antenna-heights"] == "1=1.5,tripod_2=0.8"
    assert values["zenoh"]["multicast"] is True and "listen" not in values["zenoh"]  # unset: a comment


@pytest.mark.parametrize("text", ["1", "1=", "1=high", "bad id=1", "1=1,1=2", "1=nan"])
def test_antenna_heights_name_what_is_wrong(text):
    with pytest.raises(argparse.ArgumentTypeError, match=r"NODE=METRES|twice"):
        node_heights(text)
    assert node_heights(" 3=0.5 , 4=-0.2") == (("3", 0.5), ("4", -0.2)) and str(node_heights("")) == ""


def test_flags_override_the_file_and_the_file_overrides_the_defaults(tmp_path, capsys):
    path = tmp_path / "robot.toml"
    path.write_text(
        'id = "3"\nswarm = "lab"\nperiod = 0.2\n'  # an option may sit at the top level ...
        '[voting]\nreadmit-after = 4\n[zenoh]\nconnect = ["tcp/10.0.0.1:7447"]\nmulticast = true\n'
    )
    got = effective(capsys, "--config", str(path), "--swarm", "swarm", "--no-gossip")
    assert got["id"] == "3" and got["swarm"] == "swarm"  # a flag equal to the default still wins
    assert got["estimation"]["period"] == 0.2 and got["voting"]["readmit-after"] == 4
    assert got["zenoh"]["connect"] == ["tcp/10.0.0.1:7447"] and got["zenoh"]["multicast"] is True
    assert got["zenoh"]["no-gossip"] is True and got["estimation"]["max-age"] == 0.5  # default
    got = effective(capsys, "--config", str(path), "--connect", "tcp/10.0.0.9:7447")
    assert got["zenoh"]["connect"] == ["tcp/10.0.0.9:7447"]  # a repeatable flag replaces the file's list


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ('id = "3"\ncolour = "red"\n', ["unknown key 'colour'"]),
        ('id = "3"\nrange_offset = 0.3\n', ["unknown key 'range_offset'", "did you mean 'range-offset'"]),
        ('id = "3"\n[zenoh]\nperiod = 0.1\n', ["unknown key '[zenoh] period'", "in [estimation]"]),
        ('id = "3"\n[radio]\nx = 1\n', ["unknown table [radio]", "[zenoh]"]),
        ('id = "3"\nperiod = -1\n', ["period", "positive number"]),
        ('id = "3"\nmethod = "magic"\n', ["method", "invalid choice", "mlat+refine"]),
        ('id = "3"\nmulticast = "yes"\n', ["multicast", "true or false"]),
        ('id = "3"\nconnect = "tcp/10.0.0.1:7447"\n', ["connect", "array"]),
        ('id = "3"\nperiod = 0.1\n[estimation]\nperiod = 0.2\n', ["given twice"]),
        ('id = "3"\nseed = 1.5\n', ["seed", "invalid value"]),
        ("id = \n", ["not valid TOML"]),
        ('swarm = "lab"\n', ["required", "--id", "id in the file"]),
    ],
)
def test_bad_files_fail_naming_the_file_and_the_key(tmp_path, capsys, text, words):
    path = tmp_path / "robot.toml"
    path.write_text(text)
    assert main(["agent", "--config", str(path), "--print-config"]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    if "required" not in words:
        assert str(path) in err


def test_a_missing_file_is_named(tmp_path, capsys):
    assert main(["agent", "--config", str(tmp_path / "nope.toml"), "--print-config"]) == 2
    assert "nope.toml: no such configuration file" in capsys.readouterr().err


def test_options_added_to_the_parser_later_are_accepted_without_a_second_list(tmp_path):
    parser = argparse.ArgumentParser()
    parser.add_argument("--id", required=True)
    parser.add_argument("--config")
    parser.add_argument("--print-config", action="store_true")
    make_configurable(parser)
    security = parser.add_argument_group("security")  # added after, as another command's options would be
    security.add_argument("--roster", default=None, help="file of the swarm's public keys")
    security.add_argument("--key-age", type=positive_float, default=30.0)
    path = tmp_path / "robot.toml"
    path.write_text('id = "2"\n[security]\nroster = "/etc/uwb-swarm/roster.toml"\n')
    args = apply_config(parser.parse_args(["--config", str(path)]))
    assert (args.id, args.roster, args.key_age) == ("2", "/etc/uwb-swarm/roster.toml", 30.0)
    assert "[security]" in format_config(args) and "key-age = 30.0" in format_config(args)
    path.write_text('id = "2"\n[security]\nkey-age = 0\n')
    with pytest.raises(ConfigFileError, match=r"\[security\] key-age: invalid value"):
        read_config(path, options_of(parser.parse_args(["--id", "1"])))


def test_the_shipped_example_configuration_and_unit_are_valid(capsys):
    got = effective(capsys, "--config", str(DEPLOY / "robot.toml"))
    assert got["id"] == "3" and got["source"].startswith("serial:")
    assert got["estimation"]["range-offset"] == "auto" and got["zenoh"]["listen"] == ["tcp/0.0.0.0:7447"]
    unit = (DEPLOY / "uwb-swarm-agent.service").read_text()
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    assert "uwb-swarm agent --config /etc/uwb-swarm/robot.toml" in exec_start
    assert "KillSignal=SIGTERM" in unit and "WantedBy=multi-user.target" in unit
