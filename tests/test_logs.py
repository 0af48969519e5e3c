"""Tests of the interchange files: range logs (CSV and bags), truth, labels and frames."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.logs import (
    BadRow,
    FrameRecord,
    FrameWriter,
    Labels,
    LogError,
    RangeLog,
    RecordError,
    Truth,
    drop_reverse_duplicates,
    format_bad_rows,
    natural_key,
    read_frames,
    read_labels,
    read_range_log,
    read_range_rows,
    read_ranges,
    read_rosbag_ranges,
    read_rosbag_truth,
    read_truth,
    write_frames,
    write_labels,
    write_range_log,
    write_truth,
)
from protocol.types import MAX_RANGE_M, RangeMeasurement

DATA = Path(__file__).resolve().parents[1] / "sim_harness" / "data" / "tiers-uwb-relloc-case4"
BAG = DATA / "test1"
T1_POSITIONS = {  # static positions of test1 from the dataset README, (x, y) m
    "1": (0.42, -0.36),
    "2": (3.36, -0.39),
    "3": (0.62, 2.20),
    "4": (3.81, 3.44),
    "5": (0.62, 4.95),
    "6": (6.02, 5.66),
    "7": (5.18, 0.53),
}


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8", newline="")
    return path


def _key(m: RangeMeasurement) -> tuple[float, str, str, float]:
    return (m.t, m.src, m.dst, m.range_m)


# ---------------------------------------------------------------------------------------------------------
# Node ids and summaries


def test_natural_key_should_order_digit_runs_by_value():
    ids = ["10", "2", "1", "n10", "n2", "2a", "b", "01"]
    assert sorted(ids, key=natural_key) == ["01", "1", "2", "2a", "10", "b", "n2", "n10"]


def test_format_bad_rows_should_list_reasons_in_declaration_order():
    assert format_bad_rows({BadRow.BAD_ID: 3, BadRow.NON_FINITE: 12}) == "12 non-finite, 3 bad id"
    assert format_bad_rows({}) == "none"
    assert format_bad_rows({BadRow.SELF_RANGE: 0}) == "none"


# ---------------------------------------------------------------------------------------------------------
# Range logs (CSV)


def test_range_log_should_round_trip_through_csv(tmp_path):
    rng = np.random.default_rng(7)
    ms = [
        RangeMeasurement(float(t), str(a), str(b), float(r))
        for t, a, b, r in zip(
            np.sort(rng.uniform(0, 100, 200)) + 1.6e9,
            rng.integers(1, 6, 200),
            rng.integers(6, 12, 200),
            rng.uniform(0, 20, 200),
            strict=True,
        )
    ]
    path = tmp_path / "sub" / "ranges.csv"
    write_range_log(path, ms)
    log = read_range_log(path)
    assert log.source == str(path)
    assert log.bad == {}
    assert len(log) == len(ms)
    for got, want in zip(log.measurements, ms, strict=True):
        assert got.t == want.t  # times are written exactly
        assert (got.src, got.dst) == (want.src, want.dst)
        assert got.range_m == pytest.approx(want.range_m, abs=1e-6)
    assert path.read_text().splitlines()[0] == "t,src,dst,range_m"


def test_read_range_rows_should_count_every_bad_reason_and_keep_good_rows():
    lines = [
        "t,src,dst,range_m",
        "1.0,1,2,3.5",
        "1.1,1,2,abc",  # unparseable
        "1.2,1,2",  # missing field
        "1.25,1,,4.0",  # missing field (empty)
        "1.3,1,2,nan",  # non-finite
        "1.4,1,3,inf",  # non-finite
        "1.5,1,2,-0.5",  # negative
        f"1.6,1,2,{MAX_RANGE_M * 2}",  # absurd
        "1.7,4,4,2.0",  # self
        "1.8,a b,2,2.0",  # bad id
        "1.85,1,x" + "y" * 40 + ",2.0",  # bad id (too long)
        "nan,1,2,2.0",  # bad time
        "2.0,2,3,4.25",
        f"2.1,1,2,{MAX_RANGE_M}",  # at the limit: valid
        "2.2,1,2,0",  # zero: valid
    ]
    log = read_range_rows(lines, "test")
    assert log.bad == {
        BadRow.UNPARSEABLE: 1,
        BadRow.MISSING_FIELD: 2,
        BadRow.NON_FINITE: 2,
        BadRow.NEGATIVE_RANGE: 1,
        BadRow.ABSURD_RANGE: 1,
        BadRow.SELF_RANGE: 1,
        BadRow.BAD_ID: 2,
        BadRow.BAD_TIME: 1,
    }
    assert log.n_bad == 11
    assert [_key(m) for m in log.measurements] == [
        (1.0, "1", "2", 3.5),
        (2.0, "2", "3", 4.25),
        (2.1, "1", "2", MAX_RANGE_M),
        (2.2, "1", "2", 0.0),
    ]
    assert log.ids == ("1", "2", "3")


def test_read_range_log_should_accept_any_column_order_extra_columns_bom_crlf_and_blank_lines(tmp_path):
    text = "\ufeffrssi, range_m ,dst,t,src,extra\r\n-80,3.25,2,10.5,1,x\r\n\r\n   \r\n-81,4.0,10,10.4,2,y\r\n"
    log = read_range_log(_write(tmp_path / "ranges.csv", text))
    assert log.bad == {}
    assert [_key(m) for m in log.measurements] == [(10.4, "2", "10", 4.0), (10.5, "1", "2", 3.25)]
    assert log.ids == ("1", "2", "10")
    assert log.pairs == (("1", "2"), ("2", "10"))


def test_read_range_rows_should_sort_slightly_reordered_rows_stably():
    lines = ["t,src,dst,range_m", "2.0,1,2,1.0", "1.0,1,3,2.0", "2.0,2,3,3.0", "1.5,1,2,4.0"]
    log = read_range_rows(lines, "test")
    assert [m.range_m for m in log.measurements] == [2.0, 4.0, 1.0, 3.0]


def test_read_range_rows_should_accept_quoted_fields_and_a_single_string():
    log = read_range_rows('t,src,dst,range_m\n1.0,"1","2","3.5"\n', "<text>")
    assert [_key(m) for m in log.measurements] == [(1.0, "1", "2", 3.5)]


def test_read_range_log_with_only_bad_rows_should_raise_naming_file_and_reasons(tmp_path):
    path = _write(tmp_path / "ranges.csv", "t,src,dst,range_m\n" + "1.0,1,2,nan\n" * 12)
    with pytest.raises(LogError) as info:
        read_range_log(path)
    message = str(info.value)
    assert str(path) in message
    assert "no valid range rows (12 bad: 12 non-finite" in message


def test_read_range_log_with_missing_column_should_raise_naming_it(tmp_path):
    path = _write(tmp_path / "ranges.csv", "t,src,dst,distance\n1.0,1,2,3.0\n")
    with pytest.raises(LogError, match=r"ranges\.csv: missing column range_m"):
        read_range_log(path)


def test_read_range_log_with_no_rows_or_no_file_should_raise(tmp_path):
    with pytest.raises(LogError, match="empty file"):
        read_range_log(_write(tmp_path / "empty.csv", ""))
    with pytest.raises(LogError, match="no rows after the header"):
        read_range_log(_write(tmp_path / "header.csv", "t,src,dst,range_m\n"))
    with pytest.raises(LogError, match="cannot open"):
        read_range_log(tmp_path / "absent.csv")


def test_read_range_log_should_survive_binary_garbage(tmp_path):
    path = tmp_path / "ranges.csv"
    path.write_bytes(b"t,src,dst,range_m\n1.0,1,2,3.0\n\xff\xfe\x00garbage,\x00,\x01\n2.0,1,2,3.1\n")
    log = read_range_log(path)
    assert len(log) == 2
    assert log.n_bad == 1


def test_read_ranges_should_dispatch_csv_and_stdin(tmp_path, monkeypatch):
    import io

    path = _write(tmp_path / "log.txt", "t,src,dst,range_m\n1.0,1,2,3.0\n")
    assert len(read_ranges(path)) == 1
    monkeypatch.setattr("sys.stdin", io.StringIO("t,src,dst,range_m\n1.0,1,2,3.0\n2.0,1,2,3.0\n"))
    log = read_ranges("-")
    assert (len(log), log.source) == (2, "<stdin>")


def test_range_log_built_directly_should_store_measurements_sorted():
    ms = [RangeMeasurement(2.0, "1", "2", 1.0), RangeMeasurement(1.0, "1", "2", 2.0)]
    log = RangeLog(ms)
    assert log.measurements == (ms[1], ms[0])
    assert log.t_span == (1.0, 2.0)


def test_range_log_as_arrays_should_index_ids():
    log = read_range_rows(["t,src,dst,range_m", "1,10,2,5.0", "2,2,1,6.0"], "test")
    t, i, j, r = log.as_arrays()
    assert log.ids == ("1", "2", "10")
    np.testing.assert_array_equal(t, [1.0, 2.0])
    np.testing.assert_array_equal(i, [2, 1])
    np.testing.assert_array_equal(j, [1, 0])
    np.testing.assert_array_equal(r, [5.0, 6.0])


# ---------------------------------------------------------------------------------------------------------
# Bags


@pytest.fixture(scope="module")
def bag_log() -> RangeLog:
    return read_rosbag_ranges(BAG)


@pytest.mark.slow
def test_bundled_bag_should_read_8007_ranges_over_28_pairs_of_8_nodes(bag_log):
    log = bag_log
    assert len(log) == 8007
    assert log.ids == tuple(str(k) for k in range(1, 9))
    assert len(log.pairs) == 28
    assert log.bad == {}
    assert all(natural_key(m.src) < natural_key(m.dst) for m in log.measurements)
    assert log.duplicates == 8004  # every reverse-direction message matched a forward twin


@pytest.mark.slow
def test_bundled_bag_should_match_the_derived_csv(bag_log):
    log = bag_log
    csv_log = read_range_log(DATA / "ranges.csv")
    assert len(csv_log) == len(log) == 8007
    ours = sorted(_key(m) for m in log.measurements)
    theirs = sorted(_key(m) for m in csv_log.measurements)
    assert [k[1:3] for k in ours] == [k[1:3] for k in theirs]
    np.testing.assert_allclose([k[0] for k in ours], [k[0] for k in theirs], rtol=0, atol=1e-6)
    np.testing.assert_allclose([k[3] for k in ours], [k[3] for k in theirs], rtol=0, atol=1e-6)
    assert {k[3] for k in ours} <= {round(k[3], 2) for k in ours}  # float32 ranges restored to 0.01 m steps


@pytest.mark.slow
def test_bundled_bag_with_both_directions_should_keep_reverse_messages():
    log = read_rosbag_ranges(BAG, keep_both_directions=True)
    assert len(log) == 16011
    assert log.duplicates == 0
    assert any(natural_key(m.src) > natural_key(m.dst) for m in log.measurements)


def test_read_ranges_should_dispatch_bag_directory_and_db3_file():
    log = read_ranges(BAG / "test1_0.db3")
    assert len(log) == 8007


def test_read_rosbag_ranges_with_pattern_matching_nothing_should_raise_listing_topics():
    with pytest.raises(LogError, match=r"no topic matches .*/uwb/tof/"):
        read_rosbag_ranges(BAG, r"^/nothing/(?P<src>\w+)/(?P<dst>\w+)$")
    with pytest.raises(LogError, match="named group"):
        read_rosbag_ranges(BAG, r"^/uwb/tof/(?P<src>\w+)$")
    with pytest.raises(LogError, match="no such bag"):
        read_rosbag_ranges(BAG.parent / "absent")


@pytest.mark.slow
def test_bundled_bag_truth_should_match_the_derived_gt_csv():
    bag_truth = read_rosbag_truth(BAG)
    csv_truth = read_truth(DATA / "truth.csv")
    assert bag_truth.ids == csv_truth.ids == tuple(str(k) for k in range(1, 8))
    assert bag_truth.dims == csv_truth.dims == 3
    for node in csv_truth.ids:
        a, b = bag_truth.tracks[node], csv_truth.tracks[node]
        np.testing.assert_allclose(a.times, b.times, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a.positions, b.positions, rtol=0, atol=1e-5)
    t_mid = float(np.mean(csv_truth.t_span))
    xy = csv_truth.at(t_mid, dims=2)
    for node, want in T1_POSITIONS.items():
        np.testing.assert_allclose(xy[node], want, atol=0.01)


def _range_msg(typestore, t: float, range_m: float):
    types = typestore.types
    stamp = types["builtin_interfaces/msg/Time"](sec=int(t), nanosec=round((t - int(t)) * 1e9))
    header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="uwb")
    return types["sensor_msgs/msg/Range"](
        header=header, radiation_type=2, field_of_view=0.0, min_range=0.0, max_range=50.0, range=range_m
    )


def _write_range_bag(path: Path, messages: list[tuple[str, float, float | bytes]]) -> Path:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_FOXY)
    msgtype = "sensor_msgs/msg/Range"
    with Writer(path, version=8) as writer:
        connections = {}
        for index, (topic, t, value) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
            data = (
                value
                if isinstance(value, bytes)
                else typestore.serialize_cdr(_range_msg(typestore, t, value), msgtype)
            )
            writer.write(connections[topic], 1_000_000_000 + index, data)
    return path


def test_read_rosbag_ranges_should_drop_twins_keep_unique_reverse_messages_and_count_bad(tmp_path):
    topic = "/uwb/tof/n_{}/n_{}/distance"
    bag = _write_range_bag(
        tmp_path / "bag",
        [
            (topic.format(1, 2), 10.0, 3.0),
            (topic.format(2, 1), 10.00004, 3.0),  # twin of the previous message: dropped
            (topic.format(2, 1), 10.5, 3.1),  # no forward twin: kept
            (topic.format(1, 2), 11.0, 3.2),
            (topic.format(2, 1), 11.00003, 3.25),  # different value: kept
            (topic.format(10, 2), 12.0, 2.0),  # only direction of the pair: kept
            (topic.format(3, 3), 13.0, 1.0),  # self range
            (topic.format("a@b", 1), 13.0, 1.0),  # bad id
            (topic.format(1, 3), 14.0, math.nan),  # non-finite
            (topic.format(1, 3), 14.1, -1.0),  # negative
            (topic.format(1, 3), 14.2, 2000.0),  # absurd
            (topic.format(1, 3), 14.3, b"\x00\x01\x00\x00\x07"),  # does not decode
            ("/other/topic", 15.0, 9.0),  # not a range topic
        ],
    )
    log = read_rosbag_ranges(bag)
    assert [_key(m) for m in log.measurements] == [
        (10.0, "1", "2", 3.0),
        (10.5, "2", "1", 3.1),
        (11.0, "1", "2", 3.2),
        (pytest.approx(11.00003, abs=1e-7), "2", "1", 3.25),
        (12.0, "10", "2", 2.0),
    ]
    assert log.duplicates == 1
    assert log.bad == {
        BadRow.UNPARSEABLE: 1,
        BadRow.NON_FINITE: 1,
        BadRow.NEGATIVE_RANGE: 1,
        BadRow.ABSURD_RANGE: 1,
        BadRow.SELF_RANGE: 1,
        BadRow.BAD_ID: 1,
    }
    assert len(read_rosbag_ranges(bag, keep_both_directions=True)) == 6


def test_drop_reverse_duplicates_should_match_each_forward_message_once():
    ms = [
        RangeMeasurement(1.0, "1", "2", 5.0),
        RangeMeasurement(1.001, "2", "1", 5.0),
        RangeMeasurement(1.002, "2", "1", 5.0),  # the forward twin is already used
        RangeMeasurement(2.0, "2", "1", 5.0),  # outside the window
    ]
    kept, dropped = drop_reverse_duplicates(ms, window_s=0.005)
    assert dropped == 1
    assert kept == [ms[0], ms[2], ms[3]]


# ---------------------------------------------------------------------------------------------------------
# Truth


def test_truth_should_round_trip_2d_and_3d(tmp_path):
    rows2 = [(0.0, "1", 0.0, 0.0), (1.0, "1", 1.0, 2.0), (0.5, "2", -3.25, 4.125)]
    write_truth(tmp_path / "t2.csv", rows2)
    truth = read_truth(tmp_path / "t2.csv")
    assert (truth.ids, truth.dims) == (("1", "2"), 2)
    assert sorted(truth.rows()) == sorted(rows2)
    assert (tmp_path / "t2.csv").read_text().splitlines()[0] == "t,node,x,y"

    rows3 = [(0.0, "1", 0.0, 0.0, 0.5), (2.0, "1", 1.0, 2.0, 0.25)]
    write_truth(tmp_path / "t3.csv", rows3)
    truth3 = read_truth(tmp_path / "t3.csv")
    assert truth3.dims == 3
    assert list(truth3.rows()) == rows3
    write_truth(tmp_path / "again.csv", truth3)  # a Truth can be written as is
    assert (tmp_path / "again.csv").read_text() == (tmp_path / "t3.csv").read_text()


def test_write_truth_should_reject_non_finite_and_mixed_rows(tmp_path):
    with pytest.raises(ValueError, match="non-finite"):
        write_truth(tmp_path / "t.csv", [(0.0, "1", math.nan, 0.0)])
    with pytest.raises(ValueError, match="row 1"):
        write_truth(tmp_path / "t.csv", [(0.0, "1", 0.0, 0.0), (0.0, "2", 0.0, 0.0, 1.0)])
    assert not (tmp_path / "t.csv").exists()


def test_truth_should_interpolate_linearly_and_omit_nodes_outside_their_span():
    truth = Truth.from_rows(
        [
            (0.0, "1", 0.0, 0.0),
            (2.0, "1", 2.0, 4.0),
            (4.0, "1", 2.0, 0.0),
            (1.0, "2", 5.0, 5.0),  # single sample: held at every time
            (0.0, "3", 7.0, 8.0),
            (9.0, "3", 7.0, 8.0),  # constant rows: held at every time
        ],
        tolerance_s=0.5,
    )
    np.testing.assert_allclose(truth.at(1.0)["1"], [1.0, 2.0])
    np.testing.assert_allclose(truth.at(3.5)["1"], [2.0, 1.0])
    np.testing.assert_allclose(truth.at(4.3)["1"], [2.0, 0.0])  # within tolerance: last sample held
    np.testing.assert_allclose(truth.at(-0.4)["1"], [0.0, 0.0])
    assert set(truth.at(4.6)) == {"2", "3"}  # node 1 not covered
    assert set(truth.at(-0.6)) == {"2", "3"}
    np.testing.assert_allclose(truth.at(100.0)["2"], [5.0, 5.0])
    np.testing.assert_allclose(truth.at(-100.0)["3"], [7.0, 8.0])

    positions = truth.positions_at(5.0, ["3", "1", "9"])
    assert positions.shape == (3, 2)
    np.testing.assert_allclose(positions[0], [7.0, 8.0])
    assert np.isnan(positions[1:]).all()


def test_truth_3d_should_give_xy_from_positions_at_and_xyz_from_at():
    truth = Truth.from_rows([(0.0, "1", 0.0, 0.0, 1.0), (1.0, "1", 1.0, 1.0, 3.0)])
    assert truth.dims == 3
    np.testing.assert_allclose(truth.at(0.5)["1"], [0.5, 0.5, 2.0])
    np.testing.assert_allclose(truth.at(0.5, dims=2)["1"], [0.5, 0.5])
    assert truth.positions_at(0.5, ["1"]).shape == (1, 2)
    assert truth.positions_at(0.5, ["1"], dims=3).shape == (1, 3)


def test_read_truth_should_count_bad_rows_and_use_the_last_of_equal_times(tmp_path):
    rows = ["node,t,y,x,extra", "1,0,0,0,a", "1,1,x,0,b", "1,nan,0,0,c", "b@d,1,0,0,d", "1,1,inf,0,e", "1"]
    text = "\n".join([*rows, "1,2,4,2,f", "1,2,6,2,g", ""])
    truth = read_truth(_write(tmp_path / "truth.csv", text))
    assert truth.bad == {
        BadRow.UNPARSEABLE: 1,
        BadRow.MISSING_FIELD: 1,
        BadRow.NON_FINITE: 1,
        BadRow.BAD_ID: 1,
        BadRow.BAD_TIME: 1,
    }
    np.testing.assert_allclose(truth.tracks["1"].times, [0.0, 2.0])
    np.testing.assert_allclose(truth.at(1.0)["1"], [1.0, 3.0])  # x, y despite the column order


def test_read_truth_with_missing_column_or_only_bad_rows_should_raise(tmp_path):
    with pytest.raises(LogError, match="missing column y"):
        read_truth(_write(tmp_path / "a.csv", "t,node,x\n0,1,0\n"))
    with pytest.raises(LogError, match=r"b\.csv: no valid truth rows \(1 bad: 1 bad id"):
        read_truth(_write(tmp_path / "b.csv", "t,node,x,y\n0,?,0,0\n"))


# ---------------------------------------------------------------------------------------------------------
# Labels


def test_labels_should_hold_each_row_until_the_next(tmp_path):
    path = tmp_path / "labels.csv"
    write_labels(path, [(10.0, []), (20.0, ["5", "10", "3"]), (30.0, ())])
    assert path.read_text().splitlines() == ["t,faulty_nodes", "10.0,", "20.0,3;5;10", "30.0,"]
    labels = read_labels(path)
    assert labels.faulty_at(5.0) == frozenset()  # before the first row
    assert labels.faulty_at(10.0) == frozenset()
    assert labels.faulty_at(20.0) == {"3", "5", "10"}
    assert labels.faulty_at(29.999) == {"3", "5", "10"}
    assert labels.faulty_at(30.0) == frozenset()
    assert labels.ids == ("3", "5", "10")
    write_labels(tmp_path / "again.csv", labels)
    assert (tmp_path / "again.csv").read_text() == path.read_text()


def test_read_labels_should_count_bad_rows_sort_and_tolerate_a_missing_last_field(tmp_path):
    text = "faulty_nodes,t\n 2 ; 4 ,5\n,1\nbad id,7\n3,nan\n3,x\n;;,9\n"
    labels = read_labels(_write(tmp_path / "labels.csv", text))
    assert labels.bad == {BadRow.UNPARSEABLE: 1, BadRow.BAD_ID: 1, BadRow.BAD_TIME: 1}
    assert labels.times == (1.0, 5.0, 9.0)
    assert labels.faulty_at(6.0) == {"2", "4"}
    assert labels.faulty_at(9.0) == frozenset()

    short = read_labels(_write(tmp_path / "short.csv", "t,faulty_nodes\n1.0\n2.0,7\n"))
    assert short.faulty_at(1.5) == frozenset()
    assert short.faulty_at(2.5) == {"7"}


def test_read_labels_with_only_a_header_should_be_empty_but_all_bad_should_raise(tmp_path):
    assert read_labels(_write(tmp_path / "a.csv", "t,faulty_nodes\n")).faulty_at(1.0) == frozenset()
    with pytest.raises(LogError, match=r"b\.csv: no valid label rows"):
        read_labels(_write(tmp_path / "b.csv", "t,faulty_nodes\nnan,1\n"))
    with pytest.raises(LogError, match="missing column faulty_nodes"):
        read_labels(_write(tmp_path / "c.csv", "t,faulty\n1,2\n"))


def test_labels_from_rows_should_keep_the_last_row_at_equal_times():
    labels = Labels.from_rows([(2.0, ["1"]), (1.0, ["2"]), (2.0, ["3"])])
    assert labels.times == (1.0, 2.0)
    assert labels.faulty_at(2.0) == {"3"}


# ---------------------------------------------------------------------------------------------------------
# Frames


def _frame(**overrides) -> FrameRecord:
    values = {
        "t": 12.3,
        "positions": {"1": (0.0, 0.0), "2": (3.1, 0.0), "3": (1.2, 2.4)},
        "excluded": ("5",),
        "scores": {"1": 0.02, "5": 1.73},
    }
    values.update(overrides)
    return FrameRecord(**values)


def test_frames_should_round_trip_with_and_without_optional_keys(tmp_path):
    plain = _frame()
    full = _frame(t=13.3, links=(("3", "5"),), biases={"1": 0.25, "2": -0.125}, offset=0.4)
    path = tmp_path / "out" / "frames.jsonl"
    assert write_frames(path, [plain, full]) == 2
    lines = path.read_text().splitlines()
    assert set(json.loads(lines[0])) == {"t", "positions", "excluded", "scores"}
    assert set(json.loads(lines[1])) == {"t", "positions", "excluded", "scores", "links", "biases", "offset"}
    frames = read_frames(path)
    assert frames == [plain, full]
    assert frames.bad == {}


def test_frame_to_json_should_round_drop_unplaced_nodes_and_never_write_nan():
    record = FrameRecord(
        t=5.0000001,
        positions={"1": np.array([1.234567, -0.000001]), "2": (math.nan, 1.0), "3": (math.inf, 0.0)},
        excluded=("2",),
        scores={"1": 0.123456789, "2": math.nan, "3": 123456789.0},
        biases={"1": math.nan, "2": 0.3},
        offset=math.nan,
    )
    text = record.to_json()
    assert "\n" not in text
    assert "NaN" not in text and "Infinity" not in text
    d = json.loads(text)
    assert d["t"] == 5.0
    assert d["positions"] == {"1": [1.2346, 0.0]}
    assert d["scores"] == {"1": 0.123457, "3": 123457000.0}
    assert d["biases"] == {"2": 0.3}
    assert "offset" not in d and "links" not in d
    assert d["excluded"] == ["2"]


def test_frame_from_dict_should_name_the_place_and_key_of_each_problem():
    good = json.loads(_frame().to_json())
    cases = [
        ([], BadRow.WRONG_TYPE, "JSON object"),
        ({k: v for k, v in good.items() if k != "scores"}, BadRow.MISSING_FIELD, "'scores'"),
        ({**good, "t": "12"}, BadRow.WRONG_TYPE, "'t'"),
        ({**good, "t": math.inf}, BadRow.BAD_TIME, "'t'"),
        ({**good, "positions": {"1": [0.0]}}, BadRow.WRONG_TYPE, "'positions.1'"),
        ({**good, "positions": {"1": [0.0, math.nan]}}, BadRow.NON_FINITE, "'positions.1'"),
        ({**good, "positions": {"1": [0, 0], "2": [0, 0, 0]}}, BadRow.WRONG_TYPE, "mixes"),
        ({**good, "excluded": ["no good"]}, BadRow.BAD_ID, "'excluded'"),
        ({**good, "scores": {"1": True}}, BadRow.WRONG_TYPE, "'scores.1'"),
        ({**good, "links": [["1"]]}, BadRow.WRONG_TYPE, "'links'"),
        ({**good, "links": [["1", "1"]]}, BadRow.SELF_RANGE, "'links'"),
        ({**good, "offset": None}, BadRow.WRONG_TYPE, "'offset'"),
    ]
    for d, reason, fragment in cases:
        with pytest.raises(RecordError) as info:
            FrameRecord.from_dict(d, "frames.jsonl:7")
        assert info.value.reason is reason, d
        assert str(info.value).startswith("frames.jsonl:7: "), d
        assert fragment in str(info.value), d
    assert FrameRecord.from_dict({**good, "unknown": 1}, "x") == _frame()  # extra keys ignored


def test_read_frames_should_raise_on_a_bad_line_unless_skipping(tmp_path):
    path = tmp_path / "frames.jsonl"
    good = _frame().to_json()
    path.write_text(f"{good}\n\n{{not json\n{good.replace('12.3', 'NaN')}\n{good}\n")
    with pytest.raises(LogError, match=r"frames\.jsonl:3: not valid JSON"):
        read_frames(path)
    frames = read_frames(path, skip_bad=True)
    assert len(frames) == 2
    assert frames.bad == {BadRow.UNPARSEABLE: 2}

    only_bad = tmp_path / "bad.jsonl"
    only_bad.write_text("[]\n")
    with pytest.raises(LogError, match=r"bad\.jsonl: no valid frames"):
        read_frames(only_bad, skip_bad=True)
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert read_frames(empty) == []


def test_frame_writer_should_flush_periodically_and_close_once(tmp_path):
    path = tmp_path / "frames.jsonl"
    with FrameWriter(path, flush_every=3) as writer:
        for k in range(4):
            writer.write(_frame(t=float(k)))
        assert len(path.read_text().splitlines()) == 3  # flushed after the third record
    assert writer.count == 4
    assert [f.t for f in read_frames(path)] == [0.0, 1.0, 2.0, 3.0]
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.write(_frame())


def test_frame_writer_should_write_to_an_open_stream_without_closing_it():
    import io

    stream = io.StringIO()
    with FrameWriter(stream) as writer:
        writer.write(_frame())
    assert not stream.closed
    assert json.loads(stream.getvalue())["excluded"] == ["5"]
