"""Argument types shared by every ``uwb-swarm`` subcommand: each turns a string into a value or raises
``argparse.ArgumentTypeError`` with a message that names what was expected and what was given."""

from __future__ import annotations

import argparse
import math


def positive_float(value: str) -> float:
    """A finite number above zero (seconds, metres, probabilities)."""
    try:
        number = float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {value!r}") from exc
    if not (math.isfinite(number) and number > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {value!r}")
    return number


def positive_int(value: str) -> int:
    """A whole number of at least 1 (counts of agents, frames, epochs)."""
    return _integer(value, minimum=1, what="a positive integer")


def non_negative_int(value: str) -> int:
    """A whole number of at least 0 (random seeds)."""
    return _integer(value, minimum=0, what="a non-negative integer")


def _integer(value: str, minimum: int, what: str) -> int:
    try:
        number = int(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}") from exc
    if number < minimum:
        raise argparse.ArgumentTypeError(f"expected {what}, got {value!r}")
    return number
