"""One TOML file that configures a robot's agent: ``uwb-swarm agent --config robot.toml``.

The file holds the agent's command-line options, named as their long flags without the dashes
(``range-offset = "auto"`` is ``--range-offset auto``). An option may sit at the top level or in the table
of its group in ``uwb-swarm agent --help`` (``[estimation]``, ``[voting]``, ``[zenoh]``, ...); the tables
are only for reading. Values are TOML values of the option's kind: a string or number for an option that
takes a value (converted and checked as the flag's value would be), ``true``/``false`` for a switch, an
array for a repeatable option (``connect = ["tcp/192.168.1.10:7447"]``). A key the agent does not have is
an error naming the key and the file.

Precedence: a flag given on the command line, then the file, then the flag's default.

The accepted keys are not listed anywhere: they are read from the parser's own argument definitions when
it parses (:func:`make_configurable`), so an option added to ``uwb-swarm agent`` is accepted in the file
as it is. :func:`format_config` writes the effective configuration back as TOML
(``uwb-swarm agent --print-config``), which this module reads again unchanged.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import textwrap
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from enum import Enum, unique
from pathlib import Path
from typing import Any

from agent.errors import AgentError


class ConfigFileError(AgentError, ValueError):
    """The configuration file cannot be used: unreadable, not TOML, an unknown key or a bad value."""


class _Unset:
    """The default of every option of a configurable parser: tells a flag not given from one given."""

    def __repr__(self) -> str:
        return "UNSET"


UNSET: Any = _Unset()
"""Placeholder default: the flag was not given on the command line."""

CONFIG_DEST = "config"
"""Destination of ``--config FILE``."""

PRINT_DEST = "print_config"
"""Destination of ``--print-config``."""

_OPTIONS_DEST = "config_options"
"""Where a configurable parser leaves its :class:`Option` table in the parsed namespace."""

_TOP_LEVEL_GROUPS = frozenset({"options", "optional arguments", "positional arguments"})


@unique
class Kind(Enum):
    """How an option takes its value."""

    VALUE = "value"
    """``--opt VALUE``: a string or number in the file."""
    SWITCH = "switch"
    """``--flag`` (store_true and the like): a boolean in the file."""
    LIST = "list"
    """``--opt A --opt B`` (append) or ``nargs='*'/'+'``: an array in the file."""


@dataclass(frozen=True)
class Option:
    """One command-line option as the configuration file sees it."""

    key: str
    """Its name in the file: the first long flag without the dashes."""
    dest: str
    """Its attribute in the parsed namespace."""
    section: str | None
    """Its table: the title of its argument group, lower-cased (None: top level)."""
    kind: Kind
    """How it takes its value."""
    default: Any
    """Its default when neither the command line nor the file gives it."""
    required: bool
    """It must be given on the command line or in the file."""
    action: argparse.Action
    """The parser's action (type, choices, const)."""

    @property
    def flag(self) -> str:
        """The long flag (``--range-offset``)."""
        return f"--{self.key}"

    @property
    def help(self) -> str:
        """The option's help text."""
        return self.action.help or ""


# --------------------------------------------------------------------------------------- the parser side


def make_configurable(parser: argparse.ArgumentParser, *, skip: Iterable[str] = ()) -> None:
    """Let ``parser``'s options come from a configuration file.

    The first time the parser parses, every option it has then (so also options added after this call)
    gets :data:`UNSET` as its default and loses ``required`` (the file may give it); the real defaults
    and the option table go into the namespace for :func:`resolve`. ``skip`` names destinations that
    stay command-line only (``--config`` itself, ``--print-config``; help is always skipped).
    """
    skipped = frozenset(skip) | {CONFIG_DEST, PRINT_DEST, "help", _OPTIONS_DEST}
    original = parser.parse_known_args
    table: list[tuple[Option, ...]] = []

    def parse_known_args(args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None):
        if not table:
            table.append(_defer(parser, skipped))
            parser.set_defaults(**{_OPTIONS_DEST: table[0]})
        return original(args, namespace)

    parser.parse_known_args = parse_known_args  # type: ignore[method-assign]


def _defer(parser: argparse.ArgumentParser, skipped: frozenset[str]) -> tuple[Option, ...]:
    sections: dict[int, str | None] = {}
    for group in parser._action_groups:  # the groups of --help; argparse keeps them only here
        title = (group.title or "").strip().lower()
        section = None if title in _TOP_LEVEL_GROUPS or not title else title.replace(" ", "-")
        for action in group._group_actions:
            sections[id(action)] = section
    options = []
    for action in parser._actions:
        if action.dest in skipped or isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
            continue
        longs = [s for s in action.option_strings if s.startswith("--")]
        if not longs:
            continue
        if isinstance(action, argparse._StoreConstAction | argparse._CountAction):
            kind = Kind.SWITCH
        elif isinstance(action, argparse._AppendAction) or action.nargs in ("*", "+"):
            kind = Kind.LIST
        else:
            kind = Kind.VALUE
        default = action.default
        if isinstance(default, str) and action.type is not None and kind is Kind.VALUE:
            default = action.type(default)  # as argparse converts string defaults
        options.append(
            Option(
                longs[0][2:], action.dest, sections.get(id(action)), kind, default, action.required, action
            )
        )
        # an append action copies its default before appending, so it keeps None as "not given"
        action.default = None if isinstance(action, argparse._AppendAction) else UNSET
        action.required = False
    return tuple(options)


def options_of(args: argparse.Namespace) -> tuple[Option, ...]:
    """The option table a configurable parser left in ``args``."""
    table = getattr(args, _OPTIONS_DEST, None)
    if table is None:
        raise ConfigFileError("this command does not take a configuration file")
    return table


def _given(option: Option, value: Any) -> bool:
    if isinstance(option.action, argparse._AppendAction):
        return value is not None
    return value is not UNSET


# ------------------------------------------------------------------------------------------ reading a file


def read_config(path: str | Path, options: Sequence[Option]) -> dict[str, Any]:
    """The option values a configuration file gives, by destination, converted and checked.

    Raises:
        ConfigFileError: the file cannot be read or parsed, a key is unknown, given twice or has a bad value;
            the message names the file and the key.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ConfigFileError(f"{path}: no such configuration file") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigFileError(f"{path}: cannot read ({exc})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigFileError(f"{path}: not valid TOML ({exc})") from exc
    by_key = {o.key: o for o in options}
    sections = sorted({o.section for o in options if o.section is not None})
    values: dict[str, Any] = {}
    seen: dict[str, str] = {}

    def take(key: str, value: Any, table: str | None) -> None:
        where = f"[{table}] {key}" if table else key
        option = by_key.get(key)
        if option is None or (table is not None and option.section != table):
            raise ConfigFileError(f"{path}: unknown key {where!r}{_suggest(key, by_key, table)}")
        if option.dest in seen:
            raise ConfigFileError(f"{path}: {key!r} is given twice ({seen[option.dest]!r} and {where!r})")
        seen[option.dest] = where
        try:
            values[option.dest] = convert(option, value)
        except ConfigFileError as exc:
            raise ConfigFileError(f"{path}: {where}: {exc}") from exc

    for key, value in data.items():
        if isinstance(value, dict):
            if key not in sections:
                raise ConfigFileError(
                    f"{path}: unknown table [{key}] (tables: {', '.join(f'[{s}]' for s in sections)})"
                )
            for inner, item in value.items():
                take(inner, item, key)
        else:
            take(key, value, None)
    return values


def _suggest(key: str, by_key: Mapping[str, Option], table: str | None) -> str:
    option = by_key.get(key)
    if option is not None:  # a known key in the wrong table
        return f": it belongs {'at the top level' if option.section is None else f'in [{option.section}]'}"
    close = difflib.get_close_matches(key.replace("_", "-"), list(by_key), n=1)
    return f" (did you mean {close[0]!r}?)" if close else " (uwb-swarm agent --print-config lists the keys)"


def convert(option: Option, value: Any) -> Any:
    """A TOML value as the option's parsed value (as the flag with that value would give).

    Raises:
        ConfigFileError: the value has the wrong kind or the option rejects it.
    """
    action = option.action
    if option.kind is Kind.SWITCH:
        if not isinstance(value, bool):
            raise ConfigFileError(f"expected true or false, got {value!r}")
        if isinstance(action, argparse._CountAction):
            return int(value)
        return action.const if value else option.default
    if option.kind is Kind.LIST:
        if not isinstance(value, list):
            raise ConfigFileError(f"expected an array, e.g. [{_toml_scalar('...')}], got {value!r}")
        return [_scalar(action, item) for item in value]
    return _scalar(action, value)


def _scalar(action: argparse.Action, value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        raise ConfigFileError(f"expected a string or a number, got {value!r}")
    text = value if isinstance(value, str) else repr(value)
    if action.type is not None:
        try:
            result = action.type(text)
        except (argparse.ArgumentTypeError, TypeError, ValueError) as exc:
            raise ConfigFileError(f"invalid value {value!r}: {exc}") from exc
    else:
        result = text
    if action.choices is not None and result not in action.choices:
        raise ConfigFileError(f"invalid choice {value!r} (choose from {', '.join(map(str, action.choices))})")
    return result


# ------------------------------------------------------------------------------------------ the namespace


def resolve(args: argparse.Namespace, *, file_values: Mapping[str, Any] | None = None) -> argparse.Namespace:
    """``args`` with every option not given on the command line taken from ``file_values`` (the file's, by
    destination), else from its default.

    Raises:
        ConfigFileError: a required option is given neither on the command line nor in the file.
    """
    file_values = file_values or {}
    out = argparse.Namespace(**vars(args))
    missing = []
    for option in options_of(args):
        value = getattr(args, option.dest, UNSET)
        if _given(option, value):
            continue
        if option.dest in file_values:
            value = file_values[option.dest]
        elif option.required:
            missing.append(option)
            value = None
        else:
            value = option.default
        setattr(out, option.dest, value)
    if missing:
        names = ", ".join(f"{o.flag} (or {o.key} in the file)" for o in missing)
        raise ConfigFileError(f"required: {names}")
    return out


def apply_config(args: argparse.Namespace) -> argparse.Namespace:
    """Resolve ``args`` with the file named by ``--config`` (if any)."""
    path = getattr(args, CONFIG_DEST, None)
    values = read_config(path, options_of(args)) if path else {}
    return resolve(args, file_values=values)


# ------------------------------------------------------------------------------------------ writing a file


def format_config(args: argparse.Namespace, *, header: str = "", comments: bool = True) -> str:
    """The effective configuration in ``args`` (resolved) as a TOML file that :func:`read_config` reads
    back to the same values. Options whose value is None (unset, e.g. ``sigma``: estimated) are written
    as comments."""
    options = options_of(args)
    lines = [f"# {line}" for line in header.splitlines()]
    order: list[str | None] = [None, *dict.fromkeys(o.section for o in options if o.section is not None)]
    for section in order:
        chosen = [o for o in options if o.section == section]
        if not chosen:
            continue
        if section is not None:
            lines += ["", f"[{section}]"]
        for option in chosen:
            if comments and option.help:
                lines += [f"# {w}" for w in textwrap.wrap(option.help, 106, break_on_hyphens=False)]
            value = getattr(args, option.dest, None)
            text = _toml_value(option, value)
            lines.append(f"{option.key} = {text}" if text is not None else f"# {option.key} =")
    return "\n".join(lines).lstrip("\n") + "\n"


def _toml_value(option: Option, value: Any) -> str | None:
    if value is None or value is UNSET:
        return None
    if option.kind is Kind.SWITCH:
        if isinstance(option.action, argparse._CountAction):
            return "true" if value else "false"
        return "true" if value == option.action.const and value != option.default else "false"
    if option.kind is Kind.LIST:
        return "[" + ", ".join(_toml_scalar(v) for v in value) + "]"
    return _toml_scalar(value)


def _toml_scalar(value: Any) -> str:
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return json.dumps(str(value))  # a JSON string is a TOML basic string
