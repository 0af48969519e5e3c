"""The paper's experiment, reproduced in simulation: ``uwb-swarm experiment paper``.

:func:`run_paper_experiment` simulates the ``paper-like`` scenario (8 robots, half of the time one moving node
with a reply-timing bias of +0.3-1.5 m, NLOS on node 5's links), replays it with each method
(:data:`METHODS`), scores each against the truth, writes the report figures (:mod:`sim_harness.report`)
and a table of our numbers beside the paper's. A second part sweeps the size of a single constant fault
(:data:`SWEEP_BIASES_M`): short runs with one faulty node for the whole run, replayed with each method, give
the detection rate against bias/sigma and the share of misses that observability explains
(``detection_vs_bias.png``).

Files written to the output directory:

- ``run/``: the simulated run directory (``ranges.csv``, ``truth.csv``, ``labels.csv``, ...);
- ``frames-<method>.jsonl``: one frames file per method;
- the report figures and ``detection_vs_bias.png``;
- ``summary.json``: every score (``Score.to_dict``), the sweep, the paper's reference, timings;
- ``summary.md``: the comparison table and the sweep table.

The pure parts are :func:`summary_rows`, :func:`format_summary` and :func:`sweep_point`; the rest is the
shell that simulates, replays and writes.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent.estimation import EstimatorConfig, Method
from protocol import logs
from sim_harness.errors import HarnessError
from sim_harness.score import (
    CLEARLY_OBSERVABLE_SIGMA,
    OBSERVABLE_SIGMA,
    PAPER_REFERENCE,
    Score,
    ScoreError,
    score_frames,
    score_run,
)

__all__ = [
    "DEFAULT_DURATION_S",
    "METHODS",
    "PAPER_FAULT_SHARE_PCT",
    "PAPER_MEDIAN_ERROR_M",
    "QUICK_DURATION_S",
    "SCENARIO",
    "SWEEP_BIASES_M",
    "SWEEP_REPETITIONS",
    "ExperimentError",
    "ExperimentResult",
    "SummaryRow",
    "SweepPoint",
    "format_summary",
    "format_sweep",
    "method_file_name",
    "paper_rows",
    "plot_detection_vs_bias",
    "run_paper_experiment",
    "summary_rows",
    "sweep_point",
    "sweep_scenario",
]

SCENARIO = "paper-like"
"""The registered scenario the experiment simulates."""
METHODS = (Method.MLAT, Method.MLAT_REFINE, Method.GD)
"""Methods compared, in table order."""
DEFAULT_DURATION_S = 60.0
"""Length of the main run unless given, seconds (the scenario's own duration)."""
QUICK_DURATION_S = 14.0
"""Length of the main run with ``quick``, seconds: long enough for one fault episode."""
SWEEP_BIASES_M = (0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5)
"""Bias levels of the single-fault sweep, metres."""
QUICK_SWEEP_BIASES_M = (0.2, 1.0)
"""Bias levels of the sweep with ``quick``, metres."""
SWEEP_DURATION_S = 8.0
"""Length of each sweep run, seconds."""
QUICK_SWEEP_DURATION_S = 4.0
"""Length of each sweep run with ``quick``, seconds."""
SWEEP_NODES = ("3", "4", "6", "7", "8")
"""Faulty nodes of the sweep repetitions, used in turn (moving nodes other than the NLOS node 5)."""
SWEEP_REPETITIONS = 8
"""Sweep runs per bias level; repetition ``k`` has node ``SWEEP_NODES[k % 5]`` faulty and seed
``seed + 1 + k``. Every bias level uses the same repetitions (paired). How observable a node bias is
depends strongly on where the node stands (a node on the edge of the swarm absorbs much of it by appearing
further out), so the sweep pools several nodes and layouts."""
QUICK_SWEEP_REPETITIONS = 1
"""Sweep runs per bias level with ``quick``."""
QUICK_SWEEP_NODES = ("4",)
"""Faulty node of the quick sweep."""
PAPER_FAULT_SHARE_PCT = 50.0
"""Share of the paper's frames that were anomalous, in % (its confusion matrices' fault row sums to 50)."""
PAPER_MEDIAN_ERROR_M = 0.4
"""The paper's median position error, metres (nominal and anomalous data alike)."""


class ExperimentError(HarnessError):
    """The experiment could not run (bad arguments, a failed simulation, replay or scoring)."""


def method_file_name(method: Method) -> str:
    """``frames-<method>.jsonl`` with ``+`` spelled ``-`` (``frames-mlat-refine.jsonl``)."""
    return f"frames-{method.value.replace('+', '-')}.jsonl"


# -- results -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint:
    """Detection of one constant single-node fault of one size by one method, over the sweep repetitions."""

    method: str
    """Method name (a :class:`Method` value)."""
    bias_m: float
    """Range bias of the faulty node, metres."""
    bias_sigma: float
    """``bias_m`` over the range noise sigma."""
    fault_frames: int
    """Fault frames scored (every repetition together)."""
    right_pct: float | None
    """Fault frames where only faulty nodes were excluded, in % of the fault frames."""
    other_pct: float | None
    """Fault frames where an honest node was excluded, in %."""
    none_pct: float | None
    """Fault frames with nothing excluded, in %."""
    observable_pct: float | None
    """Fault frames with observability at least OBSERVABLE_SIGMA, in % of those with a known value."""
    right_pct_observable: float | None
    """Right, in % of the observable fault frames."""
    right_pct_clear: float | None
    """Right, in % of the fault frames with observability at least CLEARLY_OBSERVABLE_SIGMA."""
    misses: int
    """Fault frames with a known observability that are not right."""
    misses_explained_pct: float | None
    """Misses on frames with observability below OBSERVABLE_SIGMA, in % of the misses."""
    median_observability_sigma: float | None
    """Median observability of the fault frames, in sigma (median of the repetitions' medians)."""


@dataclass(frozen=True)
class SummaryRow:
    """One line of the comparison table (ours or the paper's). Percentages are None where not known."""

    label: str
    """Method name, or ``paper: <method>``."""
    fault_right_pct: float | None
    """Right, in % of the fault frames."""
    fault_other_pct: float | None
    """Other, in % of the fault frames."""
    fault_none_pct: float | None
    """None, in % of the fault frames."""
    all_right_pct: float | None
    """Right, in % of all frames (the paper's normalisation)."""
    all_other_pct: float | None
    """Other, in % of all frames."""
    all_none_pct: float | None
    """None, in % of all frames."""
    false_alarm_pct: float | None
    """Nominal frames with an exclusion, in % of the nominal frames."""
    false_alarms: int | None
    """Nominal frames with an exclusion."""
    nominal_frames: int | None
    """Nominal frames."""
    median_nominal_m: float | None
    """Median position error of the honest nodes on nominal frames, metres."""
    median_fault_m: float | None
    """Median position error of the honest nodes on fault frames, metres."""
    rmse_over_crb: float | None
    """RMSE of the honest nodes on all frames over the Cramer-Rao bound."""
    right_observable_pct: float | None
    """Right, in % of the fault frames observable at >= OBSERVABLE_SIGMA."""
    right_clear_pct: float | None
    """Right, in % of the fault frames observable at >= CLEARLY_OBSERVABLE_SIGMA."""


@dataclass(frozen=True)
class ExperimentResult:
    """What :func:`run_paper_experiment` did and found."""

    out_dir: Path
    """The output directory."""
    run_dir: Path
    """The simulated run directory."""
    seed: int
    """Seed of the main run."""
    duration_s: float
    """Length of the main run, seconds."""
    sigma: float | None
    """Range noise given to the estimators, metres (None: estimated per frame)."""
    scores: Mapping[str, Score]
    """Score of each method on the main run, by method name."""
    frames_paths: Mapping[str, Path]
    """Frames file of each method."""
    sweep: tuple[SweepPoint, ...]
    """The single-fault sweep, by method then bias."""
    figures: tuple[Path, ...]
    """Every figure written."""
    summary_json: Path
    """``summary.json``."""
    summary_md: Path
    """``summary.md``."""
    table: str
    """The comparison and sweep tables as Markdown (the content of ``summary.md``)."""
    replay_ms_per_frame: Mapping[str, float]
    """Mean replay time per frame of each method on the main run, milliseconds."""
    elapsed_s: float
    """Wall time of the whole experiment, seconds."""


# -- pure parts ----------------------------------------------------------------------------------------------


def summary_rows(scores: Mapping[str, Score]) -> list[SummaryRow]:
    """One table row per scored method, in the given order."""
    rows = []
    for name, s in scores.items():
        ob = s.observability
        rows.append(
            SummaryRow(
                label=name,
                fault_right_pct=s.fault.right_pct,
                fault_other_pct=s.fault.other_pct,
                fault_none_pct=s.fault.none_pct,
                all_right_pct=s.of_all_frames.right_pct,
                all_other_pct=s.of_all_frames.other_pct,
                all_none_pct=s.of_all_frames.none_pct,
                false_alarm_pct=s.nominal.false_alarm_pct,
                false_alarms=s.nominal.false_alarms,
                nominal_frames=s.nominal.frames,
                median_nominal_m=s.position.nominal.median_m,
                median_fault_m=s.position.fault.median_m,
                rmse_over_crb=s.position.overall.rmse_over_crb,
                right_observable_pct=None if ob is None else ob.right_pct_observable,
                right_clear_pct=None if ob is None else ob.right_pct_clear,
            )
        )
    return rows


def paper_rows() -> list[SummaryRow]:
    """The paper's published numbers as table rows: its confusion matrices (in % of all frames, half of
    them anomalous, no false alarms) and its median error of about 0.4 m; what it does not report is None."""
    rows = []
    for method, (right, other, none) in PAPER_REFERENCE.items():
        scale = 100.0 / PAPER_FAULT_SHARE_PCT
        rows.append(
            SummaryRow(
                label=f"paper: {method}",
                fault_right_pct=right * scale,
                fault_other_pct=other * scale,
                fault_none_pct=none * scale,
                all_right_pct=right,
                all_other_pct=other,
                all_none_pct=none,
                false_alarm_pct=0.0,
                false_alarms=None,
                nominal_frames=None,
                median_nominal_m=PAPER_MEDIAN_ERROR_M,
                median_fault_m=PAPER_MEDIAN_ERROR_M,
                rmse_over_crb=None,
                right_observable_pct=None,
                right_clear_pct=None,
            )
        )
    return rows


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _triple(a: float | None, b: float | None, c: float | None) -> str:
    return f"{_f(a, 0)} / {_f(b, 0)} / {_f(c, 0)}"


def format_summary(rows: Sequence[SummaryRow]) -> str:
    """The comparison table as Markdown."""
    header = (
        "| method | right / other / none, % of fault frames | same, % of all frames | false alarms "
        "(% of nominal frames) | honest median error nominal / fault [m] | RMSE / CRB | right on observable "
        f"(>= {OBSERVABLE_SIGMA:g} sigma) / clearly observable (>= {CLEARLY_OBSERVABLE_SIGMA:g} sigma) [%] |"
    )
    lines = [header, "|" + "---|" * 7]
    for r in rows:
        alarms = _f(r.false_alarm_pct)
        if r.false_alarms is not None and r.nominal_frames is not None:
            alarms = f"{alarms} ({r.false_alarms}/{r.nominal_frames})"
        paper = r.label.startswith("paper")
        median = (
            f"~{_f(r.median_nominal_m, 1)}"
            if paper
            else f"{_f(r.median_nominal_m, 3)} / {_f(r.median_fault_m, 3)}"
        )
        lines.append(
            f"| {r.label} | {_triple(r.fault_right_pct, r.fault_other_pct, r.fault_none_pct)} | "
            f"{_triple(r.all_right_pct, r.all_other_pct, r.all_none_pct)} | {alarms} | {median} | "
            f"{_f(r.rmse_over_crb, 2)} | {_f(r.right_observable_pct, 0)} / {_f(r.right_clear_pct, 0)} |"
        )
    return "\n".join(lines)


def format_sweep(points: Sequence[SweepPoint]) -> str:
    """The sweep as a Markdown table, one row per (method, bias)."""
    lines = [
        "| method | bias [m] | bias / sigma | fault frames | right / other / none [%] "
        "| observable frames [%] | right on observable [%] | misses explained by observability [%] |",
        "|" + "---|" * 8,
    ]
    for p in points:
        lines.append(
            f"| {p.method} | {p.bias_m:.2f} | {p.bias_sigma:.1f} | {p.fault_frames} | "
            f"{_triple(p.right_pct, p.other_pct, p.none_pct)} | {_f(p.observable_pct, 0)} | "
            f"{_f(p.right_pct_observable, 0)} | {_f(p.misses_explained_pct, 0)} |"
        )
    return "\n".join(lines)


def _count(pct: float | None, n: int) -> int:
    """The count behind a percentage of ``n`` (exact: the percentage was computed from it)."""
    return 0 if pct is None or n == 0 else round(pct * n / 100.0)


def _pct(part: int, whole: int) -> float | None:
    return 100.0 * part / whole if whole else None


def sweep_point(method: str, bias_m: float, sigma: float, scores: Sequence[Score]) -> SweepPoint:
    """Pool the scores of the repetitions of one (method, bias) cell of the sweep.

    Raises:
        ExperimentError: a score without observability values (the sweep needs them).
    """
    frames = right = other = none = 0
    known = observable = right_obs = clear = right_clear = misses = unexplained = 0
    medians = []
    for s in scores:
        ob = s.observability
        if ob is None:
            raise ExperimentError("a sweep run was scored without observability values")
        frames += s.fault.frames
        right += s.fault.right
        other += s.fault.other
        none += s.fault.none
        known += ob.frames
        observable += ob.observable_frames
        right_obs += _count(ob.right_pct_observable, ob.observable_frames)
        clear += ob.clear_frames
        right_clear += _count(ob.right_pct_clear, ob.clear_frames)
        misses += ob.misses
        unexplained += ob.misses_unobservable
        if ob.median_sigma is not None:
            medians.append(ob.median_sigma)
    return SweepPoint(
        method=method,
        bias_m=float(bias_m),
        bias_sigma=float(bias_m) / sigma,
        fault_frames=frames,
        right_pct=_pct(right, frames),
        other_pct=_pct(other, frames),
        none_pct=_pct(none, frames),
        observable_pct=_pct(observable, known),
        right_pct_observable=_pct(right_obs, observable),
        right_pct_clear=_pct(right_clear, clear),
        misses=misses,
        misses_explained_pct=_pct(unexplained, misses),
        median_observability_sigma=float(np.median(medians)) if medians else None,
    )


def sweep_scenario(base: Any, bias_m: float, node: str, duration_s: float) -> Any:
    """``base`` (a :class:`sim_harness.scenarios.Scenario`) with one constant reply-timing fault of
    ``bias_m`` on ``node`` for the whole run instead of its fault plan."""
    from firmware.faults import ReplyTimingFault

    return replace(
        base,
        name=f"{base.name}-bias-{bias_m:g}m-node-{node}",
        description=f"{base.description}; instead of the plan, node {node} ranges {bias_m:g} m long "
        "throughout",
        duration_s=float(duration_s),
        faults=(ReplyTimingFault(node, float(bias_m)),),
        fault_plan=None,
    )


# -- figure --------------------------------------------------------------------------------------------------


def plot_detection_vs_bias(points: Sequence[SweepPoint], path: str | Path, sigma: float) -> Path:
    """Write ``detection_vs_bias.png``: right-node detection against bias/sigma per method (all fault frames
    and observable ones), and the share of misses explained by observability."""
    from sim_harness.report import DPI, METHOD_COLOURS, pyplot

    plt = pyplot()

    methods = list(dict.fromkeys(p.method for p in points))
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12.5, 5.6))
    for k, m in enumerate(methods):
        pts = sorted((p for p in points if p.method == m), key=lambda p: p.bias_m)
        x = [p.bias_sigma for p in pts]
        colour = METHOD_COLOURS[k % len(METHOD_COLOURS)]

        def ys(attr: str, pts: list[SweepPoint] = pts) -> list[float]:
            return [np.nan if getattr(p, attr) is None else getattr(p, attr) for p in pts]

        ax1.plot(x, ys("right_pct"), "o-", color=colour, label=f"{m}: all fault frames")
        ax1.plot(
            x,
            ys("right_pct_observable"),
            "s--",
            color=colour,
            alpha=0.7,
            ms=4,
            label=f"{m}: observable frames (>= {OBSERVABLE_SIGMA:g} sigma)",
        )
        ax2.plot(x, ys("misses_explained_pct"), "o-", color=colour, label=f"{m}: misses [% of misses]")
    if points:
        first = sorted((p for p in points if p.method == methods[0]), key=lambda p: p.bias_m)
        ax2.plot(
            [p.bias_sigma for p in first],
            [np.nan if p.observable_pct is None else 100.0 - p.observable_pct for p in first],
            ":",
            color="black",
            lw=1.5,
            label="fault frames [% of fault frames]",
        )
    for ax in (ax1, ax2):
        ax.set_xlabel(f"fault bias / range noise sigma (sigma = {sigma * 100:.0f} cm)")
        ax.set_ylim(-3, 103)
        ax.grid(True, alpha=0.3)
        secondary = ax.secondary_xaxis("top", functions=(lambda v: v * sigma, lambda v: v / sigma))
        secondary.set_xlabel("fault bias [m]")
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, frameon=False)
    ax1.set_ylabel("faulty node excluded alone [% of fault frames]")
    ax1.set_title("Detection of one constant node fault", fontsize=11)
    ax2.set_ylabel(f"below {OBSERVABLE_SIGMA:g} sigma of observability [%]")
    ax2.set_title("Share of misses (and of fault frames) the fault leaves unobservable", fontsize=11)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# -- shell ---------------------------------------------------------------------------------------------------


@contextmanager
def _bar(enabled: bool, desc: str, unit: str) -> Iterator[Callable[[int, int], None]]:
    """A tqdm progress bar on stderr as a ``progress(done, total)`` callback (a no-op when disabled)."""
    if not enabled:
        yield lambda done, total: None
        return
    from tqdm import tqdm

    bar = tqdm(total=0, desc=desc, unit=unit, leave=False, file=sys.stderr, mininterval=0.5)

    def update(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
        bar.update(done - bar.n)

    try:
        yield update
    finally:
        bar.close()


def _replay(
    log: logs.RangeLog, method: Method, sigma: float | None, progress: Callable[[int, int], None] | None
) -> list[logs.FrameRecord]:
    from agent.replay import replay
    from agent.tracker import FrameConfig

    config = FrameConfig(estimator=EstimatorConfig(method=method, sigma=sigma))
    return list(replay(log, config, progress=progress))


def _sweep_job(
    base: Any, bias: float, node: str, seed: int, duration_s: float, sigma_est: float | None
) -> dict[str, Score]:
    """Simulate one sweep repetition and score every method on it (runs in a worker process)."""
    from sim_harness.simulate import simulate

    result = simulate(sweep_scenario(base, bias, node, duration_s), seed)
    log = logs.RangeLog(result.measurements, source=f"sweep bias {bias} m node {node} seed {seed}")
    truth = logs.Truth.from_rows(result.truth_rows())
    labels = logs.Labels.from_rows(result.label_rows())
    observability = dict(result.observability)
    return {
        method.value: score_frames(
            _replay(log, method, sigma_est, None), truth, labels, base.sigma, observability=observability
        )
        for method in METHODS
    }


def _sweep(
    base: Any,
    biases: Sequence[float],
    repetitions: Sequence[tuple[str, int]],
    duration_s: float,
    sigma_est: float | None,
    progress: bool,
    workers: int,
) -> list[SweepPoint]:
    """Run every (bias, repetition) job, in ``workers`` processes when more than one."""
    jobs = [(b, node, s) for b in biases for node, s in repetitions]
    per_cell: dict[tuple[str, float], list[Score]] = {}

    def collect(bias: float, scores: Mapping[str, Score]) -> None:
        for method, score in scores.items():
            per_cell.setdefault((method, bias), []).append(score)

    with _bar(progress, "bias sweep", "run") as update:
        if workers <= 1:
            for done, (bias, node, s) in enumerate(jobs, 1):
                collect(bias, _sweep_job(base, bias, node, s, duration_s, sigma_est))
                update(done, len(jobs))
        else:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {
                    pool.submit(_sweep_job, base, bias, node, s, duration_s, sigma_est): bias
                    for bias, node, s in jobs
                }
                for done, future in enumerate(as_completed(futures), 1):
                    collect(futures[future], future.result())
                    update(done, len(jobs))
    return [sweep_point(m.value, b, base.sigma, per_cell[(m.value, b)]) for m in METHODS for b in biases]


def run_paper_experiment(
    out_dir: str | Path,
    seed: int = 0,
    duration_s: float | None = None,
    progress: bool = True,
    *,
    quick: bool = False,
    sigma_auto: bool = False,
    biases_m: Sequence[float] | None = None,
    workers: int | None = None,
) -> ExperimentResult:
    """Run the paper's experiment in simulation and write its files to ``out_dir`` (see the module docstring).

    Args:
        out_dir: output directory (created; files in it are replaced).
        seed: seed of the main run; sweep repetition ``k`` uses ``seed + 1 + k``.
        duration_s: length of the main run in seconds (default :data:`DEFAULT_DURATION_S`, or
            :data:`QUICK_DURATION_S` with ``quick``).
        progress: show progress bars on stderr.
        quick: a short run and a two-level sweep of one repetition (for tests and smoke runs).
        sigma_auto: let the estimators estimate the range noise per frame instead of giving them the
            scenario's sigma.
        biases_m: bias levels of the sweep in metres (default :data:`SWEEP_BIASES_M`, or
            :data:`QUICK_SWEEP_BIASES_M` with ``quick``); empty to skip the sweep.
        workers: processes for the sweep (default: two when the machine has them, one with ``quick``).

    Raises:
        ExperimentError: a bad argument, or a step that failed (the message names it).
    """
    from sim_harness.report import ReportError, write_report
    from sim_harness.scenarios import ScenarioError, get_scenario
    from sim_harness.simulate import simulate, write_run

    started = time.perf_counter()
    if duration_s is None:
        duration_s = QUICK_DURATION_S if quick else DEFAULT_DURATION_S
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise ExperimentError(f"duration must be a positive number of seconds, got {duration_s!r}")
    biases = tuple(QUICK_SWEEP_BIASES_M if quick else SWEEP_BIASES_M) if biases_m is None else tuple(biases_m)
    if any(not (math.isfinite(b) and b > 0) for b in biases):
        raise ExperimentError(f"sweep biases must be positive metres, got {list(biases)}")
    out = Path(out_dir)
    run_dir = out / "run"
    try:
        out.mkdir(parents=True, exist_ok=True)
        base = get_scenario(SCENARIO)
        scenario = replace(base, duration_s=float(duration_s))
        with _bar(progress, f"simulate {SCENARIO}", "round") as update:
            result = simulate(scenario, seed, update)
        write_run(result, run_dir)
    except (ScenarioError, OSError) as exc:
        raise ExperimentError(f"simulation of {SCENARIO} failed: {exc}") from exc
    sigma_est = None if sigma_auto else scenario.sigma

    log = logs.RangeLog(result.measurements, source=str(run_dir / "ranges.csv"))
    frames_paths: dict[str, Path] = {}
    scores: dict[str, Score] = {}
    timing: dict[str, float] = {}
    for method in METHODS:
        t0 = time.perf_counter()
        with _bar(progress, f"replay {method.value}", "frame") as update:
            frames = _replay(log, method, sigma_est, update)
        timing[method.value] = 1000.0 * (time.perf_counter() - t0) / max(1, len(frames))
        path = out / method_file_name(method)
        try:
            logs.write_frames(path, frames)
            scores[method.value] = score_run(run_dir, path)
        except (OSError, ValueError, ScoreError) as exc:
            raise ExperimentError(f"replay or scoring of {method.value} failed: {exc}") from exc
        frames_paths[method.value] = path

    try:
        figures = write_report(run_dir, frames_paths, out, scores=scores)
    except ReportError as exc:
        raise ExperimentError(f"report figures failed: {exc}") from exc

    sweep_duration = QUICK_SWEEP_DURATION_S if quick else SWEEP_DURATION_S
    sweep_nodes = QUICK_SWEEP_NODES if quick else SWEEP_NODES
    n_reps = QUICK_SWEEP_REPETITIONS if quick else SWEEP_REPETITIONS
    repetitions = [(sweep_nodes[k % len(sweep_nodes)], seed + 1 + k) for k in range(n_reps)]
    if workers is None:
        workers = 1 if quick else min(2, os.cpu_count() or 1)
    sweep: list[SweepPoint] = []
    if biases:
        try:
            sweep = _sweep(base, biases, repetitions, sweep_duration, sigma_est, progress, workers)
        except (ScenarioError, ScoreError, ValueError) as exc:
            raise ExperimentError(f"bias sweep failed: {exc}") from exc
        figures.append(plot_detection_vs_bias(sweep, out / "detection_vs_bias.png", scenario.sigma))

    rows = summary_rows(scores) + paper_rows()
    sigma_note = "estimated per frame" if sigma_auto else f"given as {scenario.sigma} m"
    table = "\n".join(
        [
            f"# Paper experiment: {SCENARIO}, seed {seed}, {duration_s:g} s, sigma {sigma_note}",
            "",
            "Fault classes per the paper: right = only labelled faulty nodes excluded; other = an honest "
            "node excluded; none = nothing excluded. The paper's rows are its published confusion matrices "
            f"(half of its frames anomalous, so % of fault frames = 2 x % of all frames) and its median "
            f"error of about {PAPER_MEDIAN_ERROR_M} m.",
            "",
            format_summary(rows),
            "",
            f"## Single constant fault against bias ({n_reps} runs of {sweep_duration:g} s per level; "
            f"faulty node, seed: {', '.join(f'{n}, {s}' for n, s in repetitions)})",
            "",
            format_sweep(sweep) if sweep else "(sweep skipped)",
            "",
            "Replay time per frame [ms]: " + ", ".join(f"{m} {v:.1f}" for m, v in timing.items()),
        ]
    )
    elapsed = time.perf_counter() - started
    summary_md = out / "summary.md"
    summary_json = out / "summary.json"
    data = {
        "scenario": SCENARIO,
        "seed": seed,
        "duration_s": float(duration_s),
        "sigma_m": scenario.sigma,
        "sigma_mode": "auto" if sigma_auto else "given",
        "quick": quick,
        "methods": {name: s.to_dict() for name, s in scores.items()},
        "table": [asdict(r) for r in rows],
        "paper_reference": {
            "confusion_pct_of_all_frames": {
                m: dict(zip(("right", "other", "none"), v, strict=True)) for m, v in PAPER_REFERENCE.items()
            },
            "fault_share_pct": PAPER_FAULT_SHARE_PCT,
            "false_alarm_pct": 0.0,
            "median_error_m": PAPER_MEDIAN_ERROR_M,
        },
        "sweep": {
            "duration_s": sweep_duration,
            "repetitions": [{"node": n, "seed": s} for n, s in repetitions],
            "biases_m": list(biases),
            "points": [asdict(p) for p in sweep],
        },
        "replay_ms_per_frame": timing,
        "figures": [p.name for p in figures],
        "elapsed_s": elapsed,
    }
    try:
        summary_md.write_text(table + "\n", encoding="utf-8")
        summary_json.write_text(json.dumps(_finite_json(data), indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        raise ExperimentError(f"cannot write the summary: {exc}") from exc
    return ExperimentResult(
        out_dir=out,
        run_dir=run_dir,
        seed=seed,
        duration_s=float(duration_s),
        sigma=sigma_est,
        scores=scores,
        frames_paths=frames_paths,
        sweep=tuple(sweep),
        figures=tuple(figures),
        summary_json=summary_json,
        summary_md=summary_md,
        table=table,
        replay_ms_per_frame=timing,
        elapsed_s=elapsed,
    )


def _finite_json(value: Any) -> Any:
    """JSON data with non-finite floats as None."""
    if isinstance(value, dict):
        return {str(k): _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
