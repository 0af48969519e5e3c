"""``uwb-swarm bench replay``: the project's replay of a simulated log against a plain implementation of the
paper's multilateration over the same log, in the same run.

For each size N (``--sizes``, default 16) the paper-like scenario grown to N robots is simulated for
``--frames`` frame periods (default 600: 60 s at 10 Hz) and written as a run directory (``ranges.csv`` and
the rest, :func:`sim_harness.simulate.write_run`, as ``uwb-swarm simulate`` writes it). Then, alternating,
:data:`REPEATS` times each:

- ``baseline``: :func:`baseline_replay` — the log read with the csv module, and at every frame (10 Hz, as
  replay frames it) each pair's latest range into a distance matrix, placed by
  :func:`sim_harness.bench.straightforward_multilateration` (the paper's multilateration written with
  plain Python loops over layouts and one SVD per layout alignment; the same reference ``bench estimation``
  times, there followed by a refinement this one leaves out);
- ``process``: ``python -m agent.cli replay ranges.csv --out frames.jsonl`` at its defaults, as a
  subprocess: the wall time of the whole process (interpreter start and imports included);
- ``in-process``: :func:`agent.replay.replay` over the log read by :func:`protocol.logs.read_ranges`, with
  replay's default frame configuration, in this process.

Printed: the medians of the repeats, of wall time and of processor time, and the ratios project /
baseline (the issue's target: at most 0.25 for the whole process on a 16-node log). On a machine shared
with other work the wall-time ratio moves with the load from run to run; the processor-time ratio less
so. The pure parts are :func:`baseline_replay`, :func:`latest_range_frames` and :func:`format_rows`.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from sim_harness.bench import straightforward_multilateration

REPEATS = 3
"""Timed runs of each implementation (alternating); the table shows their medians."""
DEFAULT_SIZES = (16,)
DEFAULT_FRAMES = 600
PERIOD_S = 0.1
"""Frame period of both implementations (replay's default)."""
ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class ReplayBenchRow:
    """One log's timings (medians over the repeats), seconds: wall time, and processor time (this process's
    for the baseline and the in-process replay, the child's for the whole process)."""

    log: str
    nodes: int
    frames: int
    baseline_s: float
    process_s: float
    inprocess_s: float
    baseline_cpu_s: float = float("nan")
    process_cpu_s: float = float("nan")
    inprocess_cpu_s: float = float("nan")


def read_plain_log(path: str | Path) -> list[tuple[float, str, str, float]]:
    """``(t, src, dst, range_m)`` rows of a ``ranges.csv``, read with the csv module as a new user would
    (rows whose numbers do not parse are skipped), sorted by time."""
    rows = []
    with open(path, newline="", encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            try:
                rows.append((float(row["t"]), row["src"], row["dst"], float(row["range_m"])))
            except (KeyError, TypeError, ValueError):
                continue
    rows.sort(key=lambda r: r[0])
    return rows


def latest_range_frames(
    rows: Sequence[tuple[float, str, str, float]], period_s: float = PERIOD_S
) -> Iterator[tuple[float, list[str], np.ndarray]]:
    """``(t, ids, distance matrix)`` at frame times ``t0 + k * period_s`` (as replay frames a log), each
    pair's latest range up to ``t``; NaN where a pair has not ranged yet."""
    if not rows:
        return
    ids = sorted({r[1] for r in rows} | {r[2] for r in rows}, key=lambda s: (len(s), s))
    index = {node: k for k, node in enumerate(ids)}
    dist = np.full((len(ids), len(ids)), np.nan)
    np.fill_diagonal(dist, 0.0)
    t0, t_end = rows[0][0], rows[-1][0]
    total = max(1, int((t_end - t0) / period_s + 1e-9))
    cursor = 0
    for k in range(1, total + 1):
        now = t0 + k * period_s
        while cursor < len(rows) and rows[cursor][0] <= now:
            _, src, dst, value = rows[cursor]
            if src != dst and np.isfinite(value):
                a, b = index[src], index[dst]
                dist[a, b] = dist[b, a] = value
            cursor += 1
        yield now, ids, dist.copy()


def baseline_replay(path: str | Path) -> tuple[list[str], list[tuple[float, np.ndarray | None]]]:
    """The paper's multilateration over a range log, frame by frame: ``ids`` and ``(t, positions)`` per
    frame (None until every pair has ranged)."""
    out: list[tuple[float, np.ndarray | None]] = []
    names: list[str] = []
    for t, ids, dist in latest_range_frames(read_plain_log(path)):
        names = ids
        out.append((t, straightforward_multilateration(dist) if np.isfinite(dist).all() else None))
    return names, out


def simulated_log(n: int, frames: int, seed: int, directory: Path) -> Path:
    """Simulate the paper-like scenario with ``n`` robots for ``frames`` periods and write its run directory
    (``ranges.csv``, ``truth.csv``, ``labels.csv``, ...) to ``directory``; returns ``ranges.csv``."""
    from sim_harness.scenarios import get_scenario
    from sim_harness.simulate import simulate, write_run

    scenario = replace(get_scenario("paper-like"), n_nodes=n, duration_s=frames * PERIOD_S)
    return write_run(simulate(scenario, seed), directory).ranges


def _timed(fn) -> tuple[float, float]:
    """Wall and processor seconds of ``fn()`` in this process."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def _time_baseline(path: Path) -> tuple[float, float]:
    return _timed(lambda: baseline_replay(path))


def _time_process(path: Path, out: Path) -> tuple[float, float]:
    """Wall seconds of ``uwb-swarm replay`` as a subprocess, and its processor seconds."""
    import resource

    command = [sys.executable, "-m", "agent.cli", "replay", str(path), "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise RuntimeError(f"uwb-swarm replay failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return elapsed, cpu


def _time_inprocess(path: Path) -> tuple[float, float]:
    from agent.cli import default_frame_config
    from agent.replay import replay
    from protocol.logs import read_ranges

    def run() -> None:
        for _ in replay(read_ranges(path), default_frame_config()):
            pass

    return _timed(run)


def run_one(n: int, frames: int, seed: int = 0, repeats: int = REPEATS) -> ReplayBenchRow:
    """Simulate one log and time the three replays of it, alternating, ``repeats`` times each."""
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        path = simulated_log(n, frames, seed, Path(tmp) / "run")
        times: dict[str, list[tuple[float, float]]] = {"baseline": [], "process": [], "inprocess": []}
        for _ in range(repeats):
            times["baseline"].append(_time_baseline(path))
            times["process"].append(_time_process(path, Path(tmp) / "frames.jsonl"))
            times["inprocess"].append(_time_inprocess(path))
        count = sum(1 for _ in latest_range_frames(read_plain_log(path)))

    def median(kind: str, k: int) -> float:
        return statistics.median(t[k] for t in times[kind])

    return ReplayBenchRow(
        log=f"paper-like N={n} seed {seed}",
        nodes=n,
        frames=count,
        baseline_s=median("baseline", 0),
        process_s=median("process", 0),
        inprocess_s=median("inprocess", 0),
        baseline_cpu_s=median("baseline", 1),
        process_cpu_s=median("process", 1),
        inprocess_cpu_s=median("inprocess", 1),
    )


def format_rows(rows: Sequence[ReplayBenchRow]) -> str:
    """The table ``bench replay`` prints: wall seconds and ratios, then processor seconds and ratios."""
    head = (
        f"{'log':<24} {'frames':>6} {'baseline s':>10} {'project s':>9} {'ratio':>6} "
        f"{'in-process s':>12} {'ratio':>6} {'baseline CPU s':>14} {'project CPU s':>13} {'ratio':>6} "
        f"{'in-process CPU s':>16} {'ratio':>6} {'baseline ms/frame':>17} {'project ms/frame':>16}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        per_frame = 1e3 / max(r.frames, 1)
        lines.append(
            f"{r.log:<24} {r.frames:>6} {r.baseline_s:>10.2f} {r.process_s:>9.2f} "
            f"{r.process_s / r.baseline_s:>6.2f} {r.inprocess_s:>12.2f} {r.inprocess_s / r.baseline_s:>6.2f} "
            f"{r.baseline_cpu_s:>14.2f} {r.process_cpu_s:>13.2f} {r.process_cpu_s / r.baseline_cpu_s:>6.2f} "
            f"{r.inprocess_cpu_s:>16.2f} {r.inprocess_cpu_s / r.baseline_cpu_s:>6.2f} "
            f"{per_frame * r.baseline_s:>17.2f} "
            f"{per_frame * r.process_s:>16.2f}"
        )
    return "\n".join(lines)


def parse_sizes(raw: str, default: tuple[int, ...]) -> tuple[int, ...]:
    """The node counts of ``--sizes`` (``default`` for the parser's shared default).

    Raises:
        agent.cli.CliError: not a comma-separated list of counts of at least 3.
    """
    from agent.agent_cli import cli_error
    from sim_harness.bench_swarm import ESTIMATION_DEFAULT_SIZES

    if raw == ESTIMATION_DEFAULT_SIZES:
        return default
    try:
        sizes = tuple(int(x) for x in raw.split(",") if x.strip())
    except ValueError:
        raise cli_error(f"--sizes must be comma-separated node counts, got {raw!r}") from None
    if not sizes or any(n < 3 for n in sizes):
        raise cli_error(f"--sizes: every swarm needs at least 3 nodes, got {raw!r}")
    return sizes


def main(args: argparse.Namespace) -> int:
    """Run the benchmark and print its table."""
    from agent.agent_cli import cli_error

    sizes = parse_sizes(str(args.sizes), DEFAULT_SIZES)
    # --frames defaults to the estimation bench's 30: this bench's own default is 600 (60 s at 10 Hz)
    frames = DEFAULT_FRAMES if int(args.frames) == 30 else int(args.frames)
    if frames < 10:
        raise cli_error(f"bench replay: --frames must be at least 10, got {frames}")
    rows = []
    for n in sizes:
        print(f"bench replay: {n}-node log, {frames} frames, {REPEATS} alternating repeats ...", flush=True)
        rows.append(run_one(n, frames))
    print(format_rows(rows))
    print(
        f"medians over {REPEATS} alternating runs in this process's run; baseline: csv reader, latest range "
        "per pair at every 10 Hz frame, the paper's multilateration (every base pair's layout by the law of "
        "cosines, Procrustes alignment with reflection, average) in plain numpy and Python loops; project: "
        "`uwb-swarm replay ranges.csv --out frames.jsonl` at its defaults as a whole process (wall time, "
        "interpreter start included); in-process: agent.replay.replay over the same log; ratio = project / "
        "baseline (target: at most 0.25 for the whole process); CPU s: processor time (the baseline's and "
        "the in-process replay's in this process, the whole process's its own), less sensitive to other "
        "work on the machine; ms/frame: wall time per frame"
    )
    return 0
