"""Figures of estimation runs: trajectories, position errors, confusion matrices and anomaly scores.

The library call is :func:`write_report` (a run directory, one ``frames.jsonl`` per method, an output
directory in; PNG paths out). The data behind each figure comes from pure functions that are usable on
their own: :func:`align_to_truth` (estimates aligned to ground truth frame by frame), :func:`score_series`
(per-node anomaly scores over time), :func:`fault_intervals` (labelled fault intervals) and
:func:`confusion_matrix` (the paper's classes as a 2 x 3 table). Plotting uses matplotlib's Agg backend and
is imported only when a figure is drawn, so importing this module stays cheap.

Figures written by :func:`write_report`:

- ``trajectories.png``: true paths and aligned estimates, one colour per node, one panel per method; the
  estimates of a labelled faulty node during its fault frames are marked.
- ``errors_by_method.png``: box plots of the honest nodes' position error per method, nominal and fault
  frames side by side, with the paper's median error and the Cramer-Rao bound for reference.
- ``errors_by_node.png``: the same per node and method, nominal frames above, fault frames below.
- ``confusion.png``: per method, the fault/nominal frames against what was excluded (right node, other
  node, none) in % of all frames, next to the paper's published matrices.
- ``scores.png``: per-node anomaly scores over time with the labelled fault intervals shaded and the
  frames where a node was excluded marked.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agent.argtypes import positive_float
from agent.estimation import DegenerateGeometryError, align_rigid
from protocol import logs
from sim_harness.errors import HarnessError
from sim_harness.score import (
    MIN_NODES_FOR_ERROR,
    PAPER_REFERENCE,
    Score,
    ScoreError,
    planar,
    score_run,
)

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "CONFUSION_COLUMNS",
    "CONFUSION_ROWS",
    "DPI",
    "FIGURE_NAMES",
    "PAPER_CONFUSION",
    "PAPER_MEDIAN_ERROR_M",
    "PAPER_NOMINAL_PCT",
    "AlignedFrames",
    "FaultInterval",
    "ReportError",
    "ReportInputError",
    "ScoreSeries",
    "add_report",
    "align_to_truth",
    "confusion_matrix",
    "fault_intervals",
    "load_inputs",
    "node_colours",
    "parse_frames_args",
    "run_report",
    "score_series",
    "write_report",
]

DPI = 110
"""Resolution of every figure, dots per inch."""
FIGURE_NAMES = ("trajectories", "errors_by_method", "errors_by_node", "confusion", "scores")
"""File stems of the figures :func:`write_report` writes, in order."""
PAPER_MEDIAN_ERROR_M = 0.4
"""The paper's median position error of the honest nodes, metres (both methods, with and without faults)."""
CONFUSION_ROWS = ("fault frames", "nominal frames")
"""Rows of :func:`confusion_matrix`: what the labels say."""
CONFUSION_COLUMNS = ("right node", "other node", "none")
"""Columns of :func:`confusion_matrix`: what was excluded (the paper's order: Byzantine, other, none)."""
PAPER_NOMINAL_PCT = 50.0
"""The paper's nominal frames with nothing excluded, in % of all frames (no false alarms in either method;
its fault-frame cells are rounded and need not sum to the other 50 %)."""
PAPER_CONFUSION: Mapping[str, np.ndarray] = {
    method: np.array([[right, other, none], [0.0, 0.0, PAPER_NOMINAL_PCT]])
    for method, (right, other, none) in PAPER_REFERENCE.items()
}
"""The paper's confusion matrices in % of all frames, laid out as :func:`confusion_matrix`."""


class ReportError(HarnessError):
    """Base class of the errors raised while writing a report."""


class ReportInputError(ReportError, ValueError):
    """A report input is missing or malformed (a run directory, a frames file, an argument)."""


# -- data behind the figures ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class AlignedFrames:
    """One method's estimates aligned to ground truth, one row per (frame, placed node with truth).

    Each frame is aligned by the best rigid transform (with reflection) of its honest placed nodes onto
    their true positions; the same transform moves the frame's faulty nodes. Frames with fewer than
    :data:`sim_harness.score.MIN_NODES_FOR_ERROR` honest placed nodes are left out. ``M`` rows.
    """

    t: np.ndarray
    """(M,) frame time, seconds."""
    node: np.ndarray
    """(M,) node id (str objects)."""
    estimated: np.ndarray
    """(M, 2) aligned estimated position, metres."""
    true: np.ndarray
    """(M, 2) true position, metres."""
    error: np.ndarray
    """(M,) distance between the aligned estimate and the truth, metres."""
    fault_frame: np.ndarray
    """(M,) bool: the frame has a non-empty labelled faulty set."""
    faulty: np.ndarray
    """(M,) bool: this node is labelled faulty in this frame."""
    excluded: np.ndarray
    """(M,) bool: the frame excluded this node."""
    frames: int
    """Frames aligned."""
    frames_skipped: int
    """Frames left out for too few honest placed nodes (or a degenerate layout)."""

    @property
    def honest(self) -> np.ndarray:
        """(M,) bool: rows of nodes not labelled faulty in their frame."""
        return ~self.faulty

    def nodes(self) -> tuple[str, ...]:
        """Every node with at least one row, in natural order."""
        return tuple(sorted(set(self.node.tolist()), key=logs.natural_key))


@dataclass(frozen=True)
class ScoreSeries:
    """One node's anomaly score over the frames. ``K`` frames in which the node has a finite score."""

    t: np.ndarray
    """(K,) frame time, seconds."""
    score: np.ndarray
    """(K,) anomaly score (higher is more suspicious)."""
    excluded: np.ndarray
    """(K,) bool: the frame excluded this node."""


@dataclass(frozen=True)
class FaultInterval:
    """A maximal run of frames with the same non-empty labelled faulty set."""

    start: float
    """Time of the first frame of the run, seconds."""
    end: float
    """Time of the last frame of the run plus one frame period, seconds."""
    nodes: frozenset[str]
    """The labelled faulty nodes."""


class _NoLabels:
    """Labels of a run without ``labels.csv``: nothing is ever faulty."""

    def faulty_at(self, t: float) -> frozenset[str]:
        return frozenset()


def align_to_truth(frames: Sequence[Any], truth: Any, labels: Any) -> AlignedFrames:
    """Align every frame's estimates to the ground truth (see :class:`AlignedFrames`).

    Args:
        frames: frame records (``t``, ``positions``, ``excluded``), any order; rows come out in time order.
        truth: ``truth.at(t)`` gives ``{node: position}``.
        labels: ``labels.faulty_at(t)`` gives the labelled faulty set.
    """
    cols: dict[str, list[Any]] = {k: [] for k in ("t", "node", "est", "true", "fault", "faulty", "excl")}
    aligned = skipped = 0
    for frame in sorted(frames, key=lambda f: float(f.t)):
        t = float(frame.t)
        fset = frozenset(labels.faulty_at(t))
        true_pos = {n: p for n, p in ((n, planar(p)) for n, p in truth.at(t).items()) if p is not None}
        est_pos = {n: p for n, p in ((n, planar(frame.positions.get(n))) for n in true_pos) if p is not None}
        nodes = sorted(est_pos, key=logs.natural_key)
        honest = [n for n in nodes if n not in fset]
        if len(honest) < MIN_NODES_FOR_ERROR:
            skipped += 1
            continue
        try:
            rot, trans = align_rigid(
                np.array([est_pos[n] for n in honest]),
                np.array([true_pos[n] for n in honest]),
                reflection=True,
            )
        except DegenerateGeometryError:
            skipped += 1
            continue
        aligned += 1
        excluded = frozenset(frame.excluded)
        est = np.array([est_pos[n] for n in nodes]) @ rot.T + trans
        for n, p in zip(nodes, est, strict=True):
            cols["t"].append(t)
            cols["node"].append(n)
            cols["est"].append(p)
            cols["true"].append(true_pos[n])
            cols["fault"].append(bool(fset))
            cols["faulty"].append(n in fset)
            cols["excl"].append(n in excluded)
    est_arr = np.array(cols["est"], dtype=float).reshape(-1, 2)
    true_arr = np.array(cols["true"], dtype=float).reshape(-1, 2)
    return AlignedFrames(
        t=np.array(cols["t"], dtype=float),
        node=np.array(cols["node"], dtype=object),
        estimated=est_arr,
        true=true_arr,
        error=np.linalg.norm(est_arr - true_arr, axis=1),
        fault_frame=np.array(cols["fault"], dtype=bool),
        faulty=np.array(cols["faulty"], dtype=bool),
        excluded=np.array(cols["excl"], dtype=bool),
        frames=aligned,
        frames_skipped=skipped,
    )


def score_series(frames: Sequence[Any]) -> dict[str, ScoreSeries]:
    """Per-node anomaly scores over time from frame records (``t``, ``scores``, ``excluded``), by node in
    natural order; frames where a node has no finite score are left out of its series."""
    rows: dict[str, list[tuple[float, float, bool]]] = {}
    for frame in sorted(frames, key=lambda f: float(f.t)):
        excluded = frozenset(frame.excluded)
        for node, value in frame.scores.items():
            s = float(value)
            if math.isfinite(s):
                rows.setdefault(node, []).append((float(frame.t), s, node in excluded))
    out: dict[str, ScoreSeries] = {}
    for node in sorted(rows, key=logs.natural_key):
        t, s, e = zip(*rows[node], strict=True)
        out[node] = ScoreSeries(np.array(t), np.array(s), np.array(e, dtype=bool))
    return out


def fault_intervals(times: Sequence[float] | np.ndarray, labels: Any) -> list[FaultInterval]:
    """The labelled fault intervals at the given frame times (any order), in time order."""
    ts = np.unique(np.asarray(times, dtype=float))
    if ts.size == 0:
        return []
    period = float(np.median(np.diff(ts))) if ts.size > 1 else 0.0
    out: list[FaultInterval] = []
    current: frozenset[str] = frozenset()
    start = last = 0.0
    for t in ts.tolist():
        fset = frozenset(labels.faulty_at(t))
        if fset != current:
            if current:
                out.append(FaultInterval(start, last + period, current))
            current, start = fset, t
        last = t
    if current:
        out.append(FaultInterval(start, last + period, current))
    return out


def confusion_matrix(score: Score) -> np.ndarray:
    """The paper's confusion matrix of a score: (2, 3) in % of all frames.

    Rows :data:`CONFUSION_ROWS` (fault, nominal), columns :data:`CONFUSION_COLUMNS` (right node, other
    node, none). On nominal frames every exclusion is of an honest node, so the nominal row's "right node"
    cell is 0 and false alarms count as "other node". The six cells sum to 100 (all zeros without frames).
    """
    total = score.frames
    if total == 0:
        return np.zeros((2, 3))
    fc = score.fault
    nm = score.nominal
    counts = np.array(
        [[fc.right, fc.other, fc.none], [0, nm.false_alarms, nm.frames - nm.false_alarms]], dtype=float
    )
    return 100.0 * counts / total


# -- inputs --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Inputs:
    """Everything a report reads, loaded and checked."""

    truth: Any
    labels: Any
    frames: dict[str, logs.FrameList]
    scores: dict[str, Score]


def load_inputs(
    run_dir: str | Path,
    frames_paths: Mapping[str, str | Path],
    sigma: float | None = None,
    scores: Mapping[str, Score] | None = None,
) -> _Inputs:
    """Read a run directory's truth and labels, every frames file, and score each method.

    Raises:
        ReportInputError: no frames files, a missing run directory, ``truth.csv`` or frames file, a file that
            cannot be read, or a frames file without frames.
    """
    run_dir = Path(run_dir)
    if not frames_paths:
        raise ReportInputError("no frames files given: pass at least one method's frames.jsonl")
    if not run_dir.is_dir():
        raise ReportInputError(f"run directory {run_dir} does not exist")
    truth_path = run_dir / "truth.csv"
    if not truth_path.is_file():
        raise ReportInputError(f"{truth_path} is missing: a report needs the run's ground truth")
    labels_path = run_dir / "labels.csv"
    try:
        truth = logs.read_truth(truth_path)
        labels = logs.read_labels(labels_path) if labels_path.is_file() else _NoLabels()
    except (OSError, ValueError) as exc:
        raise ReportInputError(f"cannot read the ground truth of {run_dir}: {exc}") from exc
    frames: dict[str, logs.FrameList] = {}
    out_scores: dict[str, Score] = {}
    for name, path in frames_paths.items():
        path = Path(path)
        if not path.is_file():
            raise ReportInputError(f"frames file {path} (method {name!r}) does not exist")
        try:
            frames[name] = logs.read_frames(path, skip_bad=True)
        except (OSError, ValueError) as exc:
            raise ReportInputError(f"cannot read frames of method {name!r}: {exc}") from exc
        if not frames[name]:
            raise ReportInputError(f"frames file {path} (method {name!r}) holds no frames")
        if scores is not None and name in scores:
            out_scores[name] = scores[name]
            continue
        try:
            out_scores[name] = score_run(run_dir, path, sigma=sigma)
        except ScoreError as exc:
            raise ReportInputError(f"cannot score method {name!r}: {exc}") from exc
    return _Inputs(truth, labels, frames, out_scores)


def write_report(
    run_dir: str | Path,
    frames_paths: Mapping[str, str | Path],
    out_dir: str | Path,
    sigma: float | None = None,
    *,
    trajectory_methods: Sequence[str] | None = None,
    scores: Mapping[str, Score] | None = None,
) -> list[Path]:
    """Write the report figures (see the module docstring) for one run and several methods.

    Args:
        run_dir: run directory with ``truth.csv`` (required), ``labels.csv``, ``observability.csv`` and
            ``meta.json`` (optional).
        frames_paths: method label -> ``frames.jsonl``, in the order the methods are shown.
        out_dir: directory for the PNG files (created).
        sigma: range noise in metres for the Cramer-Rao bound (default: ``meta.json``, else 0.07).
        trajectory_methods: methods drawn in ``trajectories.png`` (default: all).
        scores: already computed scores per method label (others are computed from the files).

    Returns:
        The paths written, in :data:`FIGURE_NAMES` order.

    Raises:
        ReportInputError: missing or malformed inputs, or an unknown trajectory method.
    """
    inputs = load_inputs(run_dir, frames_paths, sigma=sigma, scores=scores)
    methods = list(inputs.frames)
    chosen = methods if trajectory_methods is None else list(trajectory_methods)
    unknown = [m for m in chosen if m not in inputs.frames]
    if unknown or not chosen:
        raise ReportInputError(f"trajectory methods {unknown or chosen} are not among the methods {methods}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportInputError(f"cannot create output directory {out}: {exc}") from exc

    aligned = {m: align_to_truth(f, inputs.truth, inputs.labels) for m, f in inputs.frames.items()}
    all_times = np.concatenate([[float(fr.t) for fr in f] for f in inputs.frames.values()])
    intervals = fault_intervals(all_times, inputs.labels)
    nodes = sorted(
        {str(n) for a in aligned.values() for n in a.node.tolist()}
        | {n for f in inputs.frames.values() for fr in f for n in fr.scores},
        key=logs.natural_key,
    )
    colours = node_colours(nodes)

    plt = pyplot()
    drawers: dict[str, Callable[[], Figure]] = {
        "trajectories": lambda: _plot_trajectories({m: aligned[m] for m in chosen}, colours),
        "errors_by_method": lambda: _plot_errors_by_method(aligned, inputs.scores),
        "errors_by_node": lambda: _plot_errors_by_node(aligned, nodes),
        "confusion": lambda: _plot_confusion(inputs.scores),
        "scores": lambda: _plot_scores(inputs.frames, intervals, colours),
    }
    written: list[Path] = []
    for name in FIGURE_NAMES:
        fig = drawers[name]()
        path = out / f"{name}.png"
        try:
            fig.savefig(path, dpi=DPI)
        except OSError as exc:
            raise ReportInputError(f"cannot write {path}: {exc}") from exc
        finally:
            plt.close(fig)
        written.append(path)
    return written


# -- plotting ------------------------------------------------------------------------------------------------


PLOT_EXTRA = "plot"
"""The optional dependencies that draw figures: ``pip install 'uwb-swarm[plot]'`` (a robot needs none)."""


class PlottingUnavailableError(ReportError):
    """matplotlib is not installed: figures cannot be drawn."""


def pyplot() -> Any:
    """matplotlib.pyplot on the non-interactive Agg backend.

    Raises:
        PlottingUnavailableError: matplotlib is not installed (it comes with the ``plot`` extra).
    """
    try:
        import matplotlib
    except ImportError as exc:
        raise PlottingUnavailableError(
            f"drawing figures needs matplotlib: install the {PLOT_EXTRA!r} extra "
            f"(pip install 'uwb-swarm[{PLOT_EXTRA}]')"
        ) from exc

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def node_colours(nodes: Sequence[str]) -> dict[str, Any]:
    """A distinct colour per node (tab10, then tab20 for larger swarms), stable for a given node list."""
    pyplot()  # matplotlib, or a clear error naming the extra
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if len(nodes) <= 10 else "tab20"]
    return {node: cmap(k % cmap.N) for k, node in enumerate(nodes)}


METHOD_COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2")
"""Colours of the methods in the comparison figures, in method order."""
NOMINAL_COLOUR = "#4c72b0"
FAULT_COLOUR = "#dd8452"


def _plot_trajectories(aligned: Mapping[str, AlignedFrames], colours: Mapping[str, Any]) -> Figure:
    plt = pyplot()
    from matplotlib.lines import Line2D

    n = len(aligned)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n + 1.6, 5.4), squeeze=False, sharex=True, sharey=True)
    for ax, (method, a) in zip(axes[0], aligned.items(), strict=True):
        for node in a.nodes():
            rows = a.node == node
            colour = colours.get(node, "grey")
            order = np.argsort(a.t[rows], kind="stable")
            true = a.true[rows][order]
            ax.plot(true[:, 0], true[:, 1], "-", color=colour, lw=1.6, alpha=0.55)
            est = a.estimated[rows]
            ok = ~a.faulty[rows]
            ax.scatter(est[ok, 0], est[ok, 1], s=5, color=colour, alpha=0.6, linewidths=0)
            bad = a.faulty[rows]
            if bad.any():
                ax.scatter(est[bad, 0], est[bad, 1], s=22, marker="x", color="black", linewidths=0.9)
            ax.annotate(
                node,
                true[-1],
                textcoords="offset points",
                xytext=(4, 4),
                fontsize=9,
                color=colour,
                fontweight="bold",
            )
        ax.set_title(f"{method}: {a.frames} frames aligned to truth")
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("y [m]")
    handles = [
        Line2D([], [], color="grey", lw=1.6, alpha=0.7, label="true path"),
        Line2D([], [], color="grey", marker="o", ls="", ms=3, label="estimate (aligned)"),
        Line2D(
            [],
            [],
            color="black",
            marker="x",
            ls="",
            ms=6,
            label="estimate of the faulty node\nduring its fault",
        ),
    ]
    handles += [
        Line2D([], [], color=c, marker="s", ls="", ms=7, label=f"node {node}") for node, c in colours.items()
    ]
    fig.legend(handles=handles, loc="center right", fontsize=9, frameon=False)
    fig.suptitle("Estimated vs true trajectories (each frame rigidly aligned on its honest nodes)")
    fig.tight_layout(rect=(0, 0, 1 - 1.5 / fig.get_figwidth(), 1))
    return fig


def _box(
    ax: Axes, data: Sequence[np.ndarray], positions: Sequence[float], colours: Sequence[Any], width: float
):
    """Box plots with whiskers at the 5th and 95th percentiles and no outlier markers; empty data skipped."""
    keep = [k for k, d in enumerate(data) if len(d)]
    if not keep:
        return
    parts = ax.boxplot(
        [data[k] for k in keep],
        positions=[positions[k] for k in keep],
        widths=width,
        whis=(5, 95),
        showfliers=False,
        patch_artist=True,
        medianprops={"color": "black", "lw": 1.4},
    )
    for patch, k in zip(parts["boxes"], keep, strict=True):
        patch.set_facecolor(colours[k])
        patch.set_alpha(0.85)


def _plot_errors_by_method(aligned: Mapping[str, AlignedFrames], scores: Mapping[str, Score]) -> Figure:
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    methods = list(aligned)
    fig, ax = plt.subplots(figsize=(2.3 * len(methods) + 3.5, 4.8))
    width = 0.34
    ymax = 0.0
    for k, m in enumerate(methods):
        a = aligned[m]
        nominal = a.error[a.honest & ~a.fault_frame]
        fault = a.error[a.honest & a.fault_frame]
        pos = [k - width / 2 - 0.02, k + width / 2 + 0.02]
        _box(ax, [nominal, fault], pos, [NOMINAL_COLOUR, FAULT_COLOUR], width)
        for x, d in zip(pos, (nominal, fault), strict=True):
            if len(d):
                top = float(np.percentile(d, 95))
                ymax = max(ymax, top)
                ax.annotate(
                    f"{np.median(d):.3f}",
                    (x, top),
                    textcoords="offset points",
                    xytext=(0, 3),
                    ha="center",
                    fontsize=8,
                    bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5},
                )
        crb = scores[m].position.overall.crb_rms_m if m in scores else None
        if crb:
            ax.hlines(crb, k - 0.45, k + 0.45, colors="grey", linestyles=":", lw=1.5)
    ax.axhline(PAPER_MEDIAN_ERROR_M, color="black", ls="--", lw=1.0)
    ymax = max(ymax * 1.12, PAPER_MEDIAN_ERROR_M * 1.15)
    ax.set_ylim(0, ymax)
    ax.set_xticks(range(len(methods)))
    ax.set_xticklabels(methods)
    ax.set_xlim(-0.6, len(methods) - 0.4)
    ax.set_xlabel("method")
    ax.set_ylabel("position error of honest nodes [m]")
    ax.set_title(
        "Honest nodes' position error after rigid alignment\n(box: quartiles, whiskers: 5-95 %, "
        "number: median)",
        fontsize=11,
    )
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(
        handles=[
            Patch(facecolor=NOMINAL_COLOUR, label="nominal frames"),
            Patch(facecolor=FAULT_COLOUR, label="fault frames"),
            Line2D([], [], color="black", ls="--", label=f"paper median ≈ {PAPER_MEDIAN_ERROR_M} m"),
            Line2D([], [], color="grey", ls=":", lw=1.5, label="Cramer-Rao bound (RMS)"),
        ],
        loc="upper left",
        bbox_to_anchor=(1.01, 1.0),
        fontsize=9,
        frameon=False,
    )
    fig.tight_layout()
    return fig


def _plot_errors_by_node(aligned: Mapping[str, AlignedFrames], nodes: Sequence[str]) -> Figure:
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    methods = list(aligned)
    n_m = len(methods)
    fig, axes = plt.subplots(
        2, 1, figsize=(max(7.0, 0.9 * len(nodes) * max(n_m, 2) / 2 + 3.0), 7.2), sharex=True
    )
    width = 0.8 / n_m
    colours = [METHOD_COLOURS[k % len(METHOD_COLOURS)] for k in range(n_m)]
    for ax, fault, title in (
        (axes[0], False, "nominal frames"),
        (axes[1], True, "fault frames (honest nodes only)"),
    ):
        ymax = 0.0
        for j, node in enumerate(nodes):
            data, pos = [], []
            for k, m in enumerate(methods):
                a = aligned[m]
                sel = (a.node == node) & a.honest & (a.fault_frame == fault)
                data.append(a.error[sel])
                pos.append(j - 0.4 + width * (k + 0.5))
                if sel.any():
                    ymax = max(ymax, float(np.percentile(a.error[sel], 95)))
            _box(ax, data, pos, colours, width * 0.85)
        ax.axhline(PAPER_MEDIAN_ERROR_M, color="black", ls="--", lw=1.0)
        ax.set_ylim(0, max(ymax * 1.08, PAPER_MEDIAN_ERROR_M * 1.15))
        ax.set_ylabel("position error [m]")
        ax.set_title(title, fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
    axes[1].set_xticks(range(len(nodes)))
    axes[1].set_xticklabels([f"node {n}" for n in nodes])
    axes[1].set_xlim(-0.6, len(nodes) - 0.4)
    axes[1].set_xlabel("node")
    handles = [Patch(facecolor=c, label=m) for m, c in zip(methods, colours, strict=True)]
    handles.append(Line2D([], [], color="black", ls="--", label=f"paper median ≈ {PAPER_MEDIAN_ERROR_M} m"))
    axes[0].legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=9, frameon=False)
    fig.suptitle("Position error per node and method (box: quartiles, whiskers: 5-95 %)")
    fig.tight_layout()
    return fig


def _confusion_panel(ax: Axes, matrix: np.ndarray, title: str, counts: np.ndarray | None, vmax: float) -> Any:
    image = ax.imshow(matrix, cmap="Blues", vmin=0, vmax=vmax)
    for i in range(matrix.shape[0]):
        for j in range(matrix.shape[1]):
            if i == 1 and j == 0:
                ax.text(j, i, "n/a", ha="center", va="center", fontsize=9, color="grey")
                continue
            value = matrix[i, j]
            text = f"{value:.1f} %"
            if counts is not None:
                text += f"\n({int(counts[i, j])})"
            ax.text(
                j,
                i,
                text,
                ha="center",
                va="center",
                fontsize=9,
                color="white" if value > 0.6 * vmax else "black",
            )
    ax.set_xticks(range(3))
    ax.set_xticklabels(["right\nnode", "other\nnode", "none"], fontsize=9)
    ax.set_yticks(range(2))
    ax.set_yticklabels(["fault", "nominal"], fontsize=9)
    ax.set_xlabel("excluded")
    ax.set_title(title, fontsize=10)
    return image


def _plot_confusion(scores: Mapping[str, Score]) -> Figure:
    plt = pyplot()

    panels: list[tuple[str, np.ndarray, np.ndarray | None]] = []
    for m, s in scores.items():
        counts = np.array(
            [
                [s.fault.right, s.fault.other, s.fault.none],
                [0, s.nominal.false_alarms, s.nominal.frames - s.nominal.false_alarms],
            ]
        )
        panels.append((f"{m} (this run, {s.frames} frames)", confusion_matrix(s), counts))
    for method, matrix in PAPER_CONFUSION.items():
        panels.append((f"paper: {method}", matrix, None))
    ours = len(scores)
    cols = max(ours, len(PAPER_CONFUSION))
    fig, axes = plt.subplots(2, cols, figsize=(3.6 * cols + 1.2, 7.0), squeeze=False)
    vmax = max(50.0, *(float(matrix.max()) for _, matrix, _ in panels))
    image = None
    slots = [axes[0][k] for k in range(ours)] + [axes[1][k] for k in range(len(PAPER_CONFUSION))]
    for ax, (title, matrix, counts) in zip(slots, panels, strict=True):
        image = _confusion_panel(ax, matrix, title, counts, vmax)
    for ax in axes.flat:
        if ax not in slots:
            ax.axis("off")
    for r in range(2):
        axes[r][0].set_ylabel("labelled")
    fig.suptitle("Confusion matrices in % of all frames (frame counts in brackets)")
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    if image is not None:
        cax = fig.add_axes((0.93, 0.15, 0.015, 0.7))
        fig.colorbar(image, cax=cax, label="% of all frames")
    return fig


def _plot_scores(
    frames: Mapping[str, Sequence[Any]], intervals: Sequence[FaultInterval], colours: Mapping[str, Any]
) -> Figure:
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    methods = list(frames)
    fig, axes = plt.subplots(
        len(methods), 1, figsize=(11.5, 2.7 * len(methods) + 0.9), sharex=True, squeeze=False
    )
    for ax, m in zip(axes[:, 0], methods, strict=True):
        for iv in intervals:
            faulty = sorted(iv.nodes, key=logs.natural_key)
            ax.axvspan(iv.start, iv.end, color=colours.get(faulty[0], "grey"), alpha=0.15, lw=0)
        series = score_series(frames[m])
        peak = 0.0
        for node, s in series.items():
            colour = colours.get(node, "grey")
            ax.plot(s.t, s.score, "-", color=colour, lw=0.9)
            if s.excluded.any():
                ax.scatter(
                    s.t[s.excluded], s.score[s.excluded], marker="x", s=14, color=colour, linewidths=0.9
                )
            if s.score.size:
                peak = max(peak, float(np.max(s.score)))
        if peak > 20:
            ax.set_yscale("symlog", linthresh=5.0)
        for iv in intervals:
            label = "faulty " + ",".join(sorted(iv.nodes, key=logs.natural_key))
            ax.text(
                (iv.start + iv.end) / 2,
                0.97,
                label,
                transform=ax.get_xaxis_transform(),
                ha="center",
                va="top",
                fontsize=8,
                color="dimgrey",
            )
        n_excl = sum(int(s.excluded.sum()) for s in series.values())
        ax.set_title(f"{m}: anomaly score per node ({n_excl} node exclusions marked x)", fontsize=10)
        ax.set_ylabel("anomaly score")
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    handles = [Line2D([], [], color=c, lw=1.5, label=f"node {n}") for n, c in colours.items()]
    handles += [
        Line2D([], [], color="black", marker="x", ls="", ms=5, label="excluded"),
        Patch(facecolor="grey", alpha=0.3, label="labelled fault\n(colour and text:\nfaulty node)"),
    ]
    fig.legend(handles=handles, loc="center right", fontsize=9, frameon=False)
    fig.suptitle("Per-node anomaly scores over time (higher is more suspicious)")
    fig.tight_layout(rect=(0, 0, 1 - 1.5 / fig.get_figwidth(), 1))
    return fig


# -- command line --------------------------------------------------------------------------------------------


def parse_frames_args(items: Sequence[str]) -> dict[str, Path]:
    """``NAME=PATH`` pairs or plain paths (named by their file stem) as an ordered mapping.

    A token is split at its first ``=`` unless it names an existing file as a whole.

    Raises:
        ReportInputError: an empty name or path, or a name given twice.
    """
    out: dict[str, Path] = {}
    for item in items:
        if "=" in item and not Path(item).is_file():
            name, _, raw = item.partition("=")
            if not name or not raw:
                raise ReportInputError(f"expected NAME=PATH or PATH, got {item!r}")
            path = Path(raw)
        else:
            path = Path(item)
            name = path.stem
        if not name:
            raise ReportInputError(f"cannot name the frames file {item!r}: give it as NAME=PATH")
        if name in out:
            raise ReportInputError(f"method name {name!r} given twice; name the files with NAME=PATH")
        out[name] = path
    return out


def run_report(args: argparse.Namespace) -> int:
    """Runner of ``uwb-swarm report``."""
    frames = parse_frames_args([*args.frames, *(args.labels_as or [])])
    paths = write_report(
        args.dir, frames, args.out, sigma=args.sigma, trajectory_methods=args.trajectory_method or None
    )
    for path in paths:
        print(f"wrote {path}")
    return 0


def add_report(sub: Any) -> None:
    """Add the ``report`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "report",
        description="Write PNG figures for a run directory (truth.csv, labels.csv) and one frames.jsonl per "
        "method: trajectories, position-error box plots per method and per node, the paper's confusion "
        "matrices beside ours, and anomaly scores over time. FRAMES are NAME=PATH pairs or plain paths "
        "(named by the file stem).",
    )
    p.add_argument("dir", help="run directory with truth.csv (and labels.csv)")
    p.add_argument("frames", nargs="*", help="frames.jsonl per method, as NAME=PATH or PATH")
    p.add_argument(
        "--labels-as",
        action="append",
        metavar="NAME=PATH",
        default=[],
        help="another frames file with the method label NAME (repeatable)",
    )
    p.add_argument("--out", required=True, help="output directory for the PNG files")
    p.add_argument(
        "--sigma", type=positive_float, default=None, help="range noise for the CRB (default meta.json)"
    )
    p.add_argument(
        "--trajectory-method",
        action="append",
        metavar="NAME",
        default=[],
        help="method drawn in trajectories.png (repeatable; default all)",
    )
    p.set_defaults(run=run_report)
