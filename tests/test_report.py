"""Tests of the report figures on a small synthetic run written with the interchange-file writers."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from protocol.logs import FrameRecord, Labels, Truth, write_frames, write_labels, write_truth
from sim_harness.report import (
    FIGURE_NAMES,
    PAPER_CONFUSION,
    ReportInputError,
    add_report,
    align_to_truth,
    confusion_matrix,
    fault_intervals,
    parse_frames_args,
    score_series,
    write_report,
)
from sim_harness.score import score_frames

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PERIOD = 0.1
N_FRAMES = 40
FAULT = (1.0, 2.5)
"""Node 3 is labelled faulty from 1.0 s until 2.5 s."""
BASE = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.5], [2.0, 6.0]])
IDS = ("1", "2", "3", "4", "5")


def _true_positions(t: float) -> np.ndarray:
    """(5, 2): the base layout with node k drifting slowly along x."""
    return BASE + np.array([[0.05 * k * t, 0.0] for k in range(len(IDS))])


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, -s], [s, c]]).T + np.array([10.0, -3.0])


def _write_run(tmp_path: Path) -> tuple[Path, dict[str, Path]]:
    """A run directory (truth, labels, meta) and frames of two methods: "good" excludes node 3 during the
    fault and has 2 cm noise; "poor" never excludes anything and has 20 cm noise. Both are reported in a
    rotated relative frame."""
    run = tmp_path / "run"
    run.mkdir()
    times = [PERIOD * (k + 1) for k in range(N_FRAMES)]
    write_truth(
        run / "truth.csv",
        [(t, node, *p) for t in [0.0, *times] for node, p in zip(IDS, _true_positions(t), strict=True)],
    )
    write_labels(run / "labels.csv", [(0.0, ()), (FAULT[0], ("3",)), (FAULT[1], ())])
    (run / "meta.json").write_text(json.dumps({"sigma": 0.07}), encoding="utf-8")
    rng = np.random.default_rng(7)
    paths = {}
    for name, noise, detects in (("good", 0.02, True), ("poor", 0.2, False)):
        frames = []
        for t in times:
            faulty = FAULT[0] <= t < FAULT[1]
            est = _rotate(_true_positions(t) + rng.normal(0, noise, (len(IDS), 2)), 0.7)
            scores = {node: float(abs(rng.normal(0, 1))) for node in IDS}
            if faulty:
                scores["3"] = 8.0 if detects else 1.5
            frames.append(
                FrameRecord(
                    t=t,
                    positions={node: tuple(p) for node, p in zip(IDS, est, strict=True)},
                    excluded=("3",) if faulty and detects else (),
                    scores=scores,
                )
            )
        paths[name] = tmp_path / f"frames-{name}.jsonl"
        write_frames(paths[name], frames)
    return run, paths


@pytest.mark.slow
def test_write_report_should_write_every_figure_as_a_valid_png(tmp_path: Path) -> None:
    run, frames = _write_run(tmp_path)
    written = write_report(run, frames, tmp_path / "fig")
    assert [p.name for p in written] == [f"{n}.png" for n in FIGURE_NAMES]
    for path in written:
        assert path.read_bytes()[:8] == PNG_SIGNATURE, path
        image = mpimg.imread(path)
        height, width = image.shape[:2]
        assert width >= 400 and height >= 300, (path, image.shape)
        assert image.std() > 0.01, f"{path} looks blank"


@pytest.mark.slow
def test_write_report_should_draw_only_the_chosen_trajectory_method(tmp_path: Path) -> None:
    run, frames = _write_run(tmp_path)
    both = mpimg.imread(write_report(run, frames, tmp_path / "a")[0])
    one = mpimg.imread(write_report(run, frames, tmp_path / "b", trajectory_methods=["good"])[0])
    assert one.shape[1] < both.shape[1]
    with pytest.raises(ReportInputError, match="nope"):
        write_report(run, frames, tmp_path / "c", trajectory_methods=["nope"])


def test_write_report_should_name_the_missing_truth(tmp_path: Path) -> None:
    run, frames = _write_run(tmp_path)
    (run / "truth.csv").unlink()
    with pytest.raises(ReportInputError, match=r"truth\.csv is missing"):
        write_report(run, frames, tmp_path / "fig")


def test_write_report_should_reject_missing_or_empty_frames(tmp_path: Path) -> None:
    run, frames = _write_run(tmp_path)
    with pytest.raises(ReportInputError, match="no frames files"):
        write_report(run, {}, tmp_path / "fig")
    with pytest.raises(ReportInputError, match=r"absent\.jsonl"):
        write_report(run, {"x": tmp_path / "absent.jsonl"}, tmp_path / "fig")
    empty = tmp_path / "empty.jsonl"
    empty.write_text("", encoding="utf-8")
    with pytest.raises(ReportInputError, match="holds no frames"):
        write_report(run, {"x": empty}, tmp_path / "fig")
    with pytest.raises(ReportInputError, match="does not exist"):
        write_report(tmp_path / "nowhere", frames, tmp_path / "fig")


def test_align_to_truth_should_undo_the_relative_frame(tmp_path: Path) -> None:
    from protocol.logs import read_frames, read_labels, read_truth

    run, frames = _write_run(tmp_path)
    truth, labels = read_truth(run / "truth.csv"), read_labels(run / "labels.csv")
    good = align_to_truth(read_frames(frames["good"]), truth, labels)
    assert good.frames == N_FRAMES and good.frames_skipped == 0
    assert len(good.t) == N_FRAMES * len(IDS)
    # 2 cm noise per axis: aligned errors of a few centimetres, never the 10 m of the unaligned frame.
    assert np.median(good.error) < 0.05
    assert good.error.max() < 0.15
    assert set(good.node[good.faulty].tolist()) == {"3"}
    assert good.excluded.sum() == good.faulty.sum() == 15
    assert np.all(good.fault_frame[good.faulty])


def test_align_to_truth_should_skip_frames_with_too_few_honest_nodes() -> None:
    truth = Truth.from_rows([(0.0, n, *p) for n, p in zip(IDS, BASE, strict=True)])
    labels = Labels.from_rows([(0.0, ("1", "2"))])
    frame = FrameRecord(t=0.0, positions={"1": (0, 0), "2": (1, 0), "3": (4, 3), "4": (0, 3.5)})
    aligned = align_to_truth([frame], truth, labels)
    assert aligned.frames == 0 and aligned.frames_skipped == 1 and aligned.t.size == 0


def test_fault_intervals_should_follow_the_labels_at_frame_times() -> None:
    labels = Labels.from_rows([(0.0, ()), (1.0, ("3",)), (2.0, ("3", "4")), (3.0, ())])
    times = np.arange(1, 41) * PERIOD
    intervals = fault_intervals(times, labels)
    assert [iv.nodes for iv in intervals] == [frozenset({"3"}), frozenset({"3", "4"})]
    assert intervals[0].start == pytest.approx(1.0)
    assert intervals[0].end == pytest.approx(2.0)
    assert intervals[1].end == pytest.approx(3.0)
    assert fault_intervals([], labels) == []


def test_score_series_should_mark_the_excluded_frames() -> None:
    frames = [
        FrameRecord(t=0.2, positions={}, excluded=("2",), scores={"1": 0.5, "2": 9.0}),
        FrameRecord(t=0.1, positions={}, scores={"1": 0.4, "2": float("nan")}),
    ]
    series = score_series(frames)
    assert list(series) == ["1", "2"]
    np.testing.assert_allclose(series["1"].t, [0.1, 0.2])
    assert series["1"].excluded.tolist() == [False, False]
    assert series["2"].t.tolist() == [0.2] and series["2"].excluded.tolist() == [True]


def test_confusion_matrix_should_be_in_percent_of_all_frames(tmp_path: Path) -> None:
    from protocol.logs import read_frames, read_labels, read_truth

    run, frames = _write_run(tmp_path)
    truth, labels = read_truth(run / "truth.csv"), read_labels(run / "labels.csv")
    # the synthetic frames exclude node 3 on the frames labelled faulty at their own time
    good = confusion_matrix(score_frames(read_frames(frames["good"]), truth, labels, 0.07, label_window_s=0))
    poor = confusion_matrix(score_frames(read_frames(frames["poor"]), truth, labels, 0.07, label_window_s=0))
    assert good.sum() == pytest.approx(100.0) and poor.sum() == pytest.approx(100.0)
    fault_pct = 100.0 * 15 / N_FRAMES
    np.testing.assert_allclose(good, [[fault_pct, 0, 0], [0, 0, 100 - fault_pct]])
    np.testing.assert_allclose(poor, [[0, 0, fault_pct], [0, 0, 100 - fault_pct]])
    np.testing.assert_allclose(PAPER_CONFUSION["multilateration"], [[46, 0, 4], [0, 0, 50]])
    np.testing.assert_allclose(PAPER_CONFUSION["gradient descent"], [[12, 8, 29], [0, 0, 50]])


def test_parse_frames_args_should_accept_pairs_and_plain_paths(tmp_path: Path) -> None:
    odd = tmp_path / "a=b.jsonl"
    odd.write_text("", encoding="utf-8")
    parsed = parse_frames_args(["mlat=x/frames-mlat.jsonl", "y/gd.jsonl", str(odd)])
    assert parsed == {"mlat": Path("x/frames-mlat.jsonl"), "gd": Path("y/gd.jsonl"), "a=b": odd}
    with pytest.raises(ReportInputError, match="twice"):
        parse_frames_args(["a/gd.jsonl", "b/gd.jsonl"])
    with pytest.raises(ReportInputError, match="NAME=PATH"):
        parse_frames_args(["=x.jsonl"])


@pytest.mark.slow
def test_report_command_should_write_the_figures(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run, frames = _write_run(tmp_path)
    parser = argparse.ArgumentParser()
    add_report(parser.add_subparsers(dest="command"))
    out = tmp_path / "cli"
    args = parser.parse_args(
        [
            "report",
            str(run),
            f"good={frames['good']}",
            "--labels-as",
            f"bad={frames['poor']}",
            "--out",
            str(out),
        ]
    )
    assert args.run(args) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.png" for n in FIGURE_NAMES)
    assert "confusion.png" in capsys.readouterr().out


def test_report_command_should_raise_a_harness_error_on_bad_input(tmp_path: Path) -> None:
    from sim_harness.errors import HarnessError

    run, frames = _write_run(tmp_path)
    (run / "truth.csv").unlink()
    parser = argparse.ArgumentParser()
    add_report(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["report", str(run), str(frames["good"]), "--out", str(tmp_path / "o")])
    with pytest.raises(HarnessError, match=r"truth\.csv"):
        args.run(args)
