"""``uwb-swarm bench estimation``: per-frame estimation time by method and swarm size.

Prints medians over seeded random frames (8 m x 9 m arena, sigma 7 cm, one node biased by 1 m in every
other frame) and the speed-up of the default method over a straightforward implementation measured in the
same run: Python loops over layouts, alignment of each layout by its own SVD, and
scipy.optimize.least_squares with numeric derivatives.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.optimize import least_squares

from agent.estimation import EstimatorConfig, Method, estimate, pairwise_distances


def straightforward_estimate(dist: np.ndarray) -> np.ndarray:
    """Reference implementation of layouts + alignment + refinement with per-layout Python loops."""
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


def _moving_frames(n: int, count: int, seed: int):
    """Consecutive 10 Hz frames of a swarm moving at up to 0.3 m/s, one node biased by 1 m in the middle
    third (the realistic case: each frame starts from the previous one)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 1, (n, 2)) * [8.0, 9.0]
    heading = rng.uniform(0, 2 * np.pi, n)
    for k in range(count):
        heading += rng.normal(0, 0.2, n)
        pos = np.clip(pos + 0.03 * np.stack([np.cos(heading), np.sin(heading)], 1), 0, [8.0, 9.0])
        dist = pairwise_distances(pos)
        noise = np.triu(rng.normal(0, 0.07, dist.shape), 1)
        dist = np.abs(dist + noise + noise.T)
        if count // 3 <= k < 2 * count // 3:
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
    print(f"median per-frame time in ms over {count} frames (sigma 7 cm; a 1 m fault in every other frame)")
    methods = [Method.MLAT_REFINE, Method.MLAT, Method.GD]
    header = (
        f"{'N':>4} "
        + " ".join(f"{m.value:>12}" for m in methods)
        + f" {'baseline':>10} {'speed-up':>9} {'tracking':>9}"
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
        print(f"{n:>4} " + " ".join(f"{v:12.2f}" for v in row) + f" {base_text} {ratio} {tracking:9.2f}")
    print(
        "columns 2-4: independent frames (cold start); baseline: per-layout Python loops, per-layout SVD "
        "alignment, scipy least_squares with numeric derivatives; speed-up = baseline / mlat+refine on the "
        "same frames in the same run; tracking: mlat+refine on consecutive frames of a moving swarm, each "
        "started from the previous one (how replay and the agents run it)"
    )
    return 0
