"""The one owner of recordings: MCAP files of raw bus payloads, and `aifpong record`,
`aifpong replay` and `aifpong info`.

A recording holds one MCAP channel per key (the topic relative to the bus prefix, e.g.
``physics/state``), message encoding ``msgpack``; each channel's schema is named after the
message schema its payloads carry (``physics.state``), encoding ``aifpong-msgpack``, its
data a JSON description (name, version, fields). Payloads are stored byte for byte, so
anything the bus carried (garbage too) replays as it was. Log time is the receive wall
time (ns since the Unix epoch) for `aifpong record`, the sim time (ns) for
`aifpong sim --record`; the ``aifpong`` metadata record says which.

Files are written without chunks and flushed every FLUSH_PERIOD_S: a file cut short (a
crash, a full disk) holds every message written before the cut whole, and the readers
here yield them all and stop quietly at the cut.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import heapq
import json
import logging
import math
import os
import struct
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
from mcap.exceptions import McapError
from mcap.records import Channel, Footer, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType, Writer

from aifpong.cli import connect_option, positive_number, progress_option
from shared.messages import REGISTRY, Message, MessageError, decode, layout

log = logging.getLogger("aifpong.recording")

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "aifpong-msgpack"
PROFILE = "aifpong"
METADATA_NAME = "aifpong"  # the metadata record every recording starts with
MAGIC = b"\x89MCAP0\r\n"
# How often (s) the recorder hands its buffered bytes to the OS: what a crash can lose.
FLUSH_PERIOD_S = 0.1
# read_records yields in log-time order through a window this wide (ns): samples of
# different topics arrive on different zenoh threads, so a recording's file order can
# run a little behind its log times; a record later than that comes in file order.
REORDER_WINDOW_NS = 1_000_000_000
# A record longer than this is corrupt (payloads are at most 4 MiB): it ends the read
# rather than an allocation of whatever a broken length field says.
RECORD_SIZE_LIMIT = 256 * 1024 * 1024
# What a damaged tail can make the MCAP parser raise; all of them mean "no more records".
_TAIL_ERRORS = (McapError, struct.error, ValueError, EOFError)


class RecordingError(Exception):
    """A recording that cannot be read or written: missing, not MCAP, no such folder."""


@dataclass(frozen=True)
class Record:
    """One stored sample: its key (relative to the prefix), times (ns) and raw payload."""

    key: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes


@dataclass
class ReadStats:
    """What a read found, filled in as it goes: records yielded (after the key filter),
    payloads that did not decode (read_messages), bytes after the last whole record (a cut
    file), whether the file ended cleanly (its footer read), and its metadata records."""

    records: int = 0
    undecodable: int = 0
    unreadable_bytes: int = 0
    complete: bool = False
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


# --- schemas -----------------------------------------------------------------------------


def _jsonable(value: Any) -> Any:
    """A spec parameter as JSON: tuples as lists, infinite bounds as strings."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    return value


def schema_data(name: str, version: int) -> bytes:
    """The JSON description of a message schema stored in its MCAP schema record: name,
    version, the envelope and wire format, and its fields with their specifications
    (empty when this version is not the one the registry knows)."""
    cls = REGISTRY.get(name)
    fields = []
    if cls is not None and version == cls.VERSION:
        for fname, spec in layout(cls).specs:
            params = {k: _jsonable(v) for k, v in dataclasses.asdict(spec).items()}
            fields.append({"name": fname, "type": type(spec).__name__, **params})
    body = {
        "schema": name,
        "version": version,
        "format": "msgpack map: schema, v, sender, seq, t and the fields; numpy arrays as "
        "extension 1 holding [dtype, shape, bytes]",
        "fields": fields,
    }
    return json.dumps(body, separators=(",", ":")).encode()


def envelope(payload: bytes) -> tuple[str, int] | None:
    """(schema name, version) a payload claims, when it is a msgpack map naming a
    registered schema with an integer version; None for anything else. Nothing is
    validated: this only names the channel's schema."""
    try:
        body = msgpack.unpackb(payload, raw=False, ext_hook=lambda code, data: None)
    except Exception:  # garbage raises many types; all mean "no envelope"
        return None
    if not isinstance(body, dict):
        return None
    name, version = body.get("schema"), body.get("v")
    if not isinstance(name, str) or name not in REGISTRY or type(version) is not int:
        return None
    return name, version


# --- paths -------------------------------------------------------------------------------


def check_output(path: str | os.PathLike) -> Path:
    """A path a recording may be written to: its folder exists and it is no folder."""
    out = Path(path)
    if out.is_dir():
        raise RecordingError(f"{out} is a directory, not a file to write")
    if not out.parent.is_dir():
        raise RecordingError(f"cannot write {out}: folder {out.parent} does not exist")
    return out


def check_input(path: str | os.PathLike) -> Path:
    """A path that holds an MCAP file (or the start of one: a file cut within its magic)."""
    src = Path(path)
    if not src.exists():
        raise RecordingError(f"{src}: no such file")
    if not src.is_file():
        raise RecordingError(f"{src} is not a file")
    try:
        with open(src, "rb") as fh:
            head = fh.read(len(MAGIC))
    except OSError as exc:
        raise RecordingError(f"{src}: {exc.strerror}") from None
    # An empty file or a part of the magic is a recording cut before its first record.
    if head != MAGIC[: len(head)]:
        raise RecordingError(f"{src} is not an MCAP file")
    return src


# --- writing -----------------------------------------------------------------------------


class Recorder:
    """Writes samples to an MCAP file, one channel per key (see the module docstring).

    ``prefix`` is the bus prefix the keys are relative to; ``metadata`` goes into the
    ``aifpong`` metadata record at the start of the file. Not thread-safe: one writer.
    Use it as a context manager (or call close()): closing writes the summary and footer.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        prefix: str,
        metadata: Mapping[str, str] | None = None,
        flush_period_s: float = FLUSH_PERIOD_S,
    ) -> None:
        self.path = check_output(path)
        self.prefix = prefix
        self.flush_period_s = flush_period_s
        self.messages = 0
        self.bytes = 0
        self.counts: dict[str, int] = {}
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - close() closes it
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc.strerror}") from None
        self._writer = Writer(
            self._file,
            use_chunking=False,  # every message a record of its own: a cut loses only one
            compression=CompressionType.NONE,
            index_types=IndexType.ATTACHMENT | IndexType.METADATA,
        )
        self._writer.start(profile=PROFILE, library=f"aifpong; {LIBRARY_IDENTIFIER}")
        self._writer.add_metadata(METADATA_NAME, {"prefix": prefix, **(metadata or {})})
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, int], int] = {}
        self._last_flush = time.monotonic()
        self._closed = False
        self.flush()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(
        self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Store one payload on ``key`` (relative to the prefix); publish time defaults to
        the log time."""
        if self._closed:
            raise RecordingError(f"{self.path}: recorder closed")
        if log_time_ns < 0:
            raise ValueError(f"log time {log_time_ns} ns is negative")
        channel = self._channels.get(key)
        if channel is None:
            channel = self._channels[key] = self._register(key, payload)
        count = self.counts.get(key, 0)
        self.counts[key] = count + 1
        self._writer.add_message(
            channel_id=channel,
            log_time=int(log_time_ns),
            data=payload,
            publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
            sequence=count % 2**32,
        )
        self.messages += 1
        self.bytes += len(payload)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_period_s:
            self._file.flush()
            self._last_flush = now

    def _register(self, key: str, payload: bytes) -> int:
        """A new channel for ``key``, its schema the one its first payload names (none
        when that payload names no registered schema)."""
        claimed = envelope(payload)
        schema_id = 0
        meta = {"key": f"{self.prefix}/{key}"}
        if claimed is not None:
            schema_id = self._schemas.get(claimed, 0)
            if not schema_id:
                name, version = claimed
                schema_id = self._writer.register_schema(
                    name=name, encoding=SCHEMA_ENCODING, data=schema_data(name, version)
                )
                self._schemas[claimed] = schema_id
            meta["schema_version"] = str(claimed[1])
        return self._writer.register_channel(
            topic=key, message_encoding=MESSAGE_ENCODING, schema_id=schema_id, metadata=meta
        )

    def flush(self) -> None:
        """Hand everything written so far to the OS."""
        if not self._closed:
            self._file.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary and footer and close the file (again: nothing)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()

    def summary(self) -> dict[str, Any]:
        """What was written: path, messages, payload bytes, messages per key."""
        return {
            "path": str(self.path),
            "messages": self.messages,
            "bytes": self.bytes,
            "topics": dict(sorted(self.counts.items())),
        }


# --- reading -----------------------------------------------------------------------------


def key_filter(keys: Iterable[str] | None) -> Callable[[str], bool]:
    """A predicate on keys: whether a key (relative to the prefix) matches one of the zenoh
    key expressions ``keys`` (``*`` one chunk, ``**`` any number); None or empty: all.
    RecordingError names an invalid expression."""
    patterns = list(keys or [])
    if not patterns or "**" in patterns:
        return lambda key: True
    import zenoh  # only here: readers that take every key never load zenoh

    exprs = []
    for text in patterns:
        try:
            exprs.append(zenoh.KeyExpr(text))
        except zenoh.ZError:
            raise RecordingError(f"{text!r} is not a valid key expression") from None

    def wanted(key: str) -> bool:
        try:
            concrete = zenoh.KeyExpr(key)
        except zenoh.ZError:  # a file made elsewhere may hold topics zenoh would refuse
            return False
        return any(expr.intersects(concrete) for expr in exprs)

    return wanted


@dataclass
class _ChannelInfo:
    key: str
    schema: str  # "" when the channel names no schema
    schema_version: int | None
    wanted: bool


def _scan(path: Path, stats: ReadStats, wanted: Callable[[str], bool]) -> Iterator[Any]:
    """(channel, MCAP message) of every whole message record in file order, then stop: at
    the footer (stats.complete) or at the first record a cut or damage left unreadable
    (stats.unreadable_bytes, logged)."""
    schemas: dict[int, tuple[str, int | None]] = {}
    channels: dict[int, _ChannelInfo] = {}
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        good_end = min(size, len(MAGIC))  # check_input has read the magic
        if size >= len(MAGIC):
            records = StreamReader(fh, record_size_limit=RECORD_SIZE_LIMIT).records
            footer = False
            try:
                for record in records:
                    good_end = fh.tell()
                    if isinstance(record, McapMessage):
                        channel = channels.get(record.channel_id)
                        if channel is not None and channel.wanted:
                            yield channel, record
                    elif isinstance(record, Schema):
                        schemas[record.id] = (record.name, _version_of(record.data))
                    elif isinstance(record, Channel) and record.id not in channels:
                        name, version = schemas.get(record.schema_id, ("", None))
                        channels[record.id] = _ChannelInfo(
                            record.topic, name, version, wanted(record.topic)
                        )
                    elif isinstance(record, Metadata):
                        stats.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Footer):
                        footer = True
                good_end = fh.tell()
                stats.complete = footer  # and the closing magic after it
            except _TAIL_ERRORS:
                pass  # the end of what can be read: a cut mid-record, or damage
        stats.unreadable_bytes = size - good_end
    if stats.unreadable_bytes:
        log.warning(
            "%s: the last %d bytes are unreadable (a file cut short?); read every whole "
            "message before them",
            path,
            stats.unreadable_bytes,
        )


def _version_of(data: bytes) -> int | None:
    """The version in one of our schema records' JSON data (None for other encodings)."""
    try:
        version = json.loads(data).get("version")
    except (ValueError, AttributeError):
        return None
    return version if type(version) is int else None


def _in_log_time_order(records: Iterator[Record], window_ns: int) -> Iterator[Record]:
    """Records sorted by log time through a window: each is held until one at least
    window_ns later has been read (ties keep file order)."""
    held: list[tuple[int, int, Record]] = []
    for n, record in enumerate(records):
        heapq.heappush(held, (record.log_time_ns, n, record))
        limit = record.log_time_ns - window_ns
        while held[0][0] <= limit:
            yield heapq.heappop(held)[2]
    while held:
        yield heapq.heappop(held)[2]


def read_records(
    path: str | os.PathLike,
    keys: list[str] | None = None,
    stats: ReadStats | None = None,
) -> Iterator[Record]:
    """Every whole message of a recording whose key matches one of ``keys`` (zenoh key
    expressions relative to the prefix; None: all), in log-time order (see
    REORDER_WINDOW_NS). A file cut short yields every whole message before the cut, then
    stops without raising. The path and key expressions are checked at once
    (RecordingError); ``stats`` is filled in as the records are read."""
    src = check_input(path)
    wanted = key_filter(keys)
    stats = stats if stats is not None else ReadStats()

    def records() -> Iterator[Record]:
        for channel, msg in _scan(src, stats, wanted):
            stats.records += 1
            yield Record(channel.key, msg.log_time, msg.publish_time, msg.data)

    return _in_log_time_order(records(), REORDER_WINDOW_NS)


def read_messages(
    path: str | os.PathLike,
    keys: list[str] | None = None,
    stats: ReadStats | None = None,
) -> Iterator[tuple[str, float, Message]]:
    """(key, log time in s, decoded message) of every record read_records yields whose
    payload decodes to a valid message; the others are skipped and counted in
    ``stats.undecodable``."""
    stats = stats if stats is not None else ReadStats()
    records = read_records(path, keys, stats)

    def decoded() -> Iterator[tuple[str, float, Message]]:
        for record in records:
            try:
                msg = decode(record.payload)
            except MessageError:
                stats.undecodable += 1
                continue
            yield record.key, record.log_time_ns / 1e9, msg

    return decoded()


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """The metadata records (name -> key/value map) before the first message: the
    ``aifpong`` record says where the recording came from (prefix, source, clock, and for
    `sim --record` the run and its whole configuration as JSON)."""
    src = check_input(path)
    stats = ReadStats()
    for _ in _scan(src, stats, lambda key: True):
        break
    return stats.metadata


def info(path: str | os.PathLike) -> dict[str, Any]:
    """What a recording holds: start, end and duration (s, of log time), message and byte
    counts, and per topic its count, rate (Hz: (count - 1) / its own time span), schema,
    payload bytes; whether the file ended cleanly and how many bytes after its last whole
    record are unreadable; its metadata."""
    src = check_input(path)
    stats = ReadStats()
    topics: dict[str, dict[str, Any]] = {}
    for channel, msg in _scan(src, stats, lambda key: True):
        entry = topics.get(channel.key)
        if entry is None:
            entry = topics[channel.key] = {
                "schema": channel.schema or None,
                "schema_version": channel.schema_version,
                "count": 0,
                "bytes": 0,
                "first_ns": msg.log_time,
                "last_ns": msg.log_time,
            }
        entry["count"] += 1
        entry["bytes"] += len(msg.data)
        entry["first_ns"] = min(entry["first_ns"], msg.log_time)
        entry["last_ns"] = max(entry["last_ns"], msg.log_time)
    return _info_summary(src, stats, topics)


def _info_summary(src: Path, stats: ReadStats, topics: dict[str, dict[str, Any]]) -> dict:
    starts = [t["first_ns"] for t in topics.values()]
    ends = [t["last_ns"] for t in topics.values()]
    start, end = (min(starts), max(ends)) if topics else (None, None)
    shown = {}
    for key in sorted(topics):
        t = topics[key]
        span = (t["last_ns"] - t["first_ns"]) / 1e9
        shown[key] = {
            "schema": t["schema"],
            "schema_version": t["schema_version"],
            "count": t["count"],
            "rate_hz": (t["count"] - 1) / span if span > 0 else None,
            "bytes": t["bytes"],
            "first_s": t["first_ns"] / 1e9,
            "last_s": t["last_ns"] / 1e9,
        }
    return {
        "path": str(src),
        "file_bytes": src.stat().st_size,
        "complete": stats.complete,
        "unreadable_bytes": stats.unreadable_bytes,
        "messages": sum(t["count"] for t in topics.values()),
        "bytes": sum(t["bytes"] for t in topics.values()),
        "start_s": None if start is None else start / 1e9,
        "end_s": None if end is None else end / 1e9,
        "duration_s": None if start is None else (end - start) / 1e9,
        "topics": shown,
        "metadata": stats.metadata,
    }


# --- command line: record, replay, info ----------------------------------------------------

POLL_S = 0.01  # how often `record` drains its taps
PROGRESS_PERIOD_S = 0.25
# `replay` waits this long (s) after its session opens before the first put, so the
# router has told it of the subscribers (puts before that would reach no one), and as long
# after the last put before closing, so the last samples leave the session's queues.
REPLAY_SETTLE_S = 0.5
COMMANDS = ("record", "replay", "info")


def _command_of(parser: argparse.ArgumentParser) -> str:
    """Which of our subcommands a parser is for: the last word of its prog."""
    name = parser.prog.rsplit(" ", 1)[-1]
    if name not in COMMANDS:
        raise ValueError(f"aifpong.recording serves {', '.join(COMMANDS)}, not {name!r}")
    return name


def keys_option(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument(
        "--keys",
        nargs="+",
        action="extend",
        metavar="KEYEXPR",
        help=f"key expressions relative to the prefix ({what}); * matches one chunk, ** any "
        "number, e.g. 'physics/**' 'camera/frame' (default: **, everything)",
    )


def _add_common(parser: argparse.ArgumentParser) -> None:
    connect_option(parser)
    progress_option(parser)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `aifpong record`, `replay` or `info`, whichever ``parser`` is for."""
    command = _command_of(parser)
    if command == "record":
        parser.add_argument("out", metavar="OUT.mcap", help="the recording to write")
        keys_option(parser, "what to record")
        parser.add_argument(
            "--duration", type=positive_number, metavar="S", help="stop after S seconds"
        )
        _add_common(parser)
        parser.add_argument(
            "--foxglove",
            metavar="FOX.mcap",
            help="also write every sample, converted as `aifpong export --foxglove` does, to "
            "an MCAP file Foxglove opens (needs the foxglove extra)",
        )
        parser.epilog = (
            "Every sample is stored byte for byte with its receive wall time as log time "
            "and its zenoh timestamp as publish time (liveliness tokens and query replies "
            "are not samples). Ctrl-C or SIGTERM closes the file cleanly; a JSON summary "
            "goes to stdout."
        )
    elif command == "replay":
        parser.add_argument("inp", metavar="IN.mcap", help="the recording to play")
        parser.add_argument(
            "--rate",
            type=positive_number,
            default=1.0,
            metavar="X",
            help="speed factor: 2 plays twice as fast (default: 1, the recorded timing)",
        )
        keys_option(parser, "what to replay")
        _add_common(parser)
        parser.epilog = (
            "The raw payloads are put on the same keys under this bus's prefix "
            "(bus.prefix), with their recorded spacing scaled by 1/X. A JSON summary goes "
            "to stdout."
        )
    else:
        parser.add_argument("inp", metavar="IN.mcap", help="the recording to describe")
        parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    """Run the subcommand ``args.command``; exit 2 with a message on a bad file or path."""
    command = getattr(args, "command", None)
    try:
        if command == "record":
            return _record(args)
        if command == "replay":
            return _replay(args)
        if command == "info":
            return _info(args)
    except RecordingError as exc:
        print(f"aifpong {command}: {exc}", file=sys.stderr)
        return 2
    raise ValueError(f"aifpong.recording cannot run {command!r}")


class _Status:
    """A one-line rich status on stderr, redrawn at most every PROGRESS_PERIOD_S (or
    nothing, when disabled)."""

    def __init__(self, enabled: bool) -> None:
        self._live: Any = None
        self._next = 0.0
        if enabled:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(console=Console(stderr=True), transient=True, auto_refresh=False)

    def __enter__(self) -> _Status:
        if self._live is not None:
            self._live.start()
        return self

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if self._live is not None and (force or now >= self._next):
            self._next = now + PROGRESS_PERIOD_S
            self._live.update(text, refresh=True)

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.stop()


def _progress_enabled(args: argparse.Namespace) -> bool:
    return sys.stderr.isatty() if args.progress is None else bool(args.progress)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


# --- record ---


def _stamp_ns(stamp: Any, fallback_ns: int) -> int:
    """A zenoh timestamp in ns since the Unix epoch (the fallback when there is none)."""
    if stamp is None:
        return fallback_ns
    return int(stamp.get_time_as_ntp64().as_nanos())


class _Owners:
    """Which tap keeps a sample: the first whose key expression matches its key, so keys
    that several of the given expressions match are stored once."""

    def __init__(self, patterns: list[str]) -> None:
        self._filters = [key_filter([p]) for p in patterns]
        self._owner: dict[str, int] = {}

    def keeps(self, index: int, key: str) -> bool:
        owner = self._owner.get(key)
        if owner is None:
            owner = next((i for i, f in enumerate(self._filters) if f(key)), index)
            self._owner[key] = owner
        return owner == index


def _drain(taps: list[Any], owners: _Owners, recorder: Recorder, fox: Any = None) -> None:
    """Write what every tap holds, in receive order (and to the Foxglove file ``fox``)."""
    batch = []
    for index, tap in enumerate(taps):
        for key, payload, recv_wall, stamp in tap.drain():
            if owners.keeps(index, key):
                batch.append((recv_wall, key, payload, stamp))
    batch.sort(key=lambda item: item[0])
    for recv_wall, key, payload, stamp in batch:
        log_ns = int(recv_wall * 1e9)
        recorder.write(key, payload, log_ns, _stamp_ns(stamp, log_ns))
        if fox is not None:
            fox.sink.log_payload(key, payload, log_ns)


def _foxglove_file(args: argparse.Namespace, out: Path, meta: dict[str, str]) -> Any:
    """The Foxglove file `record --foxglove` writes as it records (aifpong.foxglove, the
    conversion `export --foxglove` makes), or a null context without the option."""
    if args.foxglove is None:
        return contextlib.nullcontext()
    from aifpong import foxglove

    if Path(args.foxglove).resolve() == out.resolve():
        raise RecordingError("--foxglove names the recording itself: give another file")
    meta = {"prefix": args.cfg.bus.prefix, **meta}
    try:
        return foxglove.foxglove_file(args.foxglove, meta, args.cfg, "--foxglove")
    except foxglove.FoxgloveError as exc:
        raise RecordingError(str(exc)) from None


def _record(args: argparse.Namespace) -> int:
    """`aifpong record`: tap the key expressions, write every sample until stopped."""
    from aifpong.cli import wait_for_signal
    from shared.bus import connected_bus

    out = check_output(args.out)
    patterns = list(dict.fromkeys(args.keys or ["**"]))
    for pattern in patterns:
        key_filter([pattern])  # refuse a bad expression before connecting
    stop = wait_for_signal()
    meta = {"source": "bus", "clock": "wall", "keys": " ".join(patterns)}
    fox_file = _foxglove_file(args, out, meta)  # a missing extra is refused before connecting
    with fox_file as fox, connected_bus(args.cfg.bus, "record", connect=args.connect) as bus:
        taps = [bus.tap(pattern) for pattern in patterns]
        owners = _Owners(patterns)
        start = time.monotonic()
        end = None if args.duration is None else start + args.duration
        with Recorder(out, bus.prefix, meta) as recorder, _Status(_progress_enabled(args)) as st:
            _say(f"record: recording {', '.join(map(bus.key, patterns))} to {out}")
            while not stop.is_set() and (end is None or time.monotonic() < end):
                _drain(taps, owners, recorder, fox)
                st.show(_record_line(recorder, time.monotonic() - start, taps))
                stop.wait(POLL_S)
            _drain(taps, owners, recorder, fox)
        elapsed = time.monotonic() - start
    summary = {
        **recorder.summary(),
        "elapsed_s": round(elapsed, 3),
        "drops": sum(tap.stats.drops for tap in taps),
    }
    if fox is not None:
        summary["foxglove"] = fox.summary()
    print(json.dumps(summary), flush=True)
    return 0


def _record_line(recorder: Recorder, elapsed: float, taps: list[Any]) -> str:
    drops = sum(tap.stats.drops for tap in taps)
    line = f"record: {recorder.messages} messages, {recorder.bytes / 1e6:.2f} MB, {elapsed:.1f} s"
    return line + (f", {drops} dropped" if drops else "")


# --- replay ---


def _recorded_span_s(path: Path) -> float | None:
    """The recording's log-time span from its summary (None for a cut file: no summary)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # a cut or foreign file: no summary to trust, only a shorter display
        return None
    stats = None if summary is None else summary.statistics
    if stats is None or not stats.message_count:
        return None
    return (stats.message_end_time - stats.message_start_time) / 1e9


def _replay(args: argparse.Namespace) -> int:
    """`aifpong replay`: put every recorded payload on its key, at the recorded spacing."""
    from aifpong.cli import wait_for_signal
    from shared.bus import connected_bus

    src = check_input(args.inp)
    stats = ReadStats()
    records = read_records(src, args.keys, stats)
    span = _recorded_span_s(src)
    total = None if span is None else span / args.rate
    stop = wait_for_signal()
    counts: dict[str, int] = {}
    played = _Played()
    with connected_bus(args.cfg.bus, "replay", connect=args.connect) as bus:
        stop.wait(REPLAY_SETTLE_S)
        _say(f"replay: {src} onto {bus.key('**')} at x{args.rate:g}")
        with _Status(_progress_enabled(args)) as status:
            for record in records:
                if stop.is_set() or not played.wait_for(record, args.rate, stop):
                    break
                bus.put_raw(record.key, record.payload)
                counts[record.key] = counts.get(record.key, 0) + 1
                played.bytes += len(record.payload)
                status.show(played.line(sum(counts.values()), total))
        stop.wait(REPLAY_SETTLE_S)
    summary = {
        "path": str(src),
        "messages": sum(counts.values()),
        "bytes": played.bytes,
        "topics": dict(sorted(counts.items())),
        "rate": args.rate,
        "recorded_s": played.recorded_s(),
        "wall_s": round(played.wall_s(), 3),
        "late_ms_max": round(played.late_s * 1e3, 3),
        "unreadable_bytes": stats.unreadable_bytes,
        "interrupted": stop.is_set(),
    }
    print(json.dumps(summary), flush=True)
    return 0


class _Played:
    """The replay clock: the first record's log time is now, the others follow at 1/rate;
    how late the worst put was."""

    def __init__(self) -> None:
        self.first_ns: int | None = None
        self.last_ns = 0
        self.start = self.last_put = 0.0
        self.late_s = 0.0
        self.bytes = 0

    def wait_for(self, record: Record, rate: float, stop: Any) -> bool:
        """Sleep until the record is due; False when stopped meanwhile."""
        if self.first_ns is None:
            self.first_ns, self.start = record.log_time_ns, time.monotonic()
        self.last_ns = record.log_time_ns
        due = self.start + (record.log_time_ns - self.first_ns) / 1e9 / rate
        delay = due - time.monotonic()
        if delay > 0 and stop.wait(delay):
            return False
        self.late_s = max(self.late_s, -delay)
        self.last_put = time.monotonic()
        return True

    def recorded_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9

    def wall_s(self) -> float:
        return self.last_put - self.start

    def line(self, messages: int, total_s: float | None) -> str:
        of = "" if total_s is None else f" of {total_s:.1f}"
        return f"replay: {messages} messages, {self.bytes / 1e6:.2f} MB, {self.wall_s():.1f}{of} s"


# --- info ---


def _info(args: argparse.Namespace) -> int:
    """`aifpong info`: a table (or JSON) of what a recording holds."""
    summary = info(args.inp)
    if args.json:
        print(json.dumps(summary))
    else:
        _print_info(summary)
    return 0


def _when(seconds: float | None, clock: str) -> str:
    """A log time for people: a UTC date for wall-clock recordings, else sim seconds."""
    if seconds is None:
        return "-"
    if clock == "wall":
        import datetime

        stamp = datetime.datetime.fromtimestamp(seconds, tz=datetime.UTC)
        return stamp.isoformat(timespec="milliseconds")
    return f"t = {seconds:.3f} s"


def _print_info(s: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    meta = s["metadata"].get(METADATA_NAME, {})
    clock = meta.get("clock", "wall")
    duration = s["duration_s"]
    state = "complete" if s["complete"] else f"cut short ({s['unreadable_bytes']} bytes unread)"
    title = (
        f"{s['path']}: {s['messages']} messages, {s['bytes'] / 1e6:.2f} MB, "
        f"{'-' if duration is None else f'{duration:.3f} s'} ({meta.get('source', '?')}, "
        f"{state})"
    )
    span = f"from {_when(s['start_s'], clock)} to {_when(s['end_s'], clock)}"
    table = Table(title=title, caption=f"{span}; prefix {meta.get('prefix', '?')}")
    for column in ("topic", "schema", "count", "rate (Hz)", "bytes"):
        table.add_column(column, justify="left" if column in ("topic", "schema") else "right")
    for key, t in s["topics"].items():
        schema = "-" if t["schema"] is None else f"{t['schema']} v{t['schema_version']}"
        rate = "-" if t["rate_hz"] is None else f"{t['rate_hz']:.2f}"
        table.add_row(key, schema, str(t["count"]), rate, f"{t['bytes']:,}")
    Console().print(table)
