"""Values shared by every layer: radios produce them, agents exchange them, estimators consume them."""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

NODE_ID_PATTERN = re.compile(r"[A-Za-z0-9_.-]{1,32}")
"""Valid node ids (docs/formats.md): 1 to 32 characters of letters, digits, ``_``, ``.`` and ``-``."""

MAX_RANGE_M = 1000.0
"""Ranges above this are physically absurd for UWB two-way ranging and rejected as bad input."""


_MATCHED_NODE_IDS: set[str] = set()
"""Exact ``str`` values that matched :data:`NODE_ID_PATTERN`: a swarm repeats the same few ids in every
message, so after the first time checking one is a set lookup instead of a regular-expression match."""
_MATCHED_NODE_IDS_MAX = 4096
"""Most ids remembered; when full the set is emptied and refills from the ids still in use."""


def is_valid_node_id(value: object) -> bool:
    """True when ``value`` is a string that matches :data:`NODE_ID_PATTERN`."""
    if type(value) is str:
        if value in _MATCHED_NODE_IDS:
            return True
        if NODE_ID_PATTERN.fullmatch(value) is None:
            return False
        if len(_MATCHED_NODE_IDS) >= _MATCHED_NODE_IDS_MAX:
            _MATCHED_NODE_IDS.clear()
        _MATCHED_NODE_IDS.add(value)
        return True
    # str subclasses may redefine hashing and equality, so they are never looked up or remembered.
    return isinstance(value, str) and NODE_ID_PATTERN.fullmatch(value) is not None


def node_heights(items: Mapping[str, float] | Iterable[tuple[str, float]]) -> tuple[tuple[str, float], ...]:
    """``(node, metres)`` pairs (antenna heights) from a mapping or from pairs, in the order given: valid node
    ids, each once, finite heights.

    Raises:
        ValueError: naming the first item that is not such a pair.
    """
    pairs = items.items() if isinstance(items, Mapping) else items
    heights: dict[str, float] = {}
    for item in pairs:
        try:
            node, value = item
            height = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"expected (node, metres) pairs, got {item!r}") from None
        if not is_valid_node_id(node) or not math.isfinite(height):
            raise ValueError(f"{item!r} must name a valid node id with a finite height in metres")
        if node in heights:
            raise ValueError(f"node {node!r} is given twice")
        heights[node] = height
    return tuple(heights.items())


@dataclass(frozen=True, slots=True)
class RangeMeasurement:
    """One two-way-ranging result between two nodes.

    Both directions of a pair measure the same distance; ``src`` is the initiator.
    """

    t: float
    """Time of the measurement in seconds (any epoch; only differences matter)."""
    src: str
    """Id of the node that initiated the exchange."""
    dst: str
    """Id of the responding node."""
    range_m: float
    """Measured distance in metres."""

    @property
    def pair(self) -> tuple[str, str]:
        """The unordered pair as a sorted tuple."""
        return (self.src, self.dst) if self.src <= self.dst else (self.dst, self.src)


_ID_CHUNK = re.compile(r"([0-9]+)|([^0-9]+)")


@functools.lru_cache(maxsize=4096)
def natural_key(node_id: str) -> tuple[tuple[int, int, str], ...]:
    """Sort key that orders digit runs by value: ``"2" < "10"``, ``"n2" < "n10"``, ``"2" < "2a"``.

    Digit runs sort before letter runs; the id itself breaks ties (``"01" < "1"``), so the order is total.
    """
    chunks = tuple((0, int(d), "") if d else (1, 0, s) for d, s in _ID_CHUNK.findall(node_id))
    return (*chunks, (-1, 0, node_id))
