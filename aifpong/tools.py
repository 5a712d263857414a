"""Bus tools for people: `aifpong echo` (decoded messages) and `aifpong hz` (rates).

Both tap a key expression relative to the prefix (wildcards allowed) through shared.bus
and never crash on what arrives: a payload that does not decode is reported on stderr and
counted. Output goes to stdout one line per message or report, flushed, so the tools pipe
well into jq, grep or a file.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

from aifpong.options import wait_for_signal
from shared.bus import Bus, Tap, open_session
from shared.config import Config
from shared.messages import Message, MessageError, decode, to_jsonable

POLL_S = 0.005  # how often the tools drain their tap: well under any topic's period
REPORT_PERIOD_S = 1.0
ARRAY_SHOWN = 8  # arrays longer than this print as a shape in the plain format


class Session:
    """A tool's session and bus, closed on exit."""

    def __init__(self, cfg: Config, connect: list[str] | None, name: str) -> None:
        self.session = open_session(cfg.bus, connect=connect)
        self.bus = Bus(self.session, cfg.bus.prefix, name)

    def __enter__(self) -> Bus:
        return self.bus

    def __exit__(self, *_: object) -> None:
        self.bus.close()
        self.session.close()


def _emit(line: str, stream=None) -> None:
    stream = stream or sys.stdout
    stream.write(line + "\n")
    stream.flush()


def _quiet_stdout() -> None:
    """After a broken pipe, point stdout at /dev/null so exiting does not raise again."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())


# --- echo ------------------------------------------------------------------------------


def plain(key: str, msg: Message) -> str:
    """A one-line human view of a message: key, schema, envelope, then the fields."""
    fields = msg.fields()
    head = f"{key} [{msg.SCHEMA}] seq={fields.pop('seq')} t={fields.pop('t'):.4f}"
    fields.pop("sender")
    body = " ".join(f"{name}={_short(value)}" for name, value in fields.items())
    return f"{head} from {msg.sender}: {body}"


def _short(value: Any) -> str:
    if isinstance(value, np.ndarray):
        if value.size > ARRAY_SHOWN:
            return f"<{value.dtype} array {'x'.join(map(str, value.shape))}>"
        return np.array2string(value, precision=4, separator=",", suppress_small=True)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return json.dumps(value, separators=(",", ":"))[:200]
    return str(value)


def _render(key: str, msg: Message, as_json: bool) -> str:
    if as_json:
        return json.dumps({"key": key, **to_jsonable(msg)}, separators=(",", ":"))
    return plain(key, msg)


def echo(args: argparse.Namespace, cfg: Config) -> int:
    """Print every valid message on the key expression until --count, --duration or ^C."""
    stop = wait_for_signal()
    good = bad = 0
    end = None if args.duration is None else time.monotonic() + args.duration
    with Session(cfg, args.connect, "echo") as bus:
        tap = bus.tap(args.keyexpr)
        _emit(f"echo: subscribed to {bus.key(args.keyexpr)}", sys.stderr)
        try:
            while not stop.is_set() and (args.count is None or good < args.count):
                if end is not None and time.monotonic() >= end:
                    break
                for key, payload, _, _ in tap.drain():
                    try:
                        msg = decode(payload)
                    except MessageError as exc:
                        bad += 1
                        _emit(
                            f"echo: bad message on {key} ({len(payload)} bytes): {exc}", sys.stderr
                        )
                        continue
                    good += 1
                    _emit(_render(key, msg, args.json))
                    if args.count is not None and good >= args.count:
                        break
                time.sleep(POLL_S)
        except BrokenPipeError:  # `aifpong echo ... | head`: the reader has had enough
            _quiet_stdout()
            return 0
        _emit(f"echo: {good} messages, {bad} bad", sys.stderr)
    return 0


# --- hz --------------------------------------------------------------------------------


class RateWindow:
    """Arrival times of one key over the last ``window_s`` seconds and their statistics."""

    def __init__(self, window_s: float) -> None:
        self.window_s = window_s
        self.times: collections.deque[float] = collections.deque()
        self.total = 0

    def add(self, t: float) -> None:
        self.times.append(t)
        self.total += 1

    def trim(self, now: float) -> None:
        while self.times and self.times[0] < now - self.window_s:
            self.times.popleft()

    def report(self) -> dict[str, Any]:
        """Rate = (n - 1) / span of the window; interval min/max/std in seconds."""
        n = len(self.times)
        out: dict[str, Any] = {"count": self.total, "window": n}
        if n < 2:
            return {**out, "rate_hz": None, "min_s": None, "max_s": None, "std_s": None}
        gaps = np.diff(np.asarray(self.times))
        span = self.times[-1] - self.times[0]
        return {
            **out,
            "rate_hz": (n - 1) / span if span > 0 else math.inf,
            "min_s": float(gaps.min()),
            "max_s": float(gaps.max()),
            "std_s": float(gaps.std()),
        }


def _hz_line(key: str, r: dict[str, Any]) -> str:
    if r["rate_hz"] is None:
        return f"{key}: {r['count']} messages, too few for a rate"
    return (
        f"{key}: average rate {r['rate_hz']:.3f} Hz  min {r['min_s']:.5f}s "
        f"max {r['max_s']:.5f}s  std dev {r['std_s']:.5f}s  window {r['window']}"
    )


def _report(windows: dict[str, RateWindow], as_json: bool) -> None:
    now = time.time()
    for key in sorted(windows):
        windows[key].trim(now)
        report = windows[key].report()
        _emit(json.dumps({"key": key, **report}) if as_json else _hz_line(key, report))


def _collect(tap: Tap, windows: dict[str, RateWindow], window_s: float) -> None:
    for key, _, recv_wall, _ in tap.drain():
        if key not in windows:
            windows[key] = RateWindow(window_s)
        windows[key].add(recv_wall)


def hz(args: argparse.Namespace, cfg: Config) -> int:
    """Report the rate of every key matching KEYEXPR once a second, like `ros2 topic hz`."""
    stop = wait_for_signal()
    windows: dict[str, RateWindow] = {}
    start = time.monotonic()
    next_report = start + REPORT_PERIOD_S
    with Session(cfg, args.connect, "hz") as bus:
        tap = bus.tap(args.keyexpr)
        _emit(f"hz: subscribed to {bus.key(args.keyexpr)}", sys.stderr)
        try:
            while not stop.is_set():
                now = time.monotonic()
                if args.duration is not None and now - start >= args.duration:
                    break
                _collect(tap, windows, args.window)
                if now >= next_report:
                    next_report += REPORT_PERIOD_S
                    _report(windows, args.json)
                time.sleep(POLL_S)
            _collect(tap, windows, args.window)
            if not windows:
                _emit(f"hz: no messages on {bus.key(args.keyexpr)}", sys.stderr)
            _report(windows, args.json)
        except BrokenPipeError:
            _quiet_stdout()
    return 0
