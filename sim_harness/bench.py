"""``uwb-swarm bench estimation``: per-frame estimation time by method and swarm size.

Prints medians over seeded random frames (8 m x 9 m arena, sigma 7 cm, one node biased by 1 m in every
other frame) and the speed-up of the default method over a straightforward implementation measured in the
same run: Python loops over layouts, alignment of each layout by its own SVD, and
scipy.optimize.least_squares with numeric derivatives; and the time of whole tracking frames with evidence
over frames on. ``--profile`` prints where such a frame spends its time, stage by stage.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares

from agent.cli import default_frame_config
from agent.estimation import EstimatorConfig, Method, estimate, pairwise_distances
from agent.estimation.temporal import EvidenceDetector, frame_evidence
from agent.tracker import FrameEstimator, estimate_frame
from protocol.types import RangeMeasurement


def straightforward_multilateration(dist: np.ndarray) -> np.ndarray:
    """The paper's multilateration as a new user writes it, with per-layout Python loops: for every base
    pair (a, b), a at the origin, b on the x axis and every other node by the law of cosines, the sign of
    its y chosen by consistency with the first node placed; then every layout aligned to their average
    (Procrustes by its own SVD, reflections allowed) and averaged, three times. Returns ``(n, 2)``."""
    n = len(dist)
    layouts = []
    for a in range(n):
        for b in range(a + 1, n):
            base = dist[a, b]
            if base < 0.5:
                continue
            pts = np.zeros((n, 2))
            pts[b] = (base, 0.0)
            ref = None
            for i in range(n):
                if i in (a, b):
                    continue
                x = (base**2 + dist[a, i] ** 2 - dist[b, i] ** 2) / (2 * base)
                y = np.sqrt(max(dist[a, i] ** 2 - x**2, 0.0))
                if ref is None:
                    ref = i
                    pts[i] = (x, y)
                    continue
                plus = abs(np.hypot(x - pts[ref, 0], y - pts[ref, 1]) - dist[i, ref])
                minus = abs(np.hypot(x - pts[ref, 0], -y - pts[ref, 1]) - dist[i, ref])
                pts[i] = (x, y if plus <= minus else -y)
            layouts.append(pts)
    consensus = layouts[0]
    for _ in range(3):
        aligned = []
        for pts in layouts:
            ps, pc = pts - pts.mean(0), consensus - consensus.mean(0)
            u, _, vt = np.linalg.svd(pc.T @ ps)
            aligned.append(ps @ (u @ vt).T + consensus.mean(0))
        consensus = np.mean(aligned, axis=0)
    return consensus


def straightforward_estimate(dist: np.ndarray) -> np.ndarray:
    """Reference implementation of layouts + alignment + refinement: :func:`straightforward_multilateration`
    refined by scipy.optimize.least_squares with numeric derivatives."""
    n = len(dist)
    consensus = straightforward_multilateration(dist)
    iu, ju = np.triu_indices(n, 1)

    def residuals(theta):
        p = theta.reshape(n, 2)
        return np.linalg.norm(p[iu] - p[ju], axis=1) - dist[iu, ju]

    return least_squares(residuals, consensus.ravel()).x.reshape(n, 2)


def _frames(n: int, count: int, seed: int):
    rng = np.random.default_rng(seed)
    for k in range(count):
        truth = rng.uniform(0, 1, (n, 2)) * [8.0, 9.0]
        dist = pairwise_distances(truth)
        noise = np.triu(rng.normal(0, 0.07, dist.shape), 1)
        dist = np.abs(dist + noise + noise.T)
        if k % 2:
            node = int(rng.integers(n))
            dist[node, :] += 1.0
            dist[:, node] += 1.0
        np.fill_diagonal(dist, 0.0)
        yield dist


def _moving_frames(n: int, count: int, seed: int, fault: tuple[int, int] | None = None):
    """Consecutive 10 Hz frames of a swarm moving at up to 0.3 m/s, one node biased by 1 m in the middle
    third (or in frames ``fault`` = [start, end)) (the realistic case: each frame starts from the previous
    one)."""
    start, end = fault if fault is not None else (count // 3, 2 * count // 3)
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 1, (n, 2)) * [8.0, 9.0]
    heading = rng.uniform(0, 2 * np.pi, n)
    for k in range(count):
        heading += rng.normal(0, 0.2, n)
        pos = np.clip(pos + 0.03 * np.stack([np.cos(heading), np.sin(heading)], 1), 0, [8.0, 9.0])
        dist = pairwise_distances(pos)
        noise = np.triu(rng.normal(0, 0.07, dist.shape), 1)
        dist = np.abs(dist + noise + noise.T)
        if start <= k < end:
            dist[0, :] += 1.0
            dist[:, 0] += 1.0
        np.fill_diagonal(dist, 0.0)
        yield dist


def _warm_median_ms(frames, ids, config) -> float:
    times = []
    previous = None
    for dist in frames:
        start = time.perf_counter()
        result = estimate(dist, ids, config, init=previous)
        times.append(time.perf_counter() - start)
        previous = result.positions if np.isfinite(result.positions).all() else None
    return float(np.median(times) * 1e3)


def _measurements(dist: np.ndarray, ids, t: float):
    """The ranges of one frame as the radio reports them: one per pair, spread over the round before ``t``."""
    iu, ju = np.triu_indices(len(ids), 1)
    stamps = t - 0.1 + 0.1 * (np.arange(len(iu)) + 1) / (len(iu) + 1)
    return [
        RangeMeasurement(float(s), ids[a], ids[b], float(dist[a, b]))
        for a, b, s in zip(iu.tolist(), ju.tolist(), stamps.tolist(), strict=True)
    ]


def evidence_frame_times(frames, ids, config) -> np.ndarray:
    """Seconds per :meth:`FrameEstimator.frame` (evidence over frames on, as replay and the agents run it)
    over consecutive 10 Hz ``frames``, the ranges recorded before each frame."""
    tracker = FrameEstimator(config)
    times = []
    for k, dist in enumerate(frames):
        t = 0.1 * (k + 1)
        tracker.add(_measurements(dist, ids, t))
        start = time.perf_counter()
        tracker.frame(t, ids)
        times.append(time.perf_counter() - start)
    return np.array(times)


WARM_UP_FRAMES = 64
"""Frames a tracker with evidence over frames runs before `warm` is timed: the detector's longest level
window (:attr:`agent.estimation.temporal.EvidenceConfig.level_windows`), which the quiet gate waits for."""


STAGES = {
    "fit": {("pipeline.py", "_start_positions"), ("pipeline.py", "fault_free")},
    "node tests": {
        ("pipeline.py", "node_bias_test"),
        ("detect.py", "node_bias_test"),
        ("pipeline.py", "_best_node_hypothesis"),
        ("pipeline.py", "_probes"),
    },
    "link tests": {
        ("pipeline.py", "link_trials"),
        ("pipeline.py", "<lambda>"),
        ("pipeline.py", "_worst_links"),
        ("pipeline.py", "_global_worst_links"),
    },
    "evidence": {("temporal.py", "frame_evidence"), ("temporal.py", "update")},
}
"""Where a tracking frame spends its time: each stage by the functions that enter it."""


def stage_profile(frames, ids, config) -> tuple[dict[str, float], float]:
    """Milliseconds per frame in each of :data:`STAGES`, and in total, under :mod:`cProfile`.

    A stage's time is the cumulative time of its functions when called from outside every stage (a stage
    entered from inside another counts in the outer one); bookkeeping (range table, warm starts, voting of
    the frame's result) is the rest of :meth:`FrameEstimator.frame`.
    """
    import cProfile
    import os
    import pstats

    profiler = cProfile.Profile()
    profiler.enable()
    evidence_frame_times(frames, ids, config)
    profiler.disable()
    stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]

    def key(func) -> tuple[str, str]:
        return os.path.basename(func[0]), func[2]

    inside = {entry for entries in STAGES.values() for entry in entries}
    per_stage = dict.fromkeys(STAGES, 0.0)
    total = 0.0
    for func, (_, _, _, cumulative, callers) in stats.items():
        name = key(func)
        if name == ("tracker.py", "frame"):
            total += cumulative
        for stage, entries in STAGES.items():
            if name in entries:
                per_stage[stage] += sum(c[3] for caller, c in callers.items() if key(caller) not in inside)
    count = len(frames)
    result = {stage: 1e3 * t / count for stage, t in per_stage.items()}
    result["bookkeeping"] = max(0.0, 1e3 * total / count - sum(result.values()))
    return result, 1e3 * total / count


WALL_STAGES = ("estimate", "frame evidence", "detector", "rest")
"""The stages of a tracking frame that :func:`stage_wall_times` times by the wall clock."""


class _TimedDetector(EvidenceDetector):
    """The detector over frames, with the wall time of each update kept (:func:`stage_wall_times`)."""

    def __init__(self, config, spent: list[float]) -> None:
        super().__init__(config)
        self._spent = spent

    def update(self, t, evidence, n_nodes=None):
        start = time.perf_counter()
        try:
            return super().update(t, evidence, n_nodes=n_nodes)
        finally:
            self._spent.append(time.perf_counter() - start)


def stage_wall_times(frames, ids, config, skip: int = WARM_UP_FRAMES) -> tuple[dict[str, float], float]:
    """Median milliseconds per frame of each of :data:`WALL_STAGES`, and of the whole frame, by the wall
    clock and without a profiler, over the consecutive 10 Hz ``frames`` after the first ``skip``.

    The tracker is the one replay and the agents run, its estimator, frame evidence and detector each
    timed at the tracker's own injection points; ``rest`` is the frame less those three (range table,
    warm starts, offset pool, the verdict of the frame's result). Each stage's median is over frames, so
    the medians need not add up to the median frame.
    """
    spent: dict[str, list[float]] = {name: [] for name in WALL_STAGES[:3]}

    def timed(stage, call):
        def run(*args, **kwargs):
            start = time.perf_counter()
            try:
                return call(*args, **kwargs)
            finally:
                spent[stage].append(time.perf_counter() - start)

        return run

    tracker = FrameEstimator(
        config,
        estimator=timed("estimate", estimate_frame),
        evidence=timed("frame evidence", frame_evidence),
    )
    if tracker.detector is not None:
        tracker.detector = _TimedDetector(config.evidence, spent["detector"])
    rows: list[dict[str, float]] = []
    totals: list[float] = []
    for k, dist in enumerate(frames):
        t = 0.1 * (k + 1)
        tracker.add(_measurements(dist, ids, t))
        before = {name: len(v) for name, v in spent.items()}
        start = time.perf_counter()
        tracker.frame(t, ids)
        total = time.perf_counter() - start
        if k < skip:
            continue
        row = {name: sum(spent[name][before[name] :]) for name in spent}
        row["rest"] = max(0.0, total - sum(row.values()))
        rows.append(row)
        totals.append(total)
    if not rows:
        raise ValueError(f"stage_wall_times: {len(frames)} frames leave none after the first {skip}")
    medians = {name: 1e3 * float(np.median([row[name] for row in rows])) for name in WALL_STAGES}
    return medians, 1e3 * float(np.median(totals))


def _profile(sizes, count) -> int:
    config = default_frame_config()
    frames = max(count, 100)
    _stage_table(
        f"where a tracking frame spends its time (evidence over frames on, replay's defaults), ms per frame "
        f"under cProfile over {frames} frames of a moving swarm",
        [*STAGES, "bookkeeping"],
        12,
        "total",
        sizes,
        lambda n, ids: stage_profile(list(_moving_frames(n, frames, seed=n)), ids, config),
        "fit: start positions and fault-free fits; node tests: node-bias tests, exact refits and probes; "
        "link tests: refits without links; evidence: frame evidence and the detector over frames; "
        "bookkeeping: the rest of a frame (range table, warm starts, offset pool). cProfile inflates every "
        "figure; compare the stages with each other, not with the table of `bench estimation`",
    )
    print()
    _stage_table(
        f"quiet frames by the wall clock, no profiler: median ms per frame over {frames} frames of the "
        f"moving swarm without its fault, after the detector's first {WARM_UP_FRAMES}",
        list(WALL_STAGES),
        15,
        "frame",
        sizes,
        lambda n, ids: stage_wall_times(
            list(_moving_frames(n, WARM_UP_FRAMES + frames, seed=n, fault=(0, 0))), ids, config
        ),
        "estimate: the frame's estimate (fits, node tests and probes); frame evidence: the evidence the "
        "detector takes from it; detector: the detector's update; rest: the frame less those. Medians per "
        "stage over frames, so they need not add up to the median frame",
    )
    return 0


def _stage_table(title, names, width, last, sizes, measure, legend) -> None:
    """Print a table of stage times: a row per size ``n`` from ``measure(n, ids)`` (the stages' ms and the
    frame's), the stages ``names`` in columns of ``width``, the frame's in a column headed ``last``."""
    print(title)
    header = f"{'N':>4} " + " ".join(f"{name:>{width}}" for name in names) + f" {last:>9}"
    print(header)
    print("-" * len(header))
    for n in sizes:
        stages, total = measure(n, [str(k + 1) for k in range(n)])
        print(f"{n:>4} " + " ".join(f"{stages[name]:{width}.2f}" for name in names) + f" {total:9.2f}")
    print(legend)


def _median_ms(fn, frames) -> float:
    times = []
    for dist in frames:
        start = time.perf_counter()
        fn(dist)
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def main(args: argparse.Namespace) -> int:
    sizes = [int(x) for x in str(args.sizes).split(",") if x.strip()]
    count = int(args.frames)
    if getattr(args, "profile", False):
        return _profile(sizes, count)
    evidence_config = default_frame_config()
    print(f"median per-frame time in ms over {count} frames (sigma 7 cm; a 1 m fault in every other frame)")
    methods = [Method.MLAT_REFINE, Method.MLAT, Method.GD]
    header = (
        f"{'N':>4} "
        + " ".join(f"{m.value:>12}" for m in methods)
        + f" {'baseline':>10} {'speed-up':>9} {'tracking':>9} {'evidence':>9} {'ev. p99':>8} {'ev./tr.':>8}"
        + f" {'warm':>7} {'warm p99':>8} {'warm/tr.':>8}"
    )
    print(header)
    print("-" * len(header))
    for n in sizes:
        ids = [str(k + 1) for k in range(n)]
        frames = list(_frames(n, count, seed=n))
        row = []
        for method in methods:
            config = EstimatorConfig(method=method, sigma=0.07)
            row.append(_median_ms(lambda d, c=config, names=ids: estimate(d, names, c), frames))
        if n <= 32:
            base = _median_ms(straightforward_estimate, frames[: max(3, count // 5)])
            ratio = f"{base / row[0]:8.1f}x"
            base_text = f"{base:10.2f}"
        else:
            base_text, ratio = f"{'-':>10}", f"{'-':>9}"
        moving = list(_moving_frames(n, max(count, 30), seed=n))
        tracking = _warm_median_ms(moving, ids, EstimatorConfig(sigma=0.07))
        consecutive = list(_moving_frames(n, max(count, 100), seed=n))
        evidence = 1e3 * evidence_frame_times(consecutive, ids, evidence_config)
        median, p99 = np.median(evidence), np.percentile(evidence, 99)
        # the same frames of a tracker past the detector's warm-up (its longest level window, which the
        # quiet gate waits for): warm-up frames first, then as many timed as above with the fault in their
        # middle third
        timed = max(count, 100)
        fault = (WARM_UP_FRAMES + timed // 3, WARM_UP_FRAMES + 2 * timed // 3)
        longer = list(_moving_frames(n, WARM_UP_FRAMES + timed, seed=n, fault=fault))
        warm = 1e3 * evidence_frame_times(longer, ids, evidence_config)[WARM_UP_FRAMES:]
        warm_median, warm_p99 = np.median(warm), np.percentile(warm, 99)
        print(
            f"{n:>4} "
            + " ".join(f"{v:12.2f}" for v in row)
            + f" {base_text} {ratio} {tracking:9.2f} {median:9.2f} {p99:8.2f} {median / tracking:7.1f}x"
            + f" {warm_median:7.2f} {warm_p99:8.2f} {warm_median / tracking:7.1f}x"
        )
    print(
        "columns 2-4: independent frames (cold start); baseline: per-layout Python loops, per-layout SVD "
        "alignment, scipy least_squares with numeric derivatives; speed-up = baseline / mlat+refine on the "
        "same frames in the same run; tracking: mlat+refine on consecutive frames of a moving swarm, each "
        "started from the previous one; evidence, ev. p99: a whole frame of a tracker with replay's defaults "
        "(evidence over frames on, auto offset, sigma estimated; how replay and the agents run it), median "
        "and 99th percentile over at least 100 consecutive frames; ev./tr. = evidence / tracking, both in "
        "the same run; warm, warm p99, warm/tr.: the same over as many frames timed after 64 untimed ones "
        "(the detector's warm-up), the fault in the middle third of the timed ones"
    )
    return 0
