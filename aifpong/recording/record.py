"""`aifpong record`, `aifpong replay` and `aifpong info`: a recording made off the bus,
played back onto it at its timing, and described.

The files themselves (their layout, the writer and the readers) are
aifpong.recording.files; `record --foxglove` writes its Foxglove file through
aifpong.recording.foxglove, as `aifpong export --foxglove` does.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from typing import Any

from aifpong.options import (
    connect_option,
    keys_option,
    positive_number,
    progress_option,
    wait_for_signal,
)
from aifpong.recording.files import (
    METADATA_NAME,
    ReadStats,
    Record,
    Recorder,
    RecordingError,
    check_input,
    check_output,
    info,
    key_filter,
    read_records,
)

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
        raise ValueError(f"aifpong.recording.record serves {', '.join(COMMANDS)}, not {name!r}")
    return name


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
    raise ValueError(f"aifpong.recording.record cannot run {command!r}")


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
    """The Foxglove file `record --foxglove` writes as it records (aifpong.recording.foxglove,
    the conversion `export --foxglove` makes), or a null context without the option."""
    if args.foxglove is None:
        return contextlib.nullcontext()
    from aifpong.recording import foxglove

    if Path(args.foxglove).resolve() == out.resolve():
        raise RecordingError("--foxglove names the recording itself: give another file")
    meta = {"prefix": args.cfg.bus.prefix, **meta}
    try:
        return foxglove.foxglove_file(args.foxglove, meta, args.cfg, "--foxglove")
    except foxglove.FoxgloveError as exc:
        raise RecordingError(str(exc)) from None


def _record(args: argparse.Namespace) -> int:
    """`aifpong record`: tap the key expressions, write every sample until stopped."""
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
