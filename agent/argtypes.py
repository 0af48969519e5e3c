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


class NodeHeights(tuple):
    """``(node, metres)`` pairs that print as they are written on the command line (``1=1.5,2=0.8``, empty
    for none), so that a configuration written back reads the same."""

    __slots__ = ()

    def __str__(self) -> str:
        return ",".join(f"{node}={height!r}" for node, height in self)


def node_heights(value: str) -> NodeHeights:
    """``NODE=METRES[,NODE=METRES...]``: a height in metres per node id (antenna heights); empty for none."""
    from protocol.types import node_heights as checked

    pairs = []
    for item in value.split(",") if value.strip() else ():
        node, sep, metres = item.strip().partition("=")
        try:
            pairs.append((node, float(metres)))
        except ValueError:
            sep = ""
        if not sep:
            raise argparse.ArgumentTypeError(f"expected NODE=METRES[,NODE=METRES...], got {item.strip()!r}")
    try:
        return NodeHeights(checked(pairs))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected NODE=METRES[,NODE=METRES...]: {exc}") from None
