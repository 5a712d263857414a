"""The one owner of recordings: MCAP files of raw bus payloads, their writer and readers
(the commands that make and play them are aifpong.recording.record).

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

import dataclasses
import heapq
import json
import logging
import math
import os
import struct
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

from shared.messages import REGISTRY, Message, MessageError, decode, layout

log = logging.getLogger("aifpong.recording.files")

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
