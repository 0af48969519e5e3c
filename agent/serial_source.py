"""Range lines from a UWB module on a serial port: ``--source serial:PORT[?baud=B&format=NAME]``.

The module's firmware prints its ranging results as text lines. A *line parser* (:data:`PARSERS`) turns the
lines into :class:`protocol.types.RangeMeasurement` values stamped with the agent's clock when the line
arrived; :class:`SerialSource` reads the port in a thread (pyserial), hands each read's measurements to the
agent as one batch, reopens the port when it goes away (a module unplugged, a USB reset: every
``reconnect_s`` until it is back) and counts every line it could not use by :class:`BadLine` reason
(:attr:`SerialSource.counters`); a bad line is never fatal.

Formats
=======

``plain`` (the default) — this package's own line format, one measurement per line::

    # comment                   blank lines and everything after '#' are ignored
    <peer> <range_m>            a range from this node to <peer>, in metres
    <src> <dst> <range_m>       a range between two nodes, one of which is this node

Fields are separated by commas and/or white space; ids are 1-32 of ``A-Z a-z 0-9 _ . -``; the range is
a decimal number of metres. Example: ``3 4.512`` or ``1,3,4.512``.

``qorvo-cli`` — the CLI firmware that Qorvo ships for its DWM3001CDK kit (``DWM3001CDK-DW3_QM33_SDK_CLI``,
DW3 QM33 SDK 1.0.x and 1.1.x, peer-to-peer FiRa DS-TWR started with ``INITF``/``RESPF``). Its ranging
output, as documented in the SDK's developer manual (CLI, "INITF"/"RESPF" output), is one notification
per ranging round, printed on one line or spread over several::

    SESSION_INFO_NTF: {session_handle=1, sequence_number=1, block_index=1, n_measurements=2
     [mac_address=0x0001, status="SUCCESS", distance[cm]=245];
     [mac_address=0x0002, status="RX_TIMEOUT"]}

Each ``[...]`` is one peer: ``mac_address`` is its 16-bit short address, which maps to the node id of its
value in decimal (``0x0001`` -> ``1``, ``0x000A`` -> ``10``: set each module's ``-ADDR`` to its robot's node
id); ``distance[cm]`` is the range in centimetres; other fields (angles, RSSI with ``DIAG``) are ignored.
A measurement whose status is not ``SUCCESS`` is counted as :attr:`BadLine.FAILED_STATUS`. Everything
else the firmware prints (its parameters, ``SESSION_STATUS_NTF``, ``OK``) is ignored. The SDK is free to
download with its sources (Qorvo's licence, not an OSI one).

Register another format with :func:`register_parser`.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import re
import threading
from collections import Counter
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from typing import Protocol
from urllib.parse import parse_qsl

from agent.errors import AgentError
from agent.sources import Clock, RangeSource, SourceContext, SourceError, WallClock, register_source
from protocol.types import MAX_RANGE_M, RangeMeasurement, is_valid_node_id

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 1024
"""A line longer than this is dropped (:attr:`BadLine.TOO_LONG`): the port is sending garbage."""


class SerialSourceError(AgentError, ValueError):
    """A ``serial:`` source description is invalid (unknown format or option, bad value)."""


@enum.unique
class BadLine(enum.Enum):
    """Why a line (or one measurement of it) from the module was not used; the value is its counter name."""

    UNPARSEABLE = "unparseable"
    """The line does not have the format's shape, or a number is not a number."""
    NOT_TEXT = "not text"
    """The bytes are not UTF-8 (wrong baud rate, line noise)."""
    TOO_LONG = "too long"
    """No end of line within :data:`MAX_LINE_BYTES`."""
    BAD_ID = "bad id"
    """A node id that does not match ``[A-Za-z0-9_.-]{1,32}``."""
    SELF_RANGE = "self range"
    """A range between a node and itself."""
    FOREIGN = "foreign"
    """A range between two other nodes (this node is neither end)."""
    NON_FINITE = "non-finite"
    """A range that is NaN or infinite."""
    NEGATIVE_RANGE = "negative range"
    """A range below zero (the firmware reports these when antenna delays are off)."""
    ABSURD_RANGE = "absurd range"
    """A range above :data:`protocol.types.MAX_RANGE_M`."""
    FAILED_STATUS = "failed status"
    """The module reports the measurement as failed (a status other than success)."""
    INCOMPLETE = "incomplete"
    """A multi-line report that was cut short (a new one began, or fewer measurements than announced)."""


@dataclass(frozen=True)
class Parsed:
    """What a parser made of one line."""

    measurements: tuple[RangeMeasurement, ...] = ()
    """The measurements completed by this line (a multi-line report completes at its last line)."""
    bad: tuple[BadLine, ...] = ()
    """One reason per unusable line or measurement."""


class LineParser(Protocol):
    """Turns the module's lines into measurements; may keep state across lines (multi-line reports)."""

    def feed(self, line: str, t: float) -> Parsed:
        """One line (without its end-of-line characters) that arrived at time ``t``."""
        ...


def check_range(node: str, src: str, dst: str, range_m: float) -> BadLine | None:
    """Why a measurement between ``src`` and ``dst`` cannot be this node's (None: it can)."""
    if not (is_valid_node_id(src) and is_valid_node_id(dst)):
        return BadLine.BAD_ID
    if src == dst:
        return BadLine.SELF_RANGE
    if node not in (src, dst):
        return BadLine.FOREIGN
    if not math.isfinite(range_m):
        return BadLine.NON_FINITE
    if range_m < 0:
        return BadLine.NEGATIVE_RANGE
    if range_m > MAX_RANGE_M:
        return BadLine.ABSURD_RANGE
    return None


def _measurement(node: str, src: str, dst: str, range_m: float, t: float) -> Parsed:
    problem = check_range(node, src, dst, range_m)
    if problem is not None:
        return Parsed(bad=(problem,))
    return Parsed(measurements=(RangeMeasurement(t, src, dst, range_m),))


# ------------------------------------------------------------------------------------------- plain format

_FIELDS = re.compile(r"[\s,]+")


class PlainParser:
    """The ``plain`` format of the module docstring: ``<peer> <range_m>`` or ``<src> <dst> <range_m>``."""

    def __init__(self, node: str) -> None:
        self.node = node

    def feed(self, line: str, t: float) -> Parsed:
        text = line.split("#", 1)[0].strip()
        if not text:
            return Parsed()
        fields = [f for f in _FIELDS.split(text) if f]
        if len(fields) == 2:
            src, dst = self.node, fields[0]
        elif len(fields) == 3:
            src, dst = fields[0], fields[1]
        else:
            return Parsed(bad=(BadLine.UNPARSEABLE,))
        try:
            range_m = float(fields[-1])
        except ValueError:
            return Parsed(bad=(BadLine.UNPARSEABLE,))
        return _measurement(self.node, src, dst, range_m, t)


# -------------------------------------------------------------------------------------- qorvo-cli format

_NTF_HEAD = re.compile(r"SESSION_INFO_NTF:\s*\{(?P<body>.*)$")
_N_MEAS = re.compile(r"\bn_measurements\s*=\s*(?P<n>\d+)")
_ENTRY_START = re.compile(r"\[\s*(?=mac_address)")
_FIELD = re.compile(r'(?P<key>[A-Za-z_][\w\[\]]*)\s*=\s*(?P<value>"[^"]*"|[^,\s\]]+)')


class QorvoCliParser:
    """The ``qorvo-cli`` format of the module docstring (``SESSION_INFO_NTF`` notifications)."""

    def __init__(self, node: str) -> None:
        self.node = node
        self._pending: list[str] | None = None
        """Text of the notification being read (None: none open)."""
        self._t = 0.0

    def feed(self, line: str, t: float) -> Parsed:
        head = _NTF_HEAD.search(line)
        bad: tuple[BadLine, ...] = ()
        if head is not None:
            if self._pending is not None:
                bad = (BadLine.INCOMPLETE,)
            self._pending, self._t = [head["body"]], t
        elif self._pending is not None:
            self._pending.append(line)
        else:
            return Parsed()  # the firmware's other output: parameters, status notifications, prompts
        if not line.rstrip().endswith("}"):
            return Parsed(bad=bad)
        text = " ".join(self._pending)
        self._pending = None
        done = self._notification(text, self._t)
        return Parsed(done.measurements, bad + done.bad)

    def _notification(self, text: str, t: float) -> Parsed:
        count = _N_MEAS.search(text)
        # one "[mac_address=..., ...]" per peer; a field name may hold brackets itself ("distance[cm]")
        entries = _ENTRY_START.split(text)[1:]
        if count is None:
            return Parsed(bad=(BadLine.UNPARSEABLE,))
        out: list[RangeMeasurement] = []
        bad: list[BadLine] = []
        for entry in entries:
            fields = {m["key"].lower(): m["value"].strip('"') for m in _FIELD.finditer(entry)}
            status, mac, cm = fields.get("status"), fields.get("mac_address"), fields.get("distance[cm]")
            if status is not None and status.upper() != "SUCCESS":
                bad.append(BadLine.FAILED_STATUS)
                continue
            try:
                peer = str(int(mac, 16)) if mac is not None else None
                range_m = float(cm) / 100.0 if cm is not None else None
            except ValueError:
                peer = range_m = None
            if peer is None or range_m is None:
                bad.append(BadLine.UNPARSEABLE)
                continue
            one = _measurement(self.node, self.node, peer, range_m, t)
            out += one.measurements
            bad += one.bad
        if len(entries) < int(count["n"]):
            bad.append(BadLine.INCOMPLETE)
        return Parsed(tuple(out), tuple(bad))


# ------------------------------------------------------------------------------------------------ registry

ParserFactory = Callable[[str], LineParser]
"""Makes a parser for the node with the given id."""

PARSERS: dict[str, ParserFactory] = {"plain": PlainParser, "qorvo-cli": QorvoCliParser}
"""Line formats by name (``?format=NAME``)."""

DEFAULT_FORMAT = "plain"
"""The format of a ``serial:`` source without ``format=``."""


def register_parser(name: str, factory: ParserFactory) -> None:
    """Make ``format=name`` use parsers built by ``factory(node_id)``."""
    if not re.fullmatch(r"[a-z0-9][a-z0-9_.-]*", name):
        raise SerialSourceError(f"a format name is lower-case letters, digits and _ . -, got {name!r}")
    PARSERS[name] = factory


# ------------------------------------------------------------------------------------------------ the spec

SERIAL_PREFIX = "serial:"
"""The ``--source`` prefix of a serial port."""

_SPEC_OPTIONS: dict[str, tuple[str, Callable[[str], object]]] = {
    "baud": ("baud", int),
    "format": ("format", str),
    "reconnect": ("reconnect_s", float),
}
"""Query option -> (:class:`SerialSpec` field, conversion)."""


@dataclass(frozen=True)
class SerialSpec:
    """Where and how to read a module: ``serial:PORT[?baud=B&format=NAME&reconnect=S]``."""

    port: str
    """Device path (``/dev/ttyACM0``, a ``/dev/serial/by-id/...`` link) or a pyserial URL."""
    baud: int = 115200
    """Baud rate."""
    format: str = DEFAULT_FORMAT
    """Name of the line parser in :data:`PARSERS`."""
    reconnect_s: float = 1.0
    """Seconds between attempts to reopen the port after it went away or could not be opened."""

    def __post_init__(self) -> None:
        if not self.port:
            raise SerialSourceError("serial source: no port given (serial:/dev/ttyACM0)")
        if not (isinstance(self.baud, int) and self.baud > 0):
            raise SerialSourceError(
                f"serial source {self.port}: baud must be a positive integer, got {self.baud!r}"
            )
        if self.format not in PARSERS:
            raise SerialSourceError(
                f"serial source {self.port}: unknown format {self.format!r} "
                f"(known: {', '.join(sorted(PARSERS))})"
            )
        if not (math.isfinite(self.reconnect_s) and self.reconnect_s > 0):
            raise SerialSourceError(
                f"serial source {self.port}: reconnect must be positive, got {self.reconnect_s!r}"
            )

    @classmethod
    def parse(cls, text: str) -> SerialSpec:
        """Read ``serial:PORT[?baud=B&format=NAME&reconnect=S]``.

        Raises:
            SerialSourceError: not a serial source, an unknown option, or a bad value.
        """
        if not text.startswith(SERIAL_PREFIX):
            raise SerialSourceError(f"not a serial source: {text!r} (serial:/dev/ttyACM0?baud=115200)")
        rest = text.removeprefix(SERIAL_PREFIX)
        port, _, query = rest.partition("?")
        options: dict[str, object] = {}
        for key, value in parse_qsl(query, keep_blank_values=True):
            if key not in _SPEC_OPTIONS:
                raise SerialSourceError(
                    f"serial source {port}: unknown option {key!r} (options: {', '.join(_SPEC_OPTIONS)})"
                )
            name, convert = _SPEC_OPTIONS[key]
            try:
                options[name] = convert(value)
            except ValueError as exc:
                raise SerialSourceError(f"serial source {port}: {key}={value!r} is not a number") from exc
        return cls(port, **options)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------------- line framing


@dataclass
class LineSplitter:
    """Cuts a byte stream into lines (``\\n``, ``\\r\\n`` or ``\\r``), dropping lines that run too long."""

    max_bytes: int = MAX_LINE_BYTES
    _buffer: bytearray = field(default_factory=bytearray)
    _skipping: bool = False

    def feed(self, data: bytes) -> tuple[list[bytes], int]:
        """The complete lines in ``data`` (with what came before), and how many over-long lines were cut."""
        self._buffer += data
        lines: list[bytes] = []
        too_long = 0
        while True:
            cut = re.search(rb"\r\n|\n|\r", self._buffer)
            if cut is None:
                break
            line = bytes(self._buffer[: cut.start()])
            del self._buffer[: cut.end()]
            if self._skipping:
                self._skipping = False
                continue
            lines.append(line)
        if len(self._buffer) > self.max_bytes:
            self._buffer.clear()
            if not self._skipping:
                too_long += 1
            self._skipping = True
        return lines, too_long

    def reset(self) -> None:
        """Forget a partial line (the port was reopened)."""
        self._buffer.clear()
        self._skipping = False


# ----------------------------------------------------------------------------------------------- the source


class SerialSource(RangeSource):
    """This node's measurements from a UWB module's range lines on a serial port.

    A reader thread opens the port with pyserial, reads what arrives, parses it line by line (each line
    stamped with ``clock.now()`` when it was read) and hands each read's measurements to the event loop as
    one batch. When the port fails (unplugged, reset) or cannot be opened it is retried every
    ``spec.reconnect_s``; the iterator keeps going until :meth:`close`.

    Args:
        spec: port, baud rate, format.
        node_id: this robot's node id (the module's own end of every range).
        clock: time base (default wall clock).
        queue_batches: batches buffered for a busy agent before the oldest is dropped.
        opener: ``(port, baud) -> serial.Serial``-like object with ``read(n)``, ``in_waiting`` and
            ``close()`` (default: :func:`serial.serial_for_url` with a 0.1 s read timeout).
    """

    def __init__(
        self,
        spec: SerialSpec,
        node_id: str,
        clock: Clock | None = None,
        *,
        queue_batches: int = 64,
        opener: Callable[[str, int], object] | None = None,
    ) -> None:
        self.spec = spec
        self.node = node_id
        self.clock = clock if clock is not None else WallClock()
        self.parser = PARSERS[spec.format](node_id)
        self._opener = opener if opener is not None else _open_port
        self._queue_batches = queue_batches
        self._counters: Counter[str] = Counter()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._splitter = LineSplitter()
        self._warned: set[BadLine] = set()

    @property
    def counters(self) -> dict[str, int]:
        """Lines read, measurements yielded, ``bad.<reason>`` per :class:`BadLine`, ``opened``,
        ``disconnects``, ``open_failed``, ``dropped_batches`` (a copy)."""
        with self._lock:
            return dict(self._counters)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counters[name] += n

    def _bad(self, reasons: tuple[BadLine, ...] | list[BadLine]) -> None:
        for reason in reasons:
            self._count(f"bad.{reason.value}")
            if reason not in self._warned:
                self._warned.add(reason)
                log.warning(
                    "serial %s: skipping a line (%s); further ones are only counted",
                    self.spec.port,
                    reason.value,
                )

    def parse_bytes(self, data: bytes) -> list[RangeMeasurement]:
        """Parse what one read returned (the reader thread calls this; tests may too)."""
        lines, too_long = self._splitter.feed(data)
        if too_long:
            self._bad([BadLine.TOO_LONG] * too_long)
        out: list[RangeMeasurement] = []
        for raw in lines:
            self._count("lines")
            try:
                line = raw.decode("utf-8")
            except UnicodeDecodeError:
                self._bad([BadLine.NOT_TEXT])
                continue
            parsed = self.parser.feed(line, float(self.clock.now()))
            out += parsed.measurements
            self._bad(parsed.bad)
        self._count("measurements", len(out))
        return out

    async def measurements(self) -> AsyncIterator[list[RangeMeasurement]]:
        """Batches of measurements as the module sends them, until :meth:`close`."""
        loop = asyncio.get_running_loop()
        queue: asyncio.Queue[list[RangeMeasurement]] = asyncio.Queue(maxsize=self._queue_batches)

        def put(batch: list[RangeMeasurement]) -> None:
            if queue.full():
                queue.get_nowait()
                self._count("dropped_batches")
            queue.put_nowait(batch)

        def hand_over(batch: list[RangeMeasurement]) -> bool:
            try:
                loop.call_soon_threadsafe(put, batch)
            except RuntimeError:  # the loop is closed
                return False
            return True

        self._stop.clear()
        self._thread = threading.Thread(
            target=self._read_forever, args=(hand_over,), name=f"serial-{self.node}", daemon=True
        )
        self._thread.start()
        try:
            while not self._stop.is_set():
                yield await queue.get()
        finally:
            self.close()

    def _read_forever(self, hand_over: Callable[[list[RangeMeasurement]], bool]) -> None:
        spec = self.spec
        while not self._stop.is_set():
            try:
                port = self._opener(spec.port, spec.baud)
            except Exception as exc:  # pyserial raises SerialException/OSError/ValueError for a missing port
                self._count("open_failed")
                log.debug("serial %s: cannot open (%s); retrying in %g s", spec.port, exc, spec.reconnect_s)
                self._stop.wait(spec.reconnect_s)
                continue
            self._count("opened")
            log.info("serial %s: open at %d baud, format %s", spec.port, spec.baud, spec.format)
            self._splitter.reset()
            try:
                while not self._stop.is_set():
                    data = port.read(max(1, int(getattr(port, "in_waiting", 0) or 0)))
                    if not data:
                        continue
                    batch = self.parse_bytes(data)
                    if batch and not hand_over(batch):
                        return
            except Exception as exc:  # the port went away: pyserial raises SerialException (an OSError)
                if self._stop.is_set():
                    return
                self._count("disconnects")
                log.warning("serial %s: lost (%s); reopening every %g s", spec.port, exc, spec.reconnect_s)
                self._stop.wait(spec.reconnect_s)
            finally:
                with contextlib.suppress(Exception):
                    port.close()

    def close(self) -> None:
        """Stop the reader thread and close the port. Idempotent."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0)


def _open_port(port: str, baud: int):
    import serial

    return serial.serial_for_url(port, baudrate=baud, timeout=0.1)


def _serial_source(arg: str, ctx: SourceContext) -> RangeSource:
    try:
        return SerialSource(SerialSpec.parse(f"serial:{arg}"), ctx.node, ctx.clock)
    except SerialSourceError as exc:
        raise SourceError(str(exc)) from exc


register_source("serial", _serial_source, "serial:PORT[?baud=115200&format=NAME]")
