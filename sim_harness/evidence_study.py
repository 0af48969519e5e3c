"""Per-frame against accumulated-evidence detection, in simulation.

:func:`run_study` simulates seeded runs of several scenarios, replays each with the per-frame methods
(``glrt``, ``mlat+refine``) and with accumulated evidence (``temporal``: ``mlat+refine`` per frame, with
:mod:`agent.estimation.temporal` deciding exclusions), and scores them with
:func:`sim_harness.score.score_frames`.
Besides the scorer's numbers it counts, per run, the detection of injected link faults on their observable
frames (:func:`link_detection`) and the frames right after a change of the fault labels: a frame at time
``t`` holds the ranges of the round before ``t`` while its label is that of the round starting at ``t``,
so the first frame after every label change carries the previous state's ranges
(:attr:`RunNumbers.false_alarm_pct_settled` leaves those frames out).

:func:`run_sweep` runs short runs of one constant node fault per bias level (the sweep scenarios of
:mod:`sim_harness.experiment`) and :func:`sim_harness.experiment.plot_detection_vs_bias` draws
``detection_vs_bias.png`` from it. ``python -m sim_harness.evidence_study OUT_DIR`` runs both and writes
``evidence_study.md``, ``evidence_study.json`` and the figure.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from agent.estimation import EstimatorConfig, Method
from agent.estimation.temporal import EvidenceConfig
from agent.replay import replay
from agent.tracker import FrameConfig
from firmware.faults import ReplyTimingFault
from protocol import logs
from sim_harness.experiment import SweepPoint, plot_detection_vs_bias, sweep_point
from sim_harness.scenarios import Scenario, get_scenario
from sim_harness.score import OBSERVABLE_SIGMA, Score, score_frames
from sim_harness.simulate import LinkKind, SimulationResult, simulate

__all__ = [
    "METHODS",
    "SCENARIOS",
    "RunNumbers",
    "frame_config",
    "link_detection",
    "run_numbers",
    "run_study",
    "run_sweep",
    "sweep_scenario",
]

SIGMA_M = 0.07
"""Range noise given to every method, metres (the scenarios' noise)."""
METHODS = ("glrt", "mlat+refine", "temporal")
"""Methods compared, in table order."""
SCENARIOS = ("paper-like", "nominal-nlos", "single-link", "two-faults")
"""Scenarios of the study."""


def frame_config(method: str, evidence: EvidenceConfig | None = None) -> FrameConfig:
    """The replay configuration of a study method.

    Raises:
        ValueError: an unknown method name.
    """
    if method == "glrt":
        return FrameConfig(estimator=EstimatorConfig(method=Method.GLRT, sigma=SIGMA_M))
    if method == "mlat+refine":
        return FrameConfig(estimator=EstimatorConfig(sigma=SIGMA_M))
    if method == "temporal":
        return FrameConfig(estimator=EstimatorConfig(sigma=SIGMA_M), evidence=evidence or EvidenceConfig())
    raise ValueError(f"unknown study method {method!r}; valid: {', '.join(METHODS)}")


@dataclass(frozen=True)
class RunNumbers:
    """The study's numbers of one (scenario, seed, method) run."""

    scenario: str
    seed: int
    method: str
    fault_frames: int
    """Frames with a labelled node fault."""
    right_pct: float | None
    """Right node (excluded set non-empty and within the faulty set), % of fault frames."""
    exact_pct: float | None
    """Excluded set equal to the faulty set, % of fault frames."""
    right_pct_observable: float | None
    """Right node, % of the fault frames at >= 5 sigma of observability."""
    right_pct_clear: float | None
    """Right node, % of the fault frames at >= 10 sigma."""
    nominal_frames: int
    """Frames without a labelled node fault."""
    false_alarm_pct: float | None
    """Nominal frames with an exclusion, %."""
    false_alarm_pct_settled: float | None
    """As ``false_alarm_pct`` without the first frame after each label change, %."""
    latency_median_s: float | None
    """Median onset latency of the detected fault intervals, seconds."""
    intervals_detected: str
    """Detected / all fault intervals."""
    nlos_excluded_pct: float
    """Frames with the NLOS node (5) excluded while it is not labelled faulty, % of all frames."""
    link_frames: int
    """(frame, injected link fault) pairs at >= 5 sigma of observability."""
    link_detected_pct: float | None
    """Of those, % where the frame reported the link."""
    node_exclusion_pct: float
    """Frames with any exclusion, % of all frames."""
    seconds: float
    """Time the replay took."""


def link_detection(
    result: SimulationResult, frames: Sequence[logs.FrameRecord], min_sigma: float = OBSERVABLE_SIGMA
) -> tuple[int, int]:
    """``(pairs, detected)``: (frame, injected link fault) pairs whose round is at least ``min_sigma``
    observable, and how many of them the frame reported, matching frames to rounds by time."""
    period = 1.0 / result.scenario.round_rate_hz
    faults: dict[int, set[tuple[str, str]]] = {}
    for rec in result.links:
        if rec.kind is LinkKind.FAULT:
            faults.setdefault(round(rec.t / period), set()).add((rec.a, rec.b))
    obs = {round(t / period): v for t, v in result.observability}
    pairs = detected = 0
    for frame in frames:
        r = round(frame.t / period)
        bad = faults.get(r)
        if not bad or obs.get(r, 0.0) < min_sigma:
            continue
        reported = {tuple(sorted(link, key=logs.natural_key)) for link in frame.links}
        pairs += len(bad)
        detected += len(bad & reported)
    return pairs, detected


def _settled_false_alarms(result: SimulationResult, frames: Sequence[logs.FrameRecord]) -> float | None:
    period = 1.0 / result.scenario.round_rate_hz
    label = {round(t / period): f for t, f in zip(result.round_times.tolist(), result.faulty, strict=True)}
    nominal = alarms = 0
    for frame in frames:
        r = round(frame.t / period)
        if r not in label or label[r] or label.get(r - 1, frozenset()) != label[r]:
            continue
        nominal += 1
        alarms += bool(frame.excluded)
    return 100.0 * alarms / nominal if nominal else None


def run_numbers(
    result: SimulationResult, method: str, frames: Sequence[logs.FrameRecord], seconds: float
) -> RunNumbers:
    """Score one replay of a simulated run."""
    truth = logs.Truth.from_rows(result.truth_rows())
    labels = logs.Labels.from_rows(result.label_rows())
    score: Score = score_frames(frames, truth, labels, result.sigma, observability=dict(result.observability))
    ob = score.observability
    period = 1.0 / result.scenario.round_rate_hz
    label = {round(t / period): f for t, f in zip(result.round_times.tolist(), result.faulty, strict=True)}
    nlos = sum(
        1 for f in frames if "5" in f.excluded and "5" not in label.get(round(f.t / period), frozenset())
    )
    pairs, detected = link_detection(result, frames)
    lat = score.latency
    return RunNumbers(
        scenario=result.scenario.name,
        seed=result.seed,
        method=method,
        fault_frames=score.fault.frames,
        right_pct=score.fault.right_pct,
        exact_pct=score.fault.exact_pct,
        right_pct_observable=None if ob is None else ob.right_pct_observable,
        right_pct_clear=None if ob is None else ob.right_pct_clear,
        nominal_frames=score.nominal.frames,
        false_alarm_pct=score.nominal.false_alarm_pct,
        false_alarm_pct_settled=_settled_false_alarms(result, frames),
        latency_median_s=lat.median_s,
        intervals_detected=f"{lat.detected}/{lat.intervals}",
        nlos_excluded_pct=100.0 * nlos / max(len(frames), 1),
        link_frames=pairs,
        link_detected_pct=100.0 * detected / pairs if pairs else None,
        node_exclusion_pct=100.0 * sum(1 for f in frames if f.excluded) / max(len(frames), 1),
        seconds=seconds,
    )


def replay_result(result: SimulationResult, config: FrameConfig) -> list[logs.FrameRecord]:
    """Replay a simulated run's measurements with ``config``."""
    log = logs.RangeLog(result.measurements, source=f"{result.scenario.name} seed {result.seed}")
    return list(replay(log, config))


def run_study(
    scenarios: Sequence[str] = SCENARIOS,
    seeds: Sequence[int] = (1, 2, 3),
    methods: Sequence[str] = METHODS,
    duration_s: float | None = None,
    evidence: EvidenceConfig | None = None,
) -> list[RunNumbers]:
    """Simulate, replay and score every (scenario, seed, method)."""
    out = []
    for name in scenarios:
        scenario: Scenario = get_scenario(name)
        if duration_s is not None:
            scenario = replace(scenario, duration_s=float(duration_s))
        for seed in seeds:
            result = simulate(scenario, seed)
            for method in methods:
                start = time.perf_counter()
                frames = replay_result(result, frame_config(method, evidence))
                out.append(run_numbers(result, method, frames, time.perf_counter() - start))
    return out


def _pool(values: Sequence[float | None], weights: Sequence[int]) -> float | None:
    pairs = [(v, w) for v, w in zip(values, weights, strict=True) if v is not None and w > 0]
    total = sum(w for _, w in pairs)
    return sum(v * w for v, w in pairs) / total if total else None


def summary_table(rows: Sequence[RunNumbers]) -> str:
    """A markdown table, one line per (scenario, method), pooled over seeds (frame-weighted)."""
    head = (
        "| scenario | method | seeds | right % fault | exact % fault | right % obs | right % clear "
        "| false alarm % (settled) | latency s (median of seeds) | NLOS node excl. % | link det. % obs "
        "| any excl. % |"
    )
    lines = [head, "|" + "---|" * 12]
    keys = list(dict.fromkeys((r.scenario, r.method) for r in rows))

    def f(v: float | None, d: int = 1) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{d}f}"

    for scenario, method in keys:
        rs = [r for r in rows if r.scenario == scenario and r.method == method]
        fault = [r.fault_frames for r in rs]
        nominal = [r.nominal_frames for r in rs]
        lat = [r.latency_median_s for r in rs if r.latency_median_s is not None]
        lines.append(
            f"| {scenario} | {method} | {len(rs)} | {f(_pool([r.right_pct for r in rs], fault))} | "
            f"{f(_pool([r.exact_pct for r in rs], fault))} | "
            f"{f(_pool([r.right_pct_observable for r in rs], fault))} | "
            f"{f(_pool([r.right_pct_clear for r in rs], fault))} | "
            f"{f(_pool([r.false_alarm_pct for r in rs], nominal), 2)} "
            f"({f(_pool([r.false_alarm_pct_settled for r in rs], nominal), 2)}) | "
            f"{f(float(np.median(lat)) if lat else None, 2)} | "
            f"{f(float(np.mean([r.nlos_excluded_pct for r in rs])), 2)} | "
            f"{f(_pool([r.link_detected_pct for r in rs], [r.link_frames for r in rs]))} | "
            f"{f(float(np.mean([r.node_exclusion_pct for r in rs])), 2)} |"
        )
    return "\n".join(lines)


SWEEP_BIASES_M = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0)
"""Bias levels of the sweep, metres."""
SWEEP_NODES = ("3", "4", "6", "7", "8")
"""Faulty node of each sweep repetition, in turn."""
SWEEP_ONSET_S = 1.5
"""Time the sweep's fault starts, seconds: a fault present from the first frame has no onset to see."""


def sweep_scenario(bias_m: float, node: str, duration_s: float, onset_s: float = SWEEP_ONSET_S) -> Scenario:
    """``paper-like`` with one constant reply-timing fault of ``bias_m`` on ``node`` from ``onset_s`` to the
    end instead of its fault plan (NLOS on node 5 kept)."""
    base = get_scenario("paper-like")
    return replace(
        base,
        name=f"sweep-bias-{bias_m:g}m-node-{node}",
        description=f"paper-like radio; node {node} ranges {bias_m:g} m long from {onset_s:g} s",
        duration_s=float(duration_s),
        faults=(ReplyTimingFault(node, float(bias_m), start_s=float(onset_s)),),
        fault_plan=None,
    )


def run_sweep(
    biases: Sequence[float] = SWEEP_BIASES_M,
    repetitions: int = 5,
    duration_s: float = 7.5,
    seed: int = 100,
    methods: Sequence[str] = METHODS,
    evidence: EvidenceConfig | None = None,
) -> list[SweepPoint]:
    """Detection of one constant node fault against its size: ``repetitions`` short runs per bias (node
    ``SWEEP_NODES[k % 5]``, seed ``seed + k``, the same for every bias; :func:`sweep_scenario`), every
    method on each."""
    base = get_scenario("paper-like")
    per_cell: dict[tuple[str, float], list[Score]] = {}
    for bias in biases:
        for k in range(repetitions):
            node = SWEEP_NODES[k % len(SWEEP_NODES)]
            result = simulate(sweep_scenario(bias, node, duration_s), seed + k)
            truth = logs.Truth.from_rows(result.truth_rows())
            labels = logs.Labels.from_rows(result.label_rows())
            for method in methods:
                frames = replay_result(result, frame_config(method, evidence))
                score = score_frames(
                    frames, truth, labels, base.sigma, observability=dict(result.observability)
                )
                per_cell.setdefault((method, bias), []).append(score)
    return [sweep_point(m, b, base.sigma, per_cell[(m, b)]) for m in methods for b in biases]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_harness.evidence_study OUT_DIR [--seeds 1 2 3] [--duration S] [--quick]``."""
    parser = argparse.ArgumentParser(prog="python -m sim_harness.evidence_study", description=__doc__)
    parser.add_argument("out", type=Path)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--duration", type=float, default=None, help="run length (default: the scenario's)")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--sweep-repetitions", type=int, default=5)
    parser.add_argument("--no-sweep", action="store_true")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows = run_study(args.scenarios, args.seeds, duration_s=args.duration)
    table = summary_table(rows)
    print(table)
    text = ["# Per-frame against accumulated evidence", "", table, ""]
    data: dict[str, object] = {"runs": [asdict(r) for r in rows]}
    if not args.no_sweep:
        points = run_sweep(repetitions=args.sweep_repetitions)
        plot_detection_vs_bias(points, args.out / "detection_vs_bias.png", SIGMA_M)
        data["sweep"] = [asdict(p) for p in points]
        text += [
            "| method | bias m | bias/sigma | right % | right % obs | other % |",
            "|---|---|---|---|---|---|",
        ]
        for p in points:
            text.append(
                f"| {p.method} | {p.bias_m:g} | {p.bias_sigma:.1f} | {_fmt(p.right_pct)} | "
                f"{_fmt(p.right_pct_observable)} | {_fmt(p.other_pct)} |"
            )
    (args.out / "evidence_study.md").write_text("\n".join(text) + "\n", encoding="utf-8")
    (args.out / "evidence_study.json").write_text(json.dumps(data, indent=1, default=str), encoding="utf-8")
    print(f"done in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return 0


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


if __name__ == "__main__":
    raise SystemExit(main())
