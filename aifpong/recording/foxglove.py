"""Foxglove: `aifpong export RUN.mcap --foxglove OUT.mcap`, the live Foxglove file of
`aifpong record --foxglove`, and `aifpong foxglove` (the live bus on Foxglove's WebSocket
protocol).

Foxglove reads no msgpack, so all three convert our messages with the one converter,
aifpong.recording.foxglove_convert (the channels are listed there), and log them to a Foxglove SDK
context with the log time they were recorded or received at: the SDK's MCAP writer
(chunked, zstd) or its WebSocket server is the context's sink. This module is the shell:
files, the bus, the server; it imports the SDK only when a command runs, so without the
``foxglove`` extra every command here says what to install and exits 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

from aifpong.options import (
    connect_option,
    keys_option,
    port_number,
    positive_number,
    wait_for_signal,
)
from aifpong.recording.files import (
    METADATA_NAME,
    RecordingError,
    check_output,
    key_filter,
    read_metadata,
    read_records,
)
from shared.config import Config
from shared.messages import Message, MessageError, decode

COMMANDS = ("export", "foxglove")
INSTALL = "pip install -e '.[foxglove]'"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
POLL_S = 0.01  # how often the server drains its tap
SERVER_NAME = "aifpong"


class FoxgloveError(Exception):
    """What the Foxglove side cannot do: a file it cannot write, a port it cannot listen
    on, a recording that is not ours."""


class ExtraMissing(FoxgloveError):
    """The Foxglove SDK is not installed: the message is a whole sentence saying what to
    install."""


def _sdk(what: str) -> Any:
    """The Foxglove SDK module; ExtraMissing naming the extra to install when it is not
    (``what``: the command, as the sentence starts)."""
    try:
        import foxglove
    except ImportError:
        raise ExtraMissing(f"{what} needs the foxglove extra: {INSTALL}") from None
    return foxglove


# --- the sink: converted messages onto a Foxglove context --------------------------------


class FoxgloveSink:
    """Converts our messages (aifpong.recording.foxglove_convert.convert) and logs them on a
    Foxglove context, one channel per Foxglove topic, made when its first message comes.
    Counts what came in, what went out per topic, what did not decode, and what a topic's
    channel refused (a key whose schema changed: its first schema keeps the channel)."""

    def __init__(self, foxglove: Any, context: Any, table: Any) -> None:
        from aifpong.recording import foxglove_convert

        self._fox = foxglove
        self._convert = foxglove_convert.convert
        self._context = context
        self._table = table
        self._channels: dict[str, tuple[Any, str]] = {}
        self.received = 0
        self.undecodable = 0
        self.mismatched = 0
        self.written: Counter[str] = Counter()

    def log(self, key: str, msg: Message, log_time_ns: int) -> None:
        """Log the Foxglove messages of one of ours, received on ``key`` at log_time_ns."""
        self.received += 1
        for out in self._convert(key, msg, log_time_ns, self._table):
            channel = self._channel(out)
            if channel is None:
                self.mismatched += 1
                continue
            channel.log(out.message, log_time=log_time_ns)
            self.written[out.topic] += 1

    def log_payload(self, key: str, payload: bytes, log_time_ns: int) -> bool:
        """Decode a raw bus payload (shared.messages.decode) and log it; False (and counted)
        when it does not decode."""
        try:
            msg = decode(payload)
        except MessageError:
            self.undecodable += 1
            return False
        self.log(key, msg, log_time_ns)
        return True

    def _channel(self, out: Any) -> Any:
        """The channel of out's topic (made now if new); None when the topic's channel
        carries another schema."""
        kind = out.schema["title"] if out.schema is not None else type(out.message).__name__
        found = self._channels.get(out.topic)
        if found is not None:
            return found[0] if found[1] == kind else None
        if out.schema is not None:
            channel = self._fox.Channel(out.topic, schema=out.schema, context=self._context)
        else:  # an SDK message: its typed channel (protobuf, the SDK's schema)
            channel_class = getattr(self._fox.channels, f"{kind}Channel")
            channel = channel_class(out.topic, context=self._context)
        self._channels[out.topic] = (channel, kind)
        return channel

    def summary(self) -> dict[str, Any]:
        """Messages in, undecodable, refused by a channel, and messages out per topic."""
        return {
            "received": self.received,
            "undecodable": self.undecodable,
            "mismatched": self.mismatched,
            "written": sum(self.written.values()),
            "topics": dict(sorted(self.written.items())),
        }


def table_of(metadata: dict[str, str], cfg: Config) -> Any:
    """The table a recording was played on: its own configuration's (sim --record keeps it
    in the metadata), else ``cfg``'s."""
    from aifpong.recording.foxglove_convert import Table

    text = metadata.get("config")
    if text:
        try:
            physics = json.loads(text)["physics"]
            return Table(
                float(physics["player_x"]), float(physics["opponent_x"]), float(physics["goal_x"])
            )
        except (ValueError, KeyError, TypeError):
            pass  # a configuration we cannot read: the command's own is the next best
    return Table.of(cfg.physics)


class FoxgloveFile:
    """A Foxglove MCAP file being written: a context whose sink is the SDK's MCAP writer,
    ``sink`` logging onto it, and an ``aifpong`` metadata record. ``what`` names the
    command in the message when the SDK is missing. Use it as a context manager."""

    def __init__(
        self, path: str | os.PathLike, metadata: dict[str, str], table: Any, what: str
    ) -> None:
        foxglove = _sdk(what)
        try:
            self.path = check_output(path)
        except RecordingError as exc:
            raise FoxgloveError(str(exc)) from None
        context = foxglove.Context()
        try:
            self._writer = foxglove.open_mcap(self.path, allow_overwrite=True, context=context)
        except OSError as exc:
            raise FoxgloveError(f"cannot write {self.path}: {exc}") from None
        self._writer.write_metadata(METADATA_NAME, {k: str(v) for k, v in metadata.items()})
        self.sink = FoxgloveSink(foxglove, context, table)
        self._closed = False

    def __enter__(self) -> FoxgloveFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the file (its summary and footer); again: nothing."""
        if not self._closed:
            self._closed = True
            self._writer.close()

    def summary(self) -> dict[str, Any]:
        return {"path": str(self.path), **self.sink.summary()}


def foxglove_file(
    path: str | os.PathLike, metadata: dict[str, str], cfg: Config, what: str
) -> FoxgloveFile:
    """The Foxglove file a command writes live beside its recording (`record --foxglove`),
    on the table of ``cfg``."""
    _sdk(what)  # the table's type comes with the converter, which needs the SDK
    return FoxgloveFile(path, metadata, table_of(metadata, cfg), what)


# --- export ------------------------------------------------------------------------------


def export(
    src: str | os.PathLike, out: str | os.PathLike, cfg: Config, keys: list[str] | None = None
) -> dict[str, Any]:
    """Write the Foxglove file of one of our recordings: every record whose key matches
    ``keys`` (None: all) converted at its log time; records that do not decode are skipped
    and counted. FoxgloveError or RecordingError say what is wrong with the paths."""
    what = "aifpong export --foxglove"
    _sdk(what)  # what to install comes before anything about the files
    metadata = read_metadata(src).get(METADATA_NAME)
    if metadata is None:
        raise FoxgloveError(f"{src} is not an aifpong recording (no {METADATA_NAME!r} metadata)")
    if Path(out).resolve() == Path(src).resolve():
        raise FoxgloveError(f"{out} is the recording itself: write the export elsewhere")
    records = read_records(src, keys)
    meta = {**metadata, "exported_from": str(src)}
    start = time.monotonic()
    with FoxgloveFile(out, meta, table_of(metadata, cfg), what) as fox:
        for record in records:
            fox.sink.log_payload(record.key, record.payload, record.log_time_ns)
    return {"source": str(src), **fox.summary(), "wall_s": round(time.monotonic() - start, 3)}


def _export(args: argparse.Namespace) -> int:
    summary = export(args.inp, args.foxglove, args.cfg, args.keys)
    print(json.dumps(summary), flush=True)
    _say(
        f"export: {summary['received']} messages to {summary['written']} Foxglove messages "
        f"in {args.foxglove}; {summary['undecodable']} skipped (did not decode)"
    )
    return 0


# --- the live server -----------------------------------------------------------------------


def _serve(args: argparse.Namespace) -> int:
    """`aifpong foxglove`: the bus, converted, on the SDK's WebSocket server until stopped."""
    from shared.bus import connected_bus

    foxglove = _sdk("aifpong foxglove")
    from aifpong.recording.foxglove_convert import Table  # after the check: it needs the SDK

    patterns = list(dict.fromkeys(args.keys or ["**"]))
    wanted = key_filter(patterns)  # a bad expression is refused before anything starts
    context = foxglove.Context()
    try:
        server = foxglove.start_server(
            name=SERVER_NAME, host=args.host, port=args.port, context=context
        )
    except RuntimeError as exc:  # the SDK's error for a port in use or a bad host
        raise FoxgloveError(f"cannot serve on {args.host}:{args.port}: {exc}") from None
    sink = FoxgloveSink(foxglove, context, Table.of(args.cfg.physics))
    stop = wait_for_signal()
    end = None if args.duration is None else time.monotonic() + args.duration
    try:
        with connected_bus(args.cfg.bus, "foxglove", connect=args.connect) as bus:
            # One expression is subscribed as it is; several through everything, filtered,
            # so a key two of them match is logged once.
            tap = bus.tap(patterns[0] if len(patterns) == 1 else "**")
            _say(
                f"foxglove: serving {', '.join(map(bus.key, patterns))} on "
                f"ws://{args.host}:{server.port} (in Foxglove: Open connection, Foxglove "
                "WebSocket, that URL)"
            )
            while not stop.is_set() and (end is None or time.monotonic() < end):
                for key, payload, recv_wall, _ in tap.drain():
                    if wanted(key):
                        sink.log_payload(key, payload, int(recv_wall * 1e9))
                stop.wait(POLL_S)
    finally:
        server.stop()
    print(json.dumps(sink.summary()), flush=True)
    return 0


# --- command line --------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `aifpong export` or `aifpong foxglove`, whichever ``parser`` is for."""
    command = parser.prog.rsplit(" ", 1)[-1]
    if command == "export":
        parser.add_argument("inp", metavar="RUN.mcap", help="one of our recordings")
        parser.add_argument(
            "--foxglove",
            required=True,
            metavar="OUT.mcap",
            help="write an MCAP file Foxglove opens (JSON, protobuf images and 3D scenes)",
        )
        keys_option(parser, "what to export")
        parser.epilog = (
            "Every message keeps its recorded log time; one that does not decode is skipped "
            "and counted. A JSON summary goes to stdout. Needs the foxglove extra."
        )
    elif command == "foxglove":
        parser.add_argument(
            "--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST})"
        )
        parser.add_argument(
            "--port",
            type=port_number,
            default=DEFAULT_PORT,
            help=f"port to listen on (default {DEFAULT_PORT}; 0: any free one, printed)",
        )
        keys_option(parser, "what to serve")
        connect_option(parser)
        parser.add_argument(
            "--duration", type=positive_number, metavar="S", help="stop after S seconds"
        )
        parser.epilog = (
            "Serves the bus's messages, converted as `export --foxglove` converts them, on "
            "Foxglove's WebSocket protocol, with their receive wall time as log time. Ctrl-C "
            "stops it. Needs the foxglove extra."
        )
    else:
        served = ", ".join(COMMANDS)
        raise ValueError(f"aifpong.recording.foxglove serves {served}, not {command!r}")


def run(args: argparse.Namespace) -> int:
    """Run ``args.command``; exit 2 with a message when the extra is missing or a path,
    port or recording is wrong."""
    command = getattr(args, "command", None)
    try:
        if command == "export":
            return _export(args)
        if command == "foxglove":
            return _serve(args)
    except ExtraMissing as exc:
        print(exc, file=sys.stderr)
        return 2
    except (FoxgloveError, RecordingError) as exc:
        print(f"aifpong {command}: {exc}", file=sys.stderr)
        return 2
    raise ValueError(f"aifpong.recording.foxglove cannot run {command!r}")


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)
