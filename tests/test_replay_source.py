"""``--source replay:FILE[?at=T&own=1&speed=X]``: the options agents use to play one log together."""

from __future__ import annotations

import asyncio

import pytest

from agent.sources import (
    MonotonicClock,
    ReplaySpec,
    SourceContext,
    SourceError,
    open_source,
    parse_replay_spec,
)
from protocol.logs import write_range_log
from protocol.types import RangeMeasurement


def test_replay_spec_should_read_its_options_and_default_to_the_plain_file():
    assert parse_replay_spec("a.csv") == ReplaySpec("a.csv")
    assert parse_replay_spec("a.csv?at=1700000000.5&own=1&speed=2") == ReplaySpec(
        "a.csv", at=1700000000.5, own=True, speed=2.0
    )


@pytest.mark.parametrize(
    ("arg", "words"),
    [
        ("", "needs a file"),
        ("a.csv?origin=3", "unknown option 'origin'"),
        ("a.csv?at=soon", "not a number"),
        ("a.csv?at=inf", "finite"),
        ("a.csv?speed=0", "positive"),
        ("a.csv?own=yes", "0 or 1"),
        ("a.csv?at", "malformed"),
    ],
)
def test_replay_spec_should_refuse_bad_options_clearly(tmp_path, arg, words):
    if arg.startswith("a.csv"):
        arg = str(tmp_path / arg)
    with pytest.raises(SourceError, match=words):
        open_source(f"replay:{arg}", SourceContext("1", MonotonicClock()))


def test_agents_given_one_origin_should_play_their_own_rows_on_one_time_line(tmp_path):
    log = tmp_path / "ranges.csv"
    rows = [
        RangeMeasurement(100.0, "1", "2", 3.0),
        RangeMeasurement(100.05, "2", "3", 4.0),
        RangeMeasurement(100.1, "1", "3", 5.0),
    ]
    write_range_log(log, rows)
    clock = MonotonicClock()
    origin = clock.now() + 0.05

    async def played(node: str) -> list[RangeMeasurement]:
        source = open_source(f"replay:{log}?at={origin!r}&own=1", SourceContext(node, clock))
        return [m async for batch in source.measurements() for m in batch]

    async def both():
        return await asyncio.gather(played("1"), played("2"), played("3"))

    one, two, three = asyncio.run(both())
    assert [(m.src, m.dst) for m in one] == [("1", "2"), ("1", "3")]
    assert [(m.src, m.dst) for m in two] == [("2", "3")]
    assert three == []  # node 3 initiated nothing: nothing to publish
    # log time 100 plays at the origin for every node, whichever row each starts with
    assert one[0].t == pytest.approx(origin) and two[0].t == pytest.approx(origin + 0.05)
    assert one[1].t == pytest.approx(origin + 0.1)
