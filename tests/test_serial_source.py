"""Serial UWB modules: the line formats, the ``serial:`` source description, and the source itself over a
pseudo-terminal pair standing in for the module's port (unplugged and plugged back in)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from pathlib import Path

import pytest

from agent.core import AgentConfig
from agent.estimation import EstimatorConfig
from agent.node import Agent
from agent.serial_source import (
    PARSERS,
    BadLine,
    PlainParser,
    QorvoCliParser,
    SerialSource,
    SerialSourceError,
    SerialSpec,
    register_parser,
)
from agent.sources import MonotonicClock
from agent.tracker import FrameConfig
from agent.zenoh_config import ZenohOptions

# ------------------------------------------------------------------------------------------------- parsers


def feed_all(parser, lines, t=5.0):
    measurements, bad = [], []
    for line in lines:
        parsed = parser.feed(line, t)
        measurements += parsed.measurements
        bad += parsed.bad
    return measurements, bad


def test_plain_lines_give_ranges_from_this_node_and_skip_comments():
    ms, bad = feed_all(PlainParser("3"), ["# header", "", "7 4.512", "1,3,2.25  # from a hub", "  8\t0.5  "])
    assert bad == []
    assert [(m.src, m.dst, m.range_m, m.t) for m in ms] == [
        ("3", "7", 4.512, 5.0),
        ("1", "3", 2.25, 5.0),
        ("3", "8", 0.5, 5.0),
    ]


@pytest.mark.parametrize(
    ("line", "reason"),
    [
        ("7", BadLine.UNPARSEABLE),
        ("7 four", BadLine.UNPARSEABLE),
        ("1 2 3 4", BadLine.UNPARSEABLE),
        ("3 1.0", BadLine.SELF_RANGE),
        ("1 2 1.0", BadLine.FOREIGN),
        ("bad/id 1.0", BadLine.BAD_ID),
        ("7 nan", BadLine.NON_FINITE),
        ("7 -0.2", BadLine.NEGATIVE_RANGE),
        ("7 1e6", BadLine.ABSURD_RANGE),
    ],
)
def test_plain_bad_lines_are_counted_by_reason(line, reason):
    assert feed_all(PlainParser("3"), [line]) == ([], [reason])


QORVO_ROUND = [
    "SESSION_INFO_NTF: {session_handle=1, sequence_number=1, block_index=1, n_measurements=3",
    ' [mac_address=0x0001, status="SUCCESS", distance[cm]=245];',
    ' [mac_address=0x000A, status="SUCCESS", distance[cm]=312, loc_az=24.90, RSSI[dBm]=-66.5];',
    ' [mac_address=0x0004, status="RX_TIMEOUT"]}',
]


def test_qorvo_cli_notification_over_several_lines_is_one_round():
    parser = QorvoCliParser("3")
    head = parser.feed(QORVO_ROUND[0], 1.0)
    assert head.measurements == () and head.bad == ()
    ms, bad = feed_all(parser, QORVO_ROUND[1:], t=1.2)
    # stamped when the notification began; the short address in decimal is the peer's node id
    assert [(m.src, m.dst, m.range_m, m.t) for m in ms] == [("3", "1", 2.45, 1.0), ("3", "10", 3.12, 1.0)]
    assert bad == [BadLine.FAILED_STATUS]


def test_qorvo_cli_single_line_notification_and_other_output():
    parser = QorvoCliParser("2")
    lines = [
        'SESSION_STATUS_NTF: {state="ACTIVE", reason="State change with session management commands"}',
        "OK",
        "SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=39, n_measurements=1 "
        '[mac_address=0x0001, status="SUCCESS", distance[cm]=71]}',
    ]
    ms, bad = feed_all(parser, lines)
    assert [(m.dst, m.range_m) for m in ms] == [("1", 0.71)] and bad == []


def test_qorvo_cli_cut_short_notifications_are_incomplete():
    parser = QorvoCliParser("2")
    cut = [QORVO_ROUND[0], QORVO_ROUND[1], *QORVO_ROUND]  # a new notification starts before the first ends
    ms, bad = feed_all(parser, cut)
    assert BadLine.INCOMPLETE in bad and len(ms) == 2
    short = 'SESSION_INFO_NTF: {n_measurements=2 [mac_address=0x0001, status="SUCCESS", distance[cm]=-4]}'
    assert feed_all(QorvoCliParser("2"), [short]) == ([], [BadLine.NEGATIVE_RANGE, BadLine.INCOMPLETE])


# ---------------------------------------------------------------------------------------------------- spec


def test_serial_spec_defaults_and_options():
    assert SerialSpec.parse("serial:/dev/ttyACM0") == SerialSpec("/dev/ttyACM0", 115200, "plain", 1.0)
    spec = SerialSpec.parse("serial:/dev/serial/by-id/usb-x?baud=921600&format=qorvo-cli&reconnect=0.5")
    assert (spec.port, spec.baud, spec.format, spec.reconnect_s) == (
        "/dev/serial/by-id/usb-x",
        921600,
        "qorvo-cli",
        0.5,
    )


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("serial:/dev/ttyACM0?speed=9600", ["unknown option", "speed"]),
        ("serial:/dev/ttyACM0?format=nmea", ["unknown format", "nmea", "plain", "qorvo-cli"]),
        ("serial:/dev/ttyACM0?baud=fast", ["baud", "not a number"]),
        ("serial:?baud=9600", ["no port"]),
        ("replay:x.csv", ["not a serial source"]),
    ],
)
def test_serial_spec_errors_name_the_problem(text, words):
    with pytest.raises(SerialSourceError) as info:
        SerialSpec.parse(text)
    assert all(w in str(info.value) for w in words)


def test_a_registered_format_can_be_named(monkeypatch):
    monkeypatch.setitem(PARSERS, "csv-test", PlainParser)
    register_parser("csv-test", PlainParser)
    assert SerialSpec.parse("serial:/dev/x?format=csv-test").format == "csv-test"
    with pytest.raises(SerialSourceError):
        register_parser("Bad Name", PlainParser)


# ---------------------------------------------------------------------------------------- pseudo-terminals


class FakeModule:
    """A pseudo-terminal pair: the test writes the module's output on the master; the source opens the
    slave through a symbolic link, as it would a /dev/serial/by-id link. ``unplug`` closes the master
    (the slave's reads fail, as when a USB module goes away); ``plug`` makes a new pair behind the link."""

    def __init__(self, directory: Path) -> None:
        self.link = directory / "ttyUWB"
        self.master: int | None = None
        self.plug()

    def plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        name = os.ttyname(slave)
        os.close(slave)
        tmp = self.link.with_suffix(".new")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        tmp.symlink_to(name)
        tmp.replace(self.link)
        self.master = master

    def unplug(self) -> None:
        if self.master is not None:
            os.close(self.master)
            self.master = None
        self.link.unlink()

    def write(self, data: str | bytes) -> None:
        assert self.master is not None
        os.write(self.master, data.encode() if isinstance(data, str) else data)

    def close(self) -> None:
        if self.master is not None:
            os.close(self.master)
            self.master = None


@pytest.fixture
def module(tmp_path):
    fake = FakeModule(tmp_path)
    yield fake
    fake.close()


async def next_batches(iterator, want: int, timeout: float = 5.0):
    got = []
    async with asyncio.timeout(timeout):
        while sum(len(b) for b in got) < want:
            got.append(await anext(iterator))
    return [m for b in got for m in b]


async def test_serial_source_reads_lines_counts_bad_ones_and_survives_an_unplugged_module(module):
    clock = MonotonicClock()
    spec = SerialSpec(str(module.link), reconnect_s=0.05)
    source = SerialSource(spec, "3", clock)
    iterator = source.measurements()
    try:
        first = asyncio.ensure_future(next_batches(iterator, 3))
        await asyncio.sleep(0.2)  # the reader thread opens the port
        module.write(b"7 4.5\r\nnot a line\r\n\xff\xfe\n8 1.25\n1,3,2.0\n")
        ms = await first
        assert [(m.src, m.dst, m.range_m) for m in ms] == [("3", "7", 4.5), ("3", "8", 1.25), ("1", "3", 2.0)]
        assert all(0 < m.t <= clock.now() for m in ms)
        counters = source.counters
        assert counters["bad.unparseable"] == 1 and counters["bad.not text"] == 1

        module.unplug()
        async with asyncio.timeout(5.0):
            while source.counters.get("disconnects", 0) == 0:
                await asyncio.sleep(0.02)
        module.plug()
        second = asyncio.ensure_future(next_batches(iterator, 1))
        async with asyncio.timeout(5.0):
            while source.counters.get("opened", 0) < 2:
                await asyncio.sleep(0.02)
        module.write("9 3.0\n")
        assert [(m.dst, m.range_m) for m in await second] == [("9", 3.0)]
        assert source.counters["measurements"] == 4
    finally:
        source.close()
        await iterator.aclose()


async def test_an_agent_publishes_what_its_serial_module_measures(module, key_prefix):
    clock = MonotonicClock()
    spec = SerialSpec(str(module.link), format="qorvo-cli", reconnect_s=0.05)
    source = SerialSource(spec, "3", clock)
    config = AgentConfig(frame=FrameConfig(estimator=EstimatorConfig(sigma=0.05)))
    async with Agent(
        "3",
        "serial",
        source=source,
        zenoh_config=ZenohOptions(),
        config=config,
        keys_prefix=key_prefix,
        clock=clock,
    ) as agent:
        await asyncio.sleep(0.2)
        for k in range(5):
            module.write(
                f"SESSION_INFO_NTF: {{session_handle=1, sequence_number={k}, block_index={k}, "
                "n_measurements=2\r\n"
                ' [mac_address=0x0001, status="SUCCESS", distance[cm]=245];\r\n'
                ' [mac_address=0x0002, status="SUCCESS", distance[cm]=312]}\r\n'
            )
            await asyncio.sleep(0.05)
        async with asyncio.timeout(5.0):
            while agent.core.counters.get("own.ranges", 0) < 10:
                await asyncio.sleep(0.02)
        assert agent.core.counters.get("tx.ranges", 0) >= 1
