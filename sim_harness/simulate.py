"""The simulation runner: a :class:`~sim_harness.scenarios.Scenario` and a seed in, a run directory out.

:func:`simulate` runs the scenario in memory and returns a :class:`SimulationResult` (the measurements, the
ground truth and every piece of fault truth); :func:`write_run` writes it to a directory; :func:`run_scenario`
does both for a registered scenario name.

Run directory (``docs/formats.md`` for the interchange files):

- ``ranges.csv`` — ``t,src,dst,range_m``, every measurement the radios produced, in time order. Ranges a
  :class:`firmware.faults.GarbageOutput` node corrupted are written as produced (``nan``, negative, huge),
  and scenarios with :attr:`~sim_harness.scenarios.Scenario.dirty_rows` get malformed lines inserted at
  random places (:class:`DirtyRow`); readers skip and count both.
- ``truth.csv`` — ``t,node,x,y``, every node at the start of every ranging round.
- ``labels.csv`` — ``t,faulty_nodes``: a row at the first round and at every round where the set of nodes
  whose ranging is anomalous (:func:`firmware.faults.fault_labels` at the round's start) changes. Link
  faults and silent nodes are not node faults and never appear here.
- ``observability.csv`` — ``t,observability_sigma``: for every round in which an injected fault biases
  ranges (a reply-timing fault with a non-zero bias, or a link fault), the residual in sigma that a
  fault-free least-squares fit leaves on the noise-free biased ranges of that round
  (:func:`agent.estimation.fault_observability`). NLOS is not a fault and is left out of these ranges;
  links of silent nodes are left out.
- ``links.csv`` — ``t,a,b,kind,bias_m``: one row per round per truly bad link, ``kind`` ``nlos`` (the link
  was in non-line-of-sight at its measurement in that round) or ``fault`` (a link fault was in force at the
  round's start); ``a`` before ``b`` in natural order; ``bias_m`` the range bias in metres. A header only
  when no link was ever bad. :func:`read_links` reads it back as a function of time.
- ``meta.json`` — ``{"scenario", "description", "seed", "sigma", "n_nodes", "ids", "static_nodes",
  "duration_s", "round_rate_hz", "n_rounds", "n_measurements", "faults", "fault_links", "dirty_rows"}``
  and ``"bad_links"`` (pairs) when the same links are fault-biased in every round; ``"fault_links"``
  lists every link that carries a link fault at some time (time-resolved in ``links.csv``).
"""

from __future__ import annotations

import bisect
import csv
import json
import math
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, replace
from enum import Enum, unique
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from agent.estimation import EstimationError, fault_observability, pairwise_distances
from firmware.faults import (
    Fault,
    GarbageOutput,
    LinkFault,
    ReplyTimingFault,
    ReplyTimingMode,
    SilentNode,
    fault_labels,
)
from protocol.logs import BadRow, natural_key, write_labels, write_range_log, write_truth
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id
from sim_harness.scenarios import (
    Scenario,
    ScenarioError,
    SeedStream,
    build,
    check_seed,
    derive_seed,
    get_scenario,
)

__all__ = [
    "LINKS_FILE",
    "META_FILE",
    "OBSERVABILITY_FILE",
    "DirtyRow",
    "LinkKind",
    "LinkRecord",
    "LinkTruth",
    "Progress",
    "RunFiles",
    "SimulationResult",
    "dirty_range_lines",
    "read_links",
    "run_scenario",
    "simulate",
    "write_run",
]

OBSERVABILITY_FILE = "observability.csv"
"""Per-fault-round observability, ``t,observability_sigma``."""
LINKS_FILE = "links.csv"
"""Truly bad links per round, ``t,a,b,kind,bias_m``."""
META_FILE = "meta.json"
"""Run metadata."""

Progress = Callable[[int, int], None]
"""Called as ``progress(rounds_done, rounds_total)`` after every ranging round."""


@unique
class LinkKind(Enum):
    """Why a link's ranges are anomalous."""

    NLOS = "nlos"
    """Non-line-of-sight: a positive detour on that link (a property of the environment)."""
    FAULT = "fault"
    """An injected :class:`firmware.faults.LinkFault`."""


class LinkRecord(NamedTuple):
    """One truly bad link in one round, a row of ``links.csv``."""

    t: float
    """Round start time, seconds."""
    a: str
    """One end (first in natural order)."""
    b: str
    """The other end."""
    kind: LinkKind
    """Why the link is bad."""
    bias_m: float
    """Range bias the link carries, metres."""


def _natural_pair(a: str, b: str) -> tuple[str, str]:
    return (a, b) if natural_key(a) <= natural_key(b) else (b, a)


@dataclass(frozen=True, eq=False)
class SimulationResult:
    """One simulated run, in memory. ``R`` rounds, ``N`` nodes."""

    scenario: Scenario
    """The scenario that was run."""
    seed: int
    """The run seed."""
    ids: tuple[str, ...]
    """Node ids, the column order of the arrays."""
    faults: tuple[Fault, ...]
    """Every injected fault (fixed ones and the plan's episodes)."""
    round_times: np.ndarray
    """(R,) round start times, seconds."""
    positions: np.ndarray
    """(R, N, 2) true positions at the round start times, metres."""
    measurements: tuple[RangeMeasurement, ...]
    """Every measurement produced, in time order (including garbage values of a garbage-output node)."""
    faulty: tuple[frozenset[str], ...]
    """(R,) the labelled faulty nodes at each round start."""
    node_bias_m: np.ndarray
    """(R, N) total reply-timing bias of each node at each round start, metres (0 when nominal)."""
    observability: tuple[tuple[float, float], ...]
    """``(t, observability_sigma)`` of every round in which an injected fault biases ranges."""
    links: tuple[LinkRecord, ...]
    """Every truly bad link of every round (NLOS and link faults), in round order."""

    @property
    def sigma(self) -> float:
        """Line-of-sight range noise in metres."""
        return self.scenario.sigma

    def truth_rows(self) -> list[tuple[float, str, float, float]]:
        """``(t, node, x, y)`` for every node at every round, in time then id order."""
        return [
            (t, node, float(p[k, 0]), float(p[k, 1]))
            for t, p in zip(self.round_times.tolist(), self.positions, strict=True)
            for k, node in enumerate(self.ids)
        ]

    def label_rows(self) -> list[tuple[float, frozenset[str]]]:
        """``(t, faulty set)`` at the first round and wherever the faulty set changes."""
        rows: list[tuple[float, frozenset[str]]] = []
        for t, nodes in zip(self.round_times.tolist(), self.faulty, strict=True):
            if not rows or rows[-1][1] != nodes:
                rows.append((t, nodes))
        return rows

    def fault_links(self) -> tuple[tuple[str, str], ...]:
        """Every link that carries a link fault at some round, in natural order."""
        pairs = {(r.a, r.b) for r in self.links if r.kind is LinkKind.FAULT}
        return tuple(sorted(pairs, key=lambda p: (natural_key(p[0]), natural_key(p[1]))))

    def persistent_bad_links(self) -> tuple[tuple[str, str], ...]:
        """The fault-biased links when they are the same non-empty set in every round, else ``()``."""
        per_round: dict[float, set[tuple[str, str]]] = {t: set() for t in self.round_times.tolist()}
        for r in self.links:
            if r.kind is LinkKind.FAULT:
                per_round[r.t].add((r.a, r.b))
        sets = list(per_round.values())
        if not sets or not sets[0] or any(s != sets[0] for s in sets):
            return ()
        return tuple(sorted(sets[0], key=lambda p: (natural_key(p[0]), natural_key(p[1]))))


def _link_fault_biases(faults: Iterable[Fault], times: np.ndarray) -> dict[tuple[str, str], np.ndarray]:
    """(R,) bias in metres of every link that has link faults, keyed by natural-order pair."""
    out: dict[tuple[str, str], np.ndarray] = {}
    for fault in faults:
        if isinstance(fault, LinkFault):
            pair = _natural_pair(fault.a, fault.b)
            out[pair] = out.get(pair, np.zeros(times.size)) + fault.bias_at_times(times)
    return out


def _round_sigma(scenario: Scenario, positions: np.ndarray) -> float:
    """The range noise a round's observability is measured in, metres: the radio's line-of-sight noise, and
    with noise growing with range (:attr:`firmware.radio.RadioConfig.range_noise_per_m`) its root mean
    square over the round's pairs."""
    sigma = scenario.sigma
    per_m = scenario.radio.range_noise_per_m
    if not per_m:
        return sigma
    iu, ju = np.triu_indices(len(positions), k=1)
    squared = np.sum((positions[iu] - positions[ju]) ** 2, axis=1)
    return math.sqrt(sigma**2 + per_m**2 * float(np.mean(squared)))


def _noise_free_ranges(
    positions: np.ndarray,
    node_bias: np.ndarray,
    link_bias: Iterable[tuple[int, int, float]],
    silent: np.ndarray,
) -> np.ndarray:
    """(N, N) true distances plus the injected biases, NaN on the links of silent nodes.

    positions (N, 2); node_bias (N,) metres, added once per end of each link; link_bias ``(i, j, bias)``;
    silent (N,) bool.
    """
    ranges = pairwise_distances(positions) + node_bias[:, None] + node_bias[None, :]
    for i, j, bias in link_bias:
        ranges[i, j] += bias
        ranges[j, i] += bias
    np.fill_diagonal(ranges, 0.0)
    ranges[silent, :] = np.nan
    ranges[:, silent] = np.nan
    return ranges


def simulate(scenario: Scenario, seed: int, progress: Progress | None = None) -> SimulationResult:
    """Run ``scenario`` with ``seed`` in memory.

    Rounds start at ``k / round_rate_hz`` for ``k < n_rounds``; the world gives the true positions at each
    round start, and the radio ranges every pair once per round (its exchanges spread over the round).

    Raises:
        ScenarioError: an invalid seed or a fault plan that cannot be realised.
    """
    seed = check_seed(seed)
    world, radio, faults = build(scenario, seed)
    ids = world.ids
    index = {node: k for k, node in enumerate(ids)}
    times = scenario.round_times()
    n_rounds = times.size
    positions = world.trajectory(times, ids)

    node_bias = np.zeros((n_rounds, len(ids)))
    for fault in faults:
        if isinstance(fault, ReplyTimingFault):
            node_bias[:, index[fault.node]] += fault.bias_at_times(times)
    link_bias = _link_fault_biases(faults, times)
    silent = np.zeros((n_rounds, len(ids)), dtype=bool)
    for fault in faults:
        if isinstance(fault, SilentNode):
            silent[:, index[fault.node]] |= fault.active_at_times(times)
    labelled = tuple(fault_labels(faults, t) for t in times.tolist())

    measurements: list[RangeMeasurement] = []
    links: list[LinkRecord] = []
    observability: list[tuple[float, float]] = []
    # the radios range between the antennas: in 3-D where some stand higher than others
    heights = dict(scenario.antenna_heights)
    antennas = positions
    if heights:
        z = np.array([heights.get(node, 0.0) for node in ids])
        column = np.broadcast_to(z[None, :, None], (n_rounds, len(ids), 1))
        antennas = np.concatenate([positions, column], axis=2)
    for r, t in enumerate(times.tolist()):
        pos = positions[r]
        measurements.extend(radio.ranging_round(t, {node: antennas[r, k] for k, node in enumerate(ids)}))
        for (a, b), bias in sorted(radio.nlos_bias_m().items(), key=lambda kv: _link_sort_key(kv[0])):
            a, b = _natural_pair(a, b)
            links.append(LinkRecord(t, a, b, LinkKind.NLOS, float(bias)))
        round_links = [(pair, float(bias[r])) for pair, bias in link_bias.items() if bias[r] != 0.0]
        for (a, b), bias in sorted(round_links, key=lambda item: _link_sort_key(item[0])):
            links.append(LinkRecord(t, a, b, LinkKind.FAULT, bias))
        if np.any(node_bias[r] != 0.0) or round_links:
            ranges = _noise_free_ranges(
                pos, node_bias[r], [(index[a], index[b], bias) for (a, b), bias in round_links], silent[r]
            )
            try:
                value = fault_observability(pos, ranges, _round_sigma(scenario, pos))
            except EstimationError:
                value = math.nan
            if math.isfinite(value):
                observability.append((t, value))
        if progress is not None:
            progress(r + 1, n_rounds)

    measurements.sort(key=lambda m: m.t)
    return SimulationResult(
        scenario=scenario,
        seed=seed,
        ids=ids,
        faults=faults,
        round_times=times,
        positions=positions,
        measurements=tuple(measurements),
        faulty=labelled,
        node_bias_m=node_bias,
        observability=tuple(observability),
        links=tuple(links),
    )


def _link_sort_key(pair: tuple[str, str]) -> tuple[Any, ...]:
    a, b = _natural_pair(*pair)
    return (natural_key(a), natural_key(b))


# -- malformed rows ------------------------------------------------------------------------------------------


@unique
class DirtyRow(Enum):
    """Kinds of malformed ``ranges.csv`` line the runner injects, each with the reason a reader gives."""

    UNPARSEABLE = "unparseable"
    """A time or range that is not a number (``3.14m``, ``12.5s``)."""
    NON_FINITE = "non-finite"
    """A range of ``nan`` or ``inf``."""
    NEGATIVE = "negative"
    """A negative range."""
    ABSURD = "absurd"
    """A range above :data:`protocol.types.MAX_RANGE_M`."""
    SELF_RANGE = "self range"
    """``src == dst``."""
    BAD_ID = "bad id"
    """A node id outside ``[A-Za-z0-9_.-]{1,32}``."""
    MISSING_FIELD = "missing field"
    """Too few fields, or an empty one."""
    BAD_TIME = "bad time"
    """A time of ``nan``."""

    @property
    def reason(self) -> BadRow:
        """The :class:`protocol.logs.BadRow` a reader counts this line under."""
        return _DIRTY_REASON[self]


_DIRTY_REASON = {
    DirtyRow.UNPARSEABLE: BadRow.UNPARSEABLE,
    DirtyRow.NON_FINITE: BadRow.NON_FINITE,
    DirtyRow.NEGATIVE: BadRow.NEGATIVE_RANGE,
    DirtyRow.ABSURD: BadRow.ABSURD_RANGE,
    DirtyRow.SELF_RANGE: BadRow.SELF_RANGE,
    DirtyRow.BAD_ID: BadRow.BAD_ID,
    DirtyRow.MISSING_FIELD: BadRow.MISSING_FIELD,
    DirtyRow.BAD_TIME: BadRow.BAD_TIME,
}
_DIRTY_KINDS = tuple(DirtyRow)


def _dirty_line(kind: DirtyRow, t: str, ids: tuple[str, ...], rng: np.random.Generator) -> str:
    a, b = (ids[k] for k in rng.choice(len(ids), size=2, replace=False))
    r = f"{rng.uniform(0.5, 9.0):.4f}"
    variant = int(rng.integers(0, 2))
    if kind is DirtyRow.UNPARSEABLE:
        return f"{t},{a},{b},{r}m" if variant else f"{t}s,{a},{b},{r}"
    if kind is DirtyRow.NON_FINITE:
        return f"{t},{a},{b},{'nan' if variant else 'inf'}"
    if kind is DirtyRow.NEGATIVE:
        return f"{t},{a},{b},-{r}"
    if kind is DirtyRow.ABSURD:
        return f"{t},{a},{b},{rng.uniform(2.0, 1000.0) * MAX_RANGE_M:.1f}"
    if kind is DirtyRow.SELF_RANGE:
        return f"{t},{a},{a},{r}"
    if kind is DirtyRow.BAD_ID:
        return f"{t},{a}#{b},{b},{r}" if variant else f"{t},{a},{'n' * 40},{r}"
    if kind is DirtyRow.MISSING_FIELD:
        return f"{t},{a},{b}" if variant else f"{t},{a},,{r}"
    return f"nan,{a},{b},{r}"


def dirty_range_lines(
    lines: list[str], fraction: float, ids: tuple[str, ...], seed: int
) -> tuple[list[str], dict[DirtyRow, int]]:
    """Insert malformed lines among the data lines of a range log, keeping every original line in order.

    Args:
        lines: the file's lines without line endings, header first.
        fraction: malformed lines to add, as a fraction of the data lines (rounded to the nearest count).
        ids: node ids to use in the malformed lines (at least two).
        seed: seed of the kinds, places and contents.

    Returns:
        The new lines, and how many lines of each kind were inserted.
    """
    header, data = lines[:1], lines[1:]
    n_dirty = round(fraction * len(data))
    rng = np.random.default_rng(seed)
    kinds = [_DIRTY_KINDS[k] for k in rng.integers(0, len(_DIRTY_KINDS), n_dirty).tolist()]
    # Each malformed line goes after data line ``slot - 1`` (slot 0: straight after the header).
    slots = np.sort(rng.integers(0, len(data) + 1, n_dirty)).tolist()
    out = list(header)
    k = 0
    for slot, kind in zip(slots, kinds, strict=True):
        out.extend(data[k:slot])
        k = slot
        t = data[slot - 1].split(",", 1)[0] if slot > 0 else (data[0].split(",", 1)[0] if data else "0.0")
        out.append(_dirty_line(kind, t, ids, rng))
    out.extend(data[k:])
    return out, dict(Counter(kinds))


# -- writing a run -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunFiles:
    """What :func:`write_run` wrote."""

    directory: Path
    """The run directory."""
    ranges: Path
    """``ranges.csv``."""
    truth: Path
    """``truth.csv``."""
    labels: Path
    """``labels.csv``."""
    observability: Path
    """``observability.csv``."""
    links: Path
    """``links.csv``."""
    meta: Path
    """``meta.json``."""
    dirty: Mapping[DirtyRow, int]
    """Malformed lines injected into ``ranges.csv``, per kind (empty for clean scenarios)."""

    def dirty_by_reason(self) -> dict[BadRow, int]:
        """The injected malformed lines per reason a reader reports."""
        counts: Counter[BadRow] = Counter()
        for kind, n in self.dirty.items():
            counts[kind.reason] += n
        return dict(counts)


def _fault_json(fault: Fault) -> dict[str, Any]:
    def num(x: float) -> float | None:
        return float(x) if math.isfinite(x) else None

    if isinstance(fault, ReplyTimingFault):
        d: dict[str, Any] = {
            "type": "reply_timing",
            "node": fault.node,
            "bias_m": fault.bias_m,
            "mode": fault.mode.value,
        }
        if fault.mode is ReplyTimingMode.DRIFTING:
            d["ramp_s"] = fault.ramp_s
        elif fault.mode is ReplyTimingMode.INTERMITTENT:
            d.update(period_s=fault.period_s, duty_cycle=fault.duty_cycle, seed=fault.seed)
    elif isinstance(fault, LinkFault):
        d = {"type": "link", "a": fault.a, "b": fault.b, "bias_m": fault.bias_m}
    elif isinstance(fault, SilentNode):
        d = {"type": "silent", "node": fault.node}
    else:
        assert isinstance(fault, GarbageOutput)
        d = {"type": "garbage", "node": fault.node, "probability": fault.probability}
    d["start_s"] = num(fault.start_s)
    d["end_s"] = num(fault.end_s)
    return d


def _meta(result: SimulationResult) -> dict[str, Any]:
    s = result.scenario
    meta: dict[str, Any] = {
        "scenario": s.name,
        "description": s.description,
        "seed": result.seed,
        "sigma": s.sigma,
        "n_nodes": s.n_nodes,
        "ids": list(result.ids),
        "static_nodes": list(s.static_nodes),
        "duration_s": s.duration_s,
        "round_rate_hz": s.round_rate_hz,
        "n_rounds": int(result.round_times.size),
        "n_measurements": len(result.measurements),
        "dirty_rows": s.dirty_rows,
        "faults": [_fault_json(f) for f in result.faults],
        "fault_links": [list(p) for p in result.fault_links()],
    }
    if s.antenna_heights:
        meta["antenna_heights"] = dict(s.antenna_heights)
    if s.dwell_s:
        meta["dwell_s"] = s.dwell_s
    persistent = result.persistent_bad_links()
    if persistent:
        meta["bad_links"] = [list(p) for p in persistent]
    return meta


def _write_csv(path: Path, header: Iterable[str], rows: Iterable[Iterable[object]]) -> None:
    with path.open("w", encoding="utf-8", newline="") as stream:
        writer = csv.writer(stream, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(rows)


def write_run(result: SimulationResult, out_dir: str | Path) -> RunFiles:
    """Write the run directory (see the module docstring), creating it; existing files are replaced.

    Malformed rows of a scenario with ``dirty_rows`` are drawn from the run seed, so equal results give
    byte-identical files.

    Raises:
        OSError: the directory or a file cannot be written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = RunFiles(
        directory=out,
        ranges=out / "ranges.csv",
        truth=out / "truth.csv",
        labels=out / "labels.csv",
        observability=out / OBSERVABILITY_FILE,
        links=out / LINKS_FILE,
        meta=out / META_FILE,
        dirty={},
    )
    write_range_log(files.ranges, result.measurements)
    dirty: dict[DirtyRow, int] = {}
    if result.scenario.dirty_rows > 0:
        lines = files.ranges.read_text(encoding="utf-8").splitlines()
        lines, dirty = dirty_range_lines(
            lines, result.scenario.dirty_rows, result.ids, derive_seed(result.seed, SeedStream.DIRTY_ROWS)
        )
        files.ranges.write_text("\n".join(lines) + "\n", encoding="utf-8")
    write_truth(files.truth, result.truth_rows())
    write_labels(files.labels, result.label_rows())
    _write_csv(
        files.observability,
        ("t", "observability_sigma"),
        ((repr(t), f"{v:.6g}") for t, v in result.observability),
    )
    _write_csv(
        files.links,
        ("t", "a", "b", "kind", "bias_m"),
        ((repr(r.t), r.a, r.b, r.kind.value, f"{r.bias_m:.6f}") for r in result.links),
    )
    files.meta.write_text(json.dumps(_meta(result), indent=2) + "\n", encoding="utf-8")
    return replace(files, dirty=dirty)


def run_scenario(name: str, seed: int, out_dir: str | Path, progress: Progress | None = None) -> Path:
    """Simulate the registered scenario ``name`` with ``seed`` and write it to ``out_dir``; returns the
    directory.

    Raises:
        UnknownScenarioError: no scenario of that name (the message lists the valid ones).
        ScenarioError: an invalid seed.
        OSError: the directory cannot be written.
    """
    scenario = get_scenario(name)
    return write_run(simulate(scenario, seed, progress), out_dir).directory


# -- reading links back --------------------------------------------------------------------------------------


_ALL_KINDS = frozenset(LinkKind)


@dataclass(frozen=True)
class LinkTruth:
    """The truly bad links of a run as a step function of time, read from ``links.csv``."""

    times: tuple[float, ...]
    """Round times with at least one bad link, increasing."""
    links: tuple[frozenset[tuple[str, str, LinkKind]], ...]
    """``(a, b, kind)`` of the bad links of each of those rounds."""
    round_period_s: float
    """How long a round's links hold, seconds (later times have none until the next listed round)."""

    def at(self, t: float, kinds: Collection[LinkKind] = _ALL_KINDS) -> frozenset[tuple[str, str]]:
        """Bad links ``(a, b)`` (natural order) at ``t``: those of the last listed round at or before ``t``
        if ``t`` falls within its round period, of the given kinds."""
        k = bisect.bisect_right(self.times, t) - 1
        if k < 0 or t - self.times[k] >= self.round_period_s:
            return frozenset()
        return frozenset((a, b) for a, b, kind in self.links[k] if kind in kinds)

    def bad_at(self, t: float) -> frozenset[tuple[str, str]]:
        """Every bad link at ``t`` (NLOS and faults), usable as ``bad_links`` of the scorer."""
        return self.at(t)


def read_links(path: str | Path, round_period_s: float | None = None) -> LinkTruth:
    """Read ``links.csv`` (see the module docstring).

    Args:
        round_period_s: how long each round's rows hold; default from the neighbouring ``meta.json``'s
            ``round_rate_hz``, else 0.1 s.

    Raises:
        ScenarioError: the file cannot be read, lacks a column, or has an invalid row (naming the line).
    """
    path = Path(path)
    if round_period_s is None:
        round_period_s = 0.1
        meta_path = path.with_name(META_FILE)
        if meta_path.is_file():
            try:
                rate = json.loads(meta_path.read_text(encoding="utf-8")).get("round_rate_hz")
            except (OSError, ValueError) as exc:
                raise ScenarioError(f"{meta_path}: not readable JSON: {exc}") from exc
            if isinstance(rate, int | float) and not isinstance(rate, bool) and rate > 0:
                round_period_s = 1.0 / float(rate)
    per_round: dict[float, set[tuple[str, str, LinkKind]]] = {}
    try:
        with path.open(newline="", encoding="utf-8") as stream:
            reader = csv.DictReader(stream)
            missing = {"t", "a", "b", "kind"} - set(reader.fieldnames or ())
            if missing:
                raise ScenarioError(f"{path}: missing column(s) {sorted(missing)}")
            for lineno, row in enumerate(reader, 2):
                try:
                    t = float(row["t"])
                    kind = LinkKind(row["kind"])
                except (TypeError, ValueError) as exc:
                    raise ScenarioError(f"{path}: line {lineno}: bad time or kind in {row!r}") from exc
                if not (is_valid_node_id(row["a"]) and is_valid_node_id(row["b"])):
                    raise ScenarioError(f"{path}: line {lineno}: bad node id in {row!r}")
                a, b = _natural_pair(row["a"], row["b"])
                per_round.setdefault(t, set()).add((a, b, kind))
    except OSError as exc:
        raise ScenarioError(f"cannot read {path}: {exc}") from exc
    times = sorted(per_round)
    return LinkTruth(tuple(times), tuple(frozenset(per_round[t]) for t in times), float(round_period_s))
