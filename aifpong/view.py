"""`aifpong view [RUN.mcap]`: the match in a web page, live from the bus or from a recording.

The page (aifpong/view_static/: plain ES modules, no build step) draws what a websocket
pushes it: a JSON snapshot about ten times a second (aifpong.view_core.snapshot) and, only
when a new camera frame came, that frame as PNG in a binary message (a 4-byte little-endian
frame id, then the PNG). Live, one pump drains the bus's latest-value inboxes at 10 Hz and
feeds a bounded Timeline and a monitor Watcher (the services panel shows what
``aifpong monitor`` shows); it builds snapshots only while a page is open. From a
recording, the whole file is read into a Timeline first, and each page has its own
playback clock (play, pause, seek, speed) driven by the controls it sends back.

The server is aiohttp (the ``view`` extra), on 127.0.0.1 only, in a thread of its own with
its own event loop, so ``aifpong up --view`` runs it beside its supervisor against up's
router. A missing extra, an unreadable or foreign recording and a port in use end the
command with one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import errno
import json
import logging
import os
import struct
import sys
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any, Protocol

from aifpong.monitor import Watcher
from aifpong.options import UsageError, connect_option, port_number, wait_for_signal
from aifpong.view_core import (
    EVENT_KEY,
    FRAME_KEY,
    INTERO_KEY,
    PLOT_WINDOW_S,
    PROPRIO_KEY,
    SCHEMAS,
    SENSORY_KEY,
    STATE_KEY,
    Player,
    Timeline,
    frame_png,
    services_view,
    snapshot,
)
from shared.bus import Bus
from shared.config import Config
from shared.service import Subscription

log = logging.getLogger("aifpong.view")

HOST = "127.0.0.1"  # the view shows the match to this machine only
DEFAULT_PORT = 8080
PUSH_PERIOD_S = 0.1  # snapshots at 10 Hz: smooth enough, and frames come at 5 Hz
ALIVE_PERIOD_S = 0.5  # liveliness queries (as `up` makes them)
WANTED_S = 2.0  # /snapshot.json keeps the live pump building snapshots this long
PNG_CACHE = 64  # a recording's frames encoded lately (seeking back and forth)
STATIC_DIR = Path(__file__).resolve().parent / "view_static"
EXTRA_HINT = "pip install -e '.[view]'"
# Drained in this order, so a belief's target error is measured against the state it used.
LIVE_KEYS = (STATE_KEY, FRAME_KEY, SENSORY_KEY, PROPRIO_KEY, INTERO_KEY)


class ViewError(Exception):
    """What stops the view before it serves: a bad recording, a port in use (exit 2)."""


class MissingExtra(ViewError):
    """The server library is not installed (its message names the extra)."""


def require_server(command: str) -> Any:
    """aiohttp's web module, or MissingExtra saying which extra to install."""
    try:
        from aiohttp import web
    except ImportError:
        raise MissingExtra(f"{command} needs the view extra: {EXTRA_HINT}") from None
    return web


# --- sources: what the pages are shown -------------------------------------------------------


class Session(Protocol):
    """One open page's feed."""

    def control(self, command: dict[str, Any]) -> None: ...

    def next(self, now: float) -> tuple[str | None, int | None]:
        """(snapshot JSON, its frame id) when there is something new to send, else
        (None, None)."""
        ...

    def png(self, frame_id: int) -> bytes | None: ...

    def close(self) -> None: ...


class Source(Protocol):
    def open(self) -> Session: ...

    async def run(self) -> None:
        """Background work while the server runs (the live pump)."""
        ...

    async def current(self) -> str:
        """The snapshot JSON now (for /snapshot.json)."""
        ...


class LiveSource:
    """A running match on a Bus: the pump (drain, timeline, watcher) and its snapshots."""

    def __init__(self, bus: Bus, stats_period_s: float) -> None:
        self.bus = bus
        self.watcher = Watcher(bus, stats_period_s)
        # Every level 2 belief (25 Hz), so the one of a frame's time is there to draw over
        # it; of the rest the newest at each step is enough.
        self.inboxes = {
            key: bus.subscribe(
                key, Subscription(SCHEMAS[key], latest=key != SENSORY_KEY, queue_size=256)
            )
            for key in LIVE_KEYS
        }
        self.timeline = Timeline(keep_s=PLOT_WINDOW_S + 2.0)
        self.clients = 0
        self.wanted_until = 0.0
        # What the pump built last: (version, snapshot JSON, frame id); replaced whole, so
        # the event loop's readers never see a half-built one.
        self.latest: tuple[int, str, int | None] = (0, "", None)
        self._png: tuple[int, bytes] | None = None
        self._lock = threading.Lock()  # the watcher's state: pump thread and alive task

    # The pump runs in a worker thread (decoding, JSON), never on the event loop.
    def step(self) -> None:
        """Drain every inbox into the timeline and the watcher; build a snapshot when a
        page (or a /snapshot.json request) wants one."""
        for key in LIVE_KEYS:
            for msg, _ in self.bus.receive(self.inboxes[key]):
                self.timeline.add(key, msg)
        with self._lock:
            state = self.watcher.poll(liveliness=False)
            if not (self.clients or time.monotonic() < self.wanted_until):
                return
            snap = snapshot(
                self.timeline,
                self.timeline.newest_t,
                mode="live",
                game=state.game(),
                services=services_view(state.snapshot()),
                dropped=self.dropped(),
            )
        frame_id = snap["frame"]["id"] if snap["frame"] else None
        if frame_id is not None and (self._png is None or self._png[0] != frame_id):
            image = self.timeline.frame_image(frame_id)
            if image is not None:
                self._png = (frame_id, frame_png(image))
        self.latest = (self.latest[0] + 1, json.dumps(snap), frame_id)

    def dropped(self) -> dict[str, int]:
        """Messages that failed to decode, per key the view subscribes to."""
        keys = (*LIVE_KEYS, EVENT_KEY, "*/stats")
        return {key: self.bus.stats[key].bad for key in keys if key in self.bus.stats}

    def png(self, frame_id: int) -> bytes | None:
        held = self._png
        return held[1] if held is not None and held[0] == frame_id else None

    async def run(self) -> None:
        await asyncio.gather(self._pump(), self._liveliness())

    async def _pump(self) -> None:
        while True:
            started = time.monotonic()
            try:
                await asyncio.to_thread(self.step)
            except Exception:  # one bad step must not end the view
                log.exception("view: a pump step failed")
            await asyncio.sleep(max(PUSH_PERIOD_S - (time.monotonic() - started), 0.01))

    async def _liveliness(self) -> None:
        while True:
            try:
                names = await asyncio.to_thread(self.bus.alive)
                with self._lock:
                    self.watcher.state.set_alive(names)
            except Exception:  # a failed query: the next one will tell
                log.debug("view: liveliness query failed", exc_info=True)
            await asyncio.sleep(ALIVE_PERIOD_S)

    def open(self) -> Session:
        return LiveSession(self)

    async def current(self) -> str:
        self.wanted_until = time.monotonic() + WANTED_S
        version = self.latest[0]
        for _ in range(20):  # the next pump step builds one
            if self.latest[0] != version:
                break
            await asyncio.sleep(PUSH_PERIOD_S / 2)
        return self.latest[1]


class LiveSession:
    """A page on the live match: every new snapshot of the pump, frames when new."""

    def __init__(self, source: LiveSource) -> None:
        self.source = source
        self.sent = -1
        source.clients += 1

    def control(self, command: dict[str, Any]) -> None:
        pass  # a live match has no controls

    def next(self, now: float) -> tuple[str | None, int | None]:
        version, text, frame_id = self.source.latest
        if version == self.sent or not text:
            return None, None
        self.sent = version
        return text, frame_id

    def png(self, frame_id: int) -> bytes | None:
        return self.source.png(frame_id)

    def close(self) -> None:
        self.source.clients -= 1


class RecordedSource:
    """A recording read whole into a Timeline; each page plays it on its own clock."""

    def __init__(self, path: Path, timeline: Timeline, undecodable: int) -> None:
        self.path, self.timeline, self.undecodable = path, timeline, undecodable
        span = timeline.span()
        assert span is not None
        self.start, self.end = span
        self._pngs: OrderedDict[int, bytes] = OrderedDict()

    @classmethod
    def load(cls, path: str | Path) -> RecordedSource:
        """Read what the view draws of a recording (ViewError when it cannot be read or
        holds none of it)."""
        from aifpong.recording.files import ReadStats, RecordingError, read_messages

        timeline = Timeline()
        stats = ReadStats()
        try:
            for key, _, msg in read_messages(path, list(SCHEMAS), stats):
                timeline.add(key, msg)
        except RecordingError as exc:
            raise ViewError(str(exc)) from None
        if timeline.span() is None:
            raise ViewError(
                f"{path} holds nothing the view draws (no physics/state, camera/frame or "
                "beliefs): not a recording of aifpong's bus?"
            )
        return cls(Path(path), timeline, stats.undecodable)

    def snapshot_at(self, player: Player) -> str:
        t = player.t
        snap = snapshot(
            self.timeline,
            t,
            mode="recording",
            game=self.timeline.game(t),
            services=self.timeline.recorded_services(t),
            dropped={"undecodable in the file": self.undecodable},
            playback={**player.state(), "file": self.path.name},
        )
        return json.dumps(snap)

    def png(self, frame_id: int) -> bytes | None:
        cached = self._pngs.get(frame_id)
        if cached is None:
            image = self.timeline.frame_image(frame_id)
            if image is None:
                return None
            cached = self._pngs[frame_id] = frame_png(image)
            while len(self._pngs) > PNG_CACHE:
                self._pngs.popitem(last=False)
        self._pngs.move_to_end(frame_id)
        return cached

    async def run(self) -> None:
        return None

    def open(self) -> Session:
        return RecordedSession(self)

    async def current(self) -> str:
        return self.snapshot_at(Player(self.start, self.end, t=self.start))


class RecordedSession:
    """A page playing a recording: its Player, a snapshot whenever the position moved or
    a control came."""

    def __init__(self, source: RecordedSource) -> None:
        self.source = source
        self.player = Player(source.start, source.end, t=source.start)
        self.last_wall: float | None = None
        self.dirty = True  # a control came (or the page just opened): send at once
        self.moved = False  # the position moved since the last snapshot
        self.sent_at = 0.0

    def control(self, command: dict[str, Any]) -> None:
        self.player.control(command)
        self.dirty = True

    def next(self, now: float) -> tuple[str | None, int | None]:
        moved = self.last_wall is not None and self.player.advance(now - self.last_wall)
        self.last_wall = now
        self.moved = self.moved or moved
        # A control answers at once; playing, a snapshot every PUSH_PERIOD_S is enough.
        if not (self.dirty or (self.moved and now - self.sent_at >= 0.95 * PUSH_PERIOD_S)):
            return None, None
        self.dirty = self.moved = False
        self.sent_at = now
        frame = self.source.timeline.frame.at(self.player.t)
        return self.source.snapshot_at(self.player), (frame["id"] if frame else None)

    def png(self, frame_id: int) -> bytes | None:
        return self.source.png(frame_id)

    def close(self) -> None:
        pass


# --- the server ----------------------------------------------------------------------------


class ViewServer:
    """The page, its static files and its websocket on HOST:port, in a thread with its
    own event loop (start() returns once it listens; close() ends it)."""

    def __init__(self, source: Source, port: int, on_close: Any = None) -> None:
        self.source, self.port, self.on_close = source, port, on_close
        self.url = ""
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="view", daemon=True)
        self._runner: Any = None
        self._background: asyncio.Task | None = None
        self._pages: set[Any] = set()

    def start(self) -> str:
        """Listen and serve; the page's address. ViewError when the port is taken."""
        self._thread.start()
        try:
            self.url = asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(10)
        except (OSError, OverflowError) as exc:  # taken, not allowed, or no such port
            self._end_loop()
            code = getattr(exc, "errno", None)
            if code == errno.EADDRINUSE:
                reason = "the port is in use (another view? choose another port)"
            else:
                reason = os.strerror(code) if code else str(exc)
            raise ViewError(f"cannot serve on {HOST}:{self.port}: {reason}") from None
        return self.url

    async def _start(self) -> str:
        from aiohttp import web

        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/snapshot.json", self._snapshot)
        app.router.add_static("/static/", STATIC_DIR)
        runner = web.AppRunner(app, access_log=None, handle_signals=False)
        await runner.setup()
        try:
            await web.TCPSite(runner, HOST, self.port, reuse_address=False).start()
        except (OSError, OverflowError):
            await runner.cleanup()
            raise
        self._runner = runner
        self._background = asyncio.get_running_loop().create_task(self.source.run())
        host, port = runner.addresses[0][:2]
        return f"http://{host}:{port}/"

    async def _index(self, request: Any) -> Any:
        from aiohttp import web

        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})

    async def _snapshot(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(text=await self.source.current(), content_type="application/json")

    async def _websocket(self, request: Any) -> Any:
        from aiohttp import WSMsgType, web

        if not _same_origin(request):
            return web.Response(status=403, text="the view answers its own page only")
        ws = web.WebSocketResponse(heartbeat=10.0)
        await ws.prepare(request)
        page = self.source.open()
        self._pages.add(ws)
        sender = asyncio.get_running_loop().create_task(self._send(ws, page))
        try:
            async for message in ws:
                if message.type == WSMsgType.TEXT:
                    with contextlib.suppress(ValueError, TypeError, AttributeError):
                        command = json.loads(message.data)
                        if isinstance(command, dict):
                            page.control(command)
        finally:
            sender.cancel()
            page.close()
            self._pages.discard(ws)
        return ws

    async def _send(self, ws: Any, page: Session) -> None:
        """Push the page's snapshots, each new frame's PNG just before the first snapshot
        that shows it, until the socket closes."""
        frame_sent: int | None = None
        with contextlib.suppress(ConnectionError, asyncio.CancelledError):
            while not ws.closed:
                text, frame_id = page.next(time.monotonic())
                if text is not None:
                    if frame_id is not None and frame_id != frame_sent:
                        png = page.png(frame_id)
                        if png is not None:
                            await ws.send_bytes(struct.pack("<I", frame_id) + png)
                            frame_sent = frame_id
                    await ws.send_str(text)
                await asyncio.sleep(PUSH_PERIOD_S / 2)

    def close(self) -> None:
        """Stop serving, close the open pages and end the thread (again: nothing)."""
        if self._thread.is_alive():
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(self._stop(), self._loop).result(5)
            self._end_loop()
        if self.on_close is not None:
            self.on_close()
            self.on_close = None

    async def _stop(self) -> None:
        if self._background is not None:
            self._background.cancel()
        for ws in list(self._pages):
            with contextlib.suppress(Exception):
                await ws.close()
        if self._runner is not None:
            await self._runner.cleanup()

    def _end_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)


def _same_origin(request: Any) -> bool:
    """Whether a websocket request comes from the view's own page (or from no page at
    all, as a script's): another site open in the browser must not read the match."""
    origin = request.headers.get("Origin")
    return origin is None or origin == f"http://{request.host}"


# --- entry points --------------------------------------------------------------------------


def serve_live(cfg: Config, session: Any, port: int) -> ViewServer:
    """For `up --view`: the view of the match on an open zenoh session (up's own router),
    served and started; UsageError when the extra is missing or the port taken."""
    check_up_view()
    bus = Bus(session, cfg.bus.prefix, "view")
    server = ViewServer(LiveSource(bus, cfg.bus.stats_period_s), port, on_close=bus.close)
    try:
        server.start()
    except ViewError as exc:
        bus.close()
        raise UsageError(f"--view: {exc}") from None
    return server


def check_up_view() -> None:
    """For `up --view`: refuse at once (UsageError) when the extra is missing, before
    anything starts."""
    try:
        require_server("up --view")
    except MissingExtra as exc:
        raise UsageError(str(exc)) from None


def add_port_option(parser: argparse.ArgumentParser, flag: str = "--port") -> None:
    parser.add_argument(
        flag,
        type=port_number,
        default=DEFAULT_PORT,
        metavar="PORT",
        help=f"serve the page on {HOST}:PORT (default {DEFAULT_PORT}; 0: any free port)",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `aifpong view`."""
    parser.add_argument(
        "recording",
        nargs="?",
        metavar="RUN.mcap",
        help="a recording to play (play, pause, seek); without it, the match on the bus",
    )
    connect_option(parser)
    add_port_option(parser)
    parser.epilog = (
        "The page shows the camera frame with level 2's q(B), the fixated block and the "
        "gaze; the table from above with the true ball, level 3's belief (2-sigma ellipse), "
        "the paddles and y*; the score, hit rate and each service's rates; and plots of "
        "levels 3 and 4's free energy and target error. Ctrl-C stops it."
    )


def run(args: argparse.Namespace) -> int:
    """`aifpong view`: serve until SIGINT/SIGTERM; exit 2 with one line on a bad start."""
    try:
        return _serve(args, args.cfg)
    except MissingExtra as exc:
        print(exc, file=sys.stderr)
        return 2
    except ViewError as exc:
        print(f"aifpong view: {exc}", file=sys.stderr)
        return 2


def _serve(args: argparse.Namespace, cfg: Config) -> int:
    require_server("aifpong view")
    if args.recording:
        source: Any = RecordedSource.load(args.recording)
        server = ViewServer(source, args.port)
        where = f"{source.path} ({source.end - source.start:.1f} s of sim time)"
    else:
        from shared.bus import open_session

        session = open_session(cfg.bus, connect=args.connect)
        bus = Bus(session, cfg.bus.prefix, "view")

        def close_bus() -> None:
            bus.close()
            session.close()

        server = ViewServer(LiveSource(bus, cfg.bus.stats_period_s), args.port, close_bus)
        where = f"the bus (prefix {cfg.bus.prefix})"
    try:
        url = server.start()
        print(f"aifpong view: {url} shows {where}; Ctrl-C stops", flush=True)
        stop = wait_for_signal()  # only once serving: a refused start leaves none behind
        while not stop.wait(0.5):
            pass
    finally:
        server.close()
    return 0
