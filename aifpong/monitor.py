"""The live monitor: one table of every service on the bus, shared by `monitor` and `up`.

What it shows comes only from the bus: each service's ``<prefix>/<service>/stats`` message
(loop rate, per-topic rates, drops, bad messages, latency percentiles, extra figures),
liveliness tokens (``<prefix>/alive/<service>``) and the physics events, which give the
score and hit rate when the physics stats do not carry them. :class:`MonitorState` is the
pure part (messages in, a JSON-ready snapshot out); :class:`Watcher` feeds it from a Bus.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.table import Table
from rich.text import Text

from aifpong.options import wait_for_signal
from shared.bus import Bus, open_session
from shared.config import Config
from shared.messages import PhysicsEvent, Stats
from shared.service import Subscription

STALE_PERIODS = 3.0  # stats older than this many periods mark a service as silent


# --- the game figures ------------------------------------------------------------------


@dataclass
class GameTally:
    """Score and hit rate counted from physics events (a fallback for the stats' figures).

    A player hit is a `hit` event by the player; a miss is a point the opponent won (the
    ball passed the player's goal line).
    """

    score: dict[str, int] | None = None
    hits: int = 0
    misses: int = 0

    def add(self, event: PhysicsEvent) -> None:
        self.score = {"player": event.score_player, "opponent": event.score_opponent}
        if event.kind == "hit" and event.side == "player":
            self.hits += 1
        elif event.kind == "point" and event.side == "opponent":
            self.misses += 1

    def figures(self) -> dict[str, Any]:
        tries = self.hits + self.misses
        return {
            "score": self.score,
            "hit_rate": self.hits / tries if tries else None,
            "hits": self.hits,
            "misses": self.misses,
        }


def game_from_stats(extra: dict[str, Any]) -> dict[str, Any] | None:
    """Score, hit rate, hits and misses from the physics stats' extra (None if absent)."""
    score = extra.get("score")
    if isinstance(score, dict) and {"player", "opponent"} <= set(score):
        score = {"player": score["player"], "opponent": score["opponent"]}
    elif isinstance(score, list | tuple) and len(score) == 2:
        score = {"player": score[0], "opponent": score[1]}
    elif "score_player" in extra and "score_opponent" in extra:
        score = {"player": extra["score_player"], "opponent": extra["score_opponent"]}
    else:
        return None
    return {
        "score": score,
        "hit_rate": extra.get("hit_rate"),
        "hits": extra.get("hits"),
        "misses": extra.get("misses"),
    }


def sum_games(games: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures of one match played by several world processes in turn: scores, hits
    and misses added, the hit rate hits / (hits + misses) over them all."""
    if len(games) == 1:
        return games[0]
    score = {side: sum(g["score"][side] for g in games) for side in ("player", "opponent")}
    hits = sum(g["hits"] or 0 for g in games)
    misses = sum(g["misses"] or 0 for g in games)
    tries = hits + misses
    return {
        "score": score,
        "hit_rate": hits / tries if tries else None,
        "hits": hits,
        "misses": misses,
        "incarnations": len(games),
    }


# --- the state -------------------------------------------------------------------------


@dataclass
class ServiceView:
    stats: Stats | None = None
    received: float = 0.0  # monotonic time of the newest stats
    alive: bool = False
    retired: set = field(default_factory=set)  # pids of the service's earlier processes


@dataclass
class MonitorState:
    """Everything the monitor knows, updated from messages; snapshot() is JSON-ready."""

    stats_period_s: float = 1.0
    expected: tuple[str, ...] = ()
    services: dict[str, ServiceView] = field(default_factory=dict)
    tally: GameTally = field(default_factory=GameTally)
    bad_stats: int = 0
    # The game figures of earlier physics processes: a restarted world's scoreboard starts
    # over, and the match's figures are the sum over its incarnations.
    past_games: list[dict[str, Any]] = field(default_factory=list)
    replayed_stats: int = 0  # stats older than those held (a replay): not taken

    def __post_init__(self) -> None:
        for name in self.expected:
            self.services.setdefault(name, ServiceView())

    def add_stats(self, msg: Stats, now: float | None = None) -> None:
        """Take a service's stats, unless they are older than those held: from a process
        that has since been replaced, or from the same process with less uptime (a replay
        of old traffic). Those are counted in ``replayed_stats``."""
        view = self.services.setdefault(msg.service, ServiceView())
        old, pid = view.stats, msg.extra.get("pid")
        if pid is not None and pid in view.retired:
            self.replayed_stats += 1
            return
        if old is not None and old.extra.get("pid") == pid and msg.uptime_s < old.uptime_s:
            self.replayed_stats += 1
            return
        if old is not None and old.extra.get("pid") != pid:
            view.retired.add(old.extra.get("pid"))
            figures = game_from_stats(old.extra) if msg.service == "physics" else None
            if figures is not None:
                self.past_games.append(figures)
        view.stats, view.received = msg, time.monotonic() if now is None else now

    def set_alive(self, names: list[str]) -> None:
        for name in names:
            self.services.setdefault(name, ServiceView())
        for name, view in self.services.items():
            view.alive = name in names

    def game(self) -> dict[str, Any]:
        physics = self.services.get("physics")
        if physics is not None and physics.stats is not None:
            figures = game_from_stats(physics.stats.extra)
            if figures is not None:
                return sum_games([*self.past_games, figures])
        return self.tally.figures()

    def snapshot(self, now: float | None = None) -> dict[str, Any]:
        now = time.monotonic() if now is None else now
        return {
            "services": {
                name: self._service(view, now) for name, view in sorted(self.services.items())
            },
            "game": self.game(),
            "bad_stats": self.bad_stats,
        }

    def _service(self, view: ServiceView, now: float) -> dict[str, Any]:
        out: dict[str, Any] = {"alive": view.alive, "rate_hz": None, "stats_age_s": None}
        if view.stats is None:
            return {**out, "uptime_s": None, "topics": {}, "extra": {}}
        age = now - view.received
        return {
            **out,
            "rate_hz": view.stats.rate_hz,
            "stats_age_s": age,
            "silent": age > STALE_PERIODS * self.stats_period_s,
            "uptime_s": view.stats.uptime_s,
            "t": view.stats.t,
            "topics": view.stats.topics,
            "extra": view.stats.extra,
        }


class Watcher:
    """Feeds a MonitorState from a Bus: stats of every service, physics events, tokens."""

    def __init__(self, bus: Bus, stats_period_s: float, expected: tuple[str, ...] = ()) -> None:
        self.bus = bus
        self.state = MonitorState(stats_period_s=stats_period_s, expected=expected)
        self._stats = bus.subscribe("*/stats", Subscription(Stats, latest=False, queue_size=256))
        self._events = bus.subscribe(
            "physics/event", Subscription(PhysicsEvent, latest=False, queue_size=4096)
        )

    def poll(self, liveliness: bool = True) -> MonitorState:
        for msg, _ in self.bus.receive(self._stats):
            self.state.add_stats(msg)
        for msg, _ in self.bus.receive(self._events):
            self.state.tally.add(msg)
        self.state.bad_stats = self.bus.stats["*/stats"].bad
        if liveliness:
            self.state.set_alive(self.bus.alive())
        return self.state


# --- rendering -------------------------------------------------------------------------


def _num(value: Any, fmt: str = ".1f") -> str:
    return "-" if value is None else format(value, fmt)


def _topic_rows(topics: dict[str, Any]) -> list[list[str]]:
    rows = []
    for name, t in sorted(topics.items(), key=lambda kv: (kv[1].get("dir", ""), kv[0])):
        rows.append(
            [
                name,
                t.get("dir", ""),
                _num(t.get("rate_hz")),
                str(t.get("count", "")),
                str(t.get("drops", "")),
                str(t.get("bad", "")),
                str(t.get("untimely", "")),
                _num(t.get("latency_ms_p50"), ".2f"),
                _num(t.get("latency_ms_p99"), ".2f"),
            ]
        )
    return rows or [[""] * 9]


def _alive_cell(view: dict[str, Any]) -> Text:
    if not view["alive"]:
        return Text("dead", style="bold red")
    if view.get("silent"):
        return Text("silent", style="yellow")
    return Text("alive", style="green")


def render(
    snapshot: dict[str, Any], notes: dict[str, str] | None = None, footer: str = ""
) -> Group:
    """The table of a snapshot; ``notes`` adds a per-service process column (for `up`)."""
    table = Table(expand=False, header_style="bold")
    columns = ["service", "state", "loop Hz", "loop ms p50/p99"]
    columns += ["topic", "dir", "Hz", "count", "drops", "bad", "late", "p50 ms", "p99 ms"]
    if notes is not None:
        columns.append("process")
    for name in columns:
        left = name in ("service", "topic", "process")
        table.add_column(name, justify="left" if left else "right", no_wrap=left)
    for name, view in snapshot["services"].items():
        extra = view.get("extra", {})
        loop = "/".join(_num(extra.get(f"loop_latency_ms_{q}")) for q in ("p50", "p99"))
        for i, row in enumerate(_topic_rows(view.get("topics", {}))):
            head = (
                [name, _alive_cell(view), _num(view["rate_hz"]), loop]
                if i == 0
                else ["", "", "", ""]
            )
            tail = [(notes or {}).get(name, "") if i == 0 else ""] if notes is not None else []
            table.add_row(*head, *row, *tail, end_section=False)
        table.add_section()
    lines = [Text(_game_line(snapshot))] + ([Text(footer, style="dim")] if footer else [])
    return Group(table, *lines)


def _game_line(snapshot: dict[str, Any]) -> str:
    game = snapshot["game"]
    score = game.get("score")
    line = (
        "score: -"
        if not score
        else f"score: player {score['player']} - {score['opponent']} opponent"
    )
    rate = game.get("hit_rate")
    line += f"   hit rate: {'-' if rate is None else f'{rate:.2f}'}"
    if game.get("hits") is not None:
        line += f" ({game['hits']} hits, {game.get('misses')} misses)"
    if snapshot.get("bad_stats"):
        line += f"   bad stats messages: {snapshot['bad_stats']}"
    return line


def console_width() -> int | None:
    """The terminal's width, or a wide page when stdout is a file (rich says 80)."""
    return None if sys.stdout.isatty() else 160


# --- the command -----------------------------------------------------------------------


def run(args: argparse.Namespace, cfg: Config) -> int:
    """`aifpong monitor`: a live table until ^C or --duration; --once: one snapshot."""
    stop = wait_for_signal()
    session = open_session(cfg.bus, connect=args.connect)
    bus = Bus(session, cfg.bus.prefix, "monitor")
    try:
        watcher = Watcher(bus, cfg.bus.stats_period_s)
        if args.once:
            # A couple of stats periods: every live service has reported at least once.
            stop.wait(2.5 * cfg.bus.stats_period_s)
            _print_once(watcher.poll().snapshot(), args.json)
            return 0
        _live(watcher, stop, 1.0 / cfg.up.monitor_rate_hz, args.duration, args.json)
    finally:
        bus.close()
        session.close()
    return 0


def _print_once(snapshot: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(snapshot), flush=True)
    else:
        Console(width=console_width()).print(render(snapshot))


def _live(watcher: Watcher, stop, period_s: float, duration_s: float | None, as_json: bool) -> None:
    end = None if duration_s is None else time.monotonic() + duration_s
    if as_json:  # a JSON line per refresh, for scripts
        while not stop.wait(period_s) and (end is None or time.monotonic() < end):
            print(json.dumps(watcher.poll().snapshot()), flush=True)
        return
    with Live(
        render(watcher.poll().snapshot()),
        console=Console(file=sys.stdout, width=console_width()),
        auto_refresh=False,
    ) as live:
        while not stop.wait(period_s) and (end is None or time.monotonic() < end):
            live.update(render(watcher.poll().snapshot()), refresh=True)
