"""Tests of the paper experiment: one quick end-to-end run (shared by the tests) and its pure parts."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from sim_harness.cli import add_experiment
from sim_harness.experiment import (
    METHODS,
    ExperimentError,
    ExperimentResult,
    SweepPoint,
    format_summary,
    paper_rows,
    run_paper_experiment,
    sweep_point,
)
from sim_harness.report import FIGURE_NAMES
from sim_harness.score import Score

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> ExperimentResult:
    return run_paper_experiment(tmp_path_factory.mktemp("paper"), seed=0, progress=False, quick=True)


@pytest.mark.slow
def test_quick_experiment_should_write_summary_with_every_method_and_the_paper(
    quick: ExperimentResult,
) -> None:
    data = json.loads(quick.summary_json.read_text(encoding="utf-8"))
    assert list(data["methods"]) == [m.value for m in METHODS]
    for entry in data["methods"].values():
        Score.from_dict(entry)  # every score reads back as a Score
    ref = data["paper_reference"]["confusion_pct_of_all_frames"]
    assert ref["multilateration"] == {"right": 46.0, "other": 0.0, "none": 4.0}
    assert ref["gradient descent"] == {"right": 12.0, "other": 8.0, "none": 29.0}
    labels = [row["label"] for row in data["table"]]
    assert labels == ["mlat", "mlat+refine", "gd", "paper: multilateration", "paper: gradient descent"]
    table = quick.summary_md.read_text(encoding="utf-8")
    assert "| paper: multilateration | 92 / 0 / 8 | 46 / 0 / 4 |" in table
    assert "| paper: gradient descent | 24 / 16 / 58 | 12 / 8 / 29 |" in table
    assert data["sweep"]["points"], "the quick sweep has points"


@pytest.mark.slow
def test_quick_experiment_should_write_every_figure(quick: ExperimentResult) -> None:
    names = {p.name for p in quick.figures}
    assert names == {f"{n}.png" for n in FIGURE_NAMES} | {"detection_vs_bias.png"}
    for path in quick.figures:
        assert path.parent == quick.out_dir
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        assert mpimg.imread(path).shape[1] >= 400


@pytest.mark.slow
def test_quick_experiment_should_give_sane_numbers(quick: ExperimentResult) -> None:
    refine = quick.scores["mlat+refine"]
    assert refine.fault_frames > 0 and refine.nominal_frames > 0
    assert refine.nominal.false_alarm_pct is not None and refine.nominal.false_alarm_pct <= 15.0
    assert refine.position.nominal.median_m is not None and refine.position.nominal.median_m < 0.2
    ob = refine.observability
    assert ob is not None
    if ob.clear_frames >= 5:
        assert ob.right_pct_clear is not None and ob.right_pct_clear >= 70.0
    for score in quick.scores.values():
        assert score.frames == refine.frames
        assert score.position.honest_placed_pct == pytest.approx(100.0)
    # The sweep: a fault of 1 m (14 sigma) is caught far more often than one of 0.2 m (3 sigma).
    by_bias = {p.bias_m: p for p in quick.sweep if p.method == "mlat+refine"}
    assert by_bias[1.0].right_pct is not None and by_bias[0.2].right_pct is not None
    assert by_bias[1.0].right_pct > by_bias[0.2].right_pct + 40.0
    assert quick.replay_ms_per_frame.keys() == {m.value for m in METHODS}


@pytest.mark.slow
def test_sweep_point_should_pool_the_repetitions(quick: ExperimentResult) -> None:
    score = quick.scores["mlat+refine"]
    pooled = sweep_point("mlat+refine", 0.7, 0.07, [score, score])
    assert pooled.fault_frames == 2 * score.fault.frames
    assert pooled.right_pct == pytest.approx(score.fault.right_pct)
    assert pooled.bias_sigma == pytest.approx(10.0)
    assert score.observability is not None
    assert pooled.misses == 2 * score.observability.misses
    assert pooled.right_pct_observable == pytest.approx(score.observability.right_pct_observable)
    from dataclasses import replace

    with pytest.raises(ExperimentError, match="observability"):
        sweep_point("gd", 0.7, 0.07, [replace(score, observability=None)])


def test_paper_rows_should_double_the_all_frame_shares() -> None:
    mlat, gd = paper_rows()
    assert (mlat.fault_right_pct, mlat.fault_other_pct, mlat.fault_none_pct) == (92.0, 0.0, 8.0)
    assert (gd.fault_right_pct, gd.fault_other_pct, gd.fault_none_pct) == (24.0, 16.0, 58.0)
    text = format_summary([mlat, gd])
    assert text.count("\n") == 3 and "~0.4" in text


def test_experiment_should_reject_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ExperimentError, match="duration"):
        run_paper_experiment(tmp_path, duration_s=-1.0, progress=False)
    with pytest.raises(ExperimentError, match="biases"):
        run_paper_experiment(tmp_path, progress=False, biases_m=[0.5, float("nan")])


def test_experiment_command_should_parse_its_options() -> None:
    parser = argparse.ArgumentParser()
    add_experiment(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["experiment", "paper", "--out", "o", "--seed", "3", "--duration", "20", "--quick"]
    )
    assert (args.what, args.out, args.seed, args.duration, args.quick, args.sigma_auto) == (
        "paper",
        "o",
        3,
        20.0,
        True,
        False,
    )
    with pytest.raises(SystemExit):
        parser.parse_args(["experiment", "paper", "--seed", "-1"])
    with pytest.raises(SystemExit):
        parser.parse_args(["experiment", "other"])


def test_sweep_point_fields_should_be_plain_numbers(quick: ExperimentResult) -> None:
    for point in quick.sweep:
        assert isinstance(point, SweepPoint)
        assert point.fault_frames > 0
        total = sum(v for v in (point.right_pct, point.other_pct, point.none_pct) if v is not None)
        assert total == pytest.approx(100.0)
