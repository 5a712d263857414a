"""The one owner of the Zenoh bus: sessions, key expressions, publish/subscribe, stats.

Zenoh callbacks only append the raw sample to a per-topic inbox (a deque: O(1), never
blocks); decoding, validation and the core's work happen in the service loop thread. Bad
payloads are dropped and counted, and logged at most once per topic every few seconds.
"""

from __future__ import annotations

import collections
import contextlib
import json
import logging
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from shared.config import BusConfig, ConfigError, repo_path
from shared.credentials import password_for, read_credentials
from shared.messages import Info, Message, MessageError, Stats, decode, encode
from shared.service import Core, Stamper, Subscription

log = logging.getLogger("aifpong.bus")

# What Zenoh raises when a session cannot open (no router at the endpoints, bad config).
BusError = zenoh.ZError

COMMAND_TOPICS = ("physics/cmd/paddle", "camera/cmd/eye")
# The world's true state: for the world's own renderer (camera), the baselines (oracles by
# design) and the observers (monitor, recordings, the view). The agent's levels sense the
# world only through their senses (physics/sense, physics/score, camera/fovea): the secure
# router denies the agent identities these (configs/zenoh/router-secure.json5), and the
# lockstep runner refuses an agent core that subscribes to one (aifpong/lockstep.py).
TRUE_STATE_TOPICS = ("physics/state", "physics/event")
AGENT_SERVICES = ("sensory", "proprio", "intero")
BAD_LOG_PERIOD_S = 5.0
LATENCY_WINDOW = 2000
# A rate loop this far behind (s) catches up by running its missed ticks back to back: on
# a busy machine a 250 Hz loop is often pre-empted for a few ms, and skipping every tick
# more than one period late would cost it a share of its rate. Beyond it, it has stalled.
CATCH_UP_S = 0.02
# Samples a latest-value inbox holds between reads: the reader keeps the newest valid one
# and decodes the rest only to count them, so a flood costs at most this many decodes a read.
LATEST_KEEP = 4
# A node drops a valid message stamped more than STALE_S (s) before its own sim time, or more
# than FUTURE_S after it: a replay of old traffic or a forged stamp would otherwise move the
# clock every level schedules by (a stamp far ahead would stop a core's ticks for good). In
# play inputs lag the clock by the bus latency, tens of ms; a restarted world resumes at its
# peers' time (services/physics/node.py), so real inputs stay within the window.
STALE_S = 2.0
FUTURE_S = 1.0
# A node whose every input has been stale or future for this long (wall s) while inputs
# keep coming trusts them over its own clock and restarts it at the newest one. Its clock
# is then the odd one out (started by a stamp nobody else keeps, or left behind by a world
# that restarted from 0): in play a timely input arrives every period of the slowest
# input, far below this, and a forged stamp among live traffic never gets the whole span.
RESYNC_S = STALE_S


def true_state_read(name: str, topics: Iterable[str]) -> list[str]:
    """The true-state topics among ``topics`` when ``name`` is one of the agent's levels;
    empty for the world's services, the baselines and the observers."""
    if name not in AGENT_SERVICES:
        return []
    return [topic for topic in topics if topic in TRUE_STATE_TOPICS]


def zenoh_config(
    cfg: BusConfig,
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A zenoh.Config from our bus section: mode, endpoints, scouting, timestamps, and the
    security keys (user/password, TLS files; a router's bus.router_config file underneath)."""
    conf: dict[str, Any] = {
        "mode": mode or cfg.mode,
        "scouting": {"multicast": {"enabled": cfg.multicast_scouting}},
        # Publisher-side timestamps let every subscriber measure one-way latency.
        "timestamping": {"enabled": {"router": True, "peer": True, "client": True}},
    }
    if (mode or cfg.mode) == "router":
        conf["listen"] = {"endpoints": list(listen if listen is not None else cfg.router_listen)}
    else:
        conf["connect"] = {"endpoints": list(connect if connect is not None else cfg.connect)}
        if listen:
            conf["listen"] = {"endpoints": list(listen)}
    router = (mode or cfg.mode) == "router"
    transport = _transport(cfg, router, conf.get("listen", {}).get("endpoints", []))
    if transport:
        conf["transport"] = transport
    for key, value in (extra or {}).items():
        conf[key] = value
    if router and cfg.router_config:
        return _laid_over_file(repo_path(cfg.router_config), conf)
    return zenoh.Config.from_json5(json.dumps(conf))


# Our TLS keys and zenoh's names for them (transport/link/tls), for routers and clients.
_ROUTER_TLS = {"tls_certificate": "listen_certificate", "tls_private_key": "listen_private_key"}
_CLIENT_TLS = {"tls_root_ca": "root_ca_certificate"}


def _transport(cfg: BusConfig, router: bool, listen: list[str]) -> dict[str, Any]:
    """zenoh's transport section for our security keys: a router checks clients against
    the credentials file, a client signs in as bus.user; TLS files for tls/ links."""
    transport: dict[str, Any] = {}
    if router and cfg.credentials_file:
        path = repo_path(cfg.credentials_file)
        read_credentials(path)  # a missing or malformed file is refused here, naming the key
        transport["auth"] = {"usrpwd": {"dictionary_file": str(path)}}
    elif not router and cfg.user:
        password = password_for(cfg.user, cfg.credentials_file)
        transport["auth"] = {"usrpwd": {"user": cfg.user, "password": password}}
    tls = _tls_files(cfg, _ROUTER_TLS if router else _CLIENT_TLS)
    if router and any(ep.startswith("tls/") for ep in listen) and len(tls) < len(_ROUTER_TLS):
        raise ConfigError(
            "a tls/ listen endpoint needs config keys 'bus.tls_certificate' and "
            "'bus.tls_private_key'"
        )
    if tls:
        transport["link"] = {"tls": tls}
    return transport


def _tls_files(cfg: BusConfig, names: dict[str, str]) -> dict[str, str]:
    """zenoh TLS key -> absolute path, for the given keys that are set (and exist)."""
    files = {}
    for ours, theirs in names.items():
        if getattr(cfg, ours):
            path = repo_path(getattr(cfg, ours))
            if not path.is_file():
                raise ConfigError(f"config key 'bus.{ours}': {path} not found")
            files[theirs] = str(path)
    return files


def _laid_over_file(path: Path, conf: dict[str, Any]) -> zenoh.Config:
    """The zenoh json5 file at ``path`` with our settings laid over it leaf by leaf: its
    other sections (access control) stay, our endpoints, credentials and TLS files win."""
    if not path.is_file():
        raise ConfigError(f"config key 'bus.router_config': {path} not found")
    try:
        base = zenoh.Config.from_file(str(path))
        for key, value in _leaves(conf):
            base.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ConfigError(f"config key 'bus.router_config': {path}: {exc}") from None
    return base


def _leaves(tree: dict[str, Any], where: str = "") -> Iterator[tuple[str, Any]]:
    """(slash-separated path, value) of every non-table value in a nested dict; a table
    keyed by zenoh modes (router/peer/client) is one value, as zenoh only sets it whole."""
    for key, value in tree.items():
        if isinstance(value, dict) and value and not set(value) <= {"router", "peer", "client"}:
            yield from _leaves(value, f"{where}{key}/")
        else:
            yield f"{where}{key}", value


def open_router(cfg: BusConfig, listen: list[str] | None = None) -> zenoh.Session:
    """A Zenoh router inside this process (mode: router), listening on ``listen``."""
    return zenoh.open(zenoh_config(cfg, mode="router", listen=listen))


def open_session(
    cfg: BusConfig, connect: list[str] | None = None, mode: str | None = None
) -> zenoh.Session:
    """A client (or peer) session; open it after any fork, close it explicitly."""
    return zenoh.open(zenoh_config(cfg, mode=mode, connect=connect))


@contextlib.contextmanager
def connected_bus(
    cfg: BusConfig, service: str, connect: list[str] | None = None, prefix: str | None = None
) -> Iterator[Bus]:
    """A Bus on a fresh client session, both closed on exit (the common open/close pair)."""
    session = open_session(cfg, connect=connect)
    bus = Bus(session, cfg.prefix if prefix is None else prefix, service)
    try:
        yield bus
    finally:
        bus.close()
        session.close()


# --- per-topic statistics --------------------------------------------------------------


@dataclass
class TopicStats:
    """Counters of one topic: messages, bad payloads, drops, rate, latency (ms)."""

    count: int = 0
    bad: int = 0
    drops: int = 0
    untimely: int = 0  # valid messages whose sim time t is far from the receiver's (dropped)
    window_count: int = 0
    window_start: float = field(default_factory=time.monotonic)
    rate_hz: float = 0.0
    latencies_ms: collections.deque = field(
        default_factory=lambda: collections.deque(maxlen=LATENCY_WINDOW)
    )
    last_bad_log: float = -1e9

    def roll(self, now: float) -> None:
        """Close the rate window: rate = messages in window / window length."""
        span = now - self.window_start
        if span > 0:
            self.rate_hz = self.window_count / span
        self.window_count, self.window_start = 0, now

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else None
        return {
            "count": self.count,
            "rate_hz": round(self.rate_hz, 3),
            "drops": self.drops,
            "bad": self.bad,
            "untimely": self.untimely,
            "latency_ms_p50": None if lat is None else round(float(np.percentile(lat, 50)), 4),
            "latency_ms_p99": None if lat is None else round(float(np.percentile(lat, 99)), 4),
        }


def percentiles_ms(values: collections.deque) -> dict[str, float | None]:
    """p50 and p99 of a window of latencies in ms (None when empty)."""
    if not values:
        return {"p50": None, "p99": None}
    arr = np.asarray(values)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99))}


# --- inboxes -------------------------------------------------------------------------


class Inbox:
    """Raw samples of one subscription, filled by the Zenoh callback thread.

    latest=True keeps the newest LATEST_KEEP samples, of which the reader takes the newest
    valid one (only the newest matters, but a garbage sample must not displace a good one
    that came just before it); overwritten and superseded samples count as drops.
    latest=False keeps up to queue_size in order. ``arrivals`` counts every sample Zenoh
    delivered here, read or not.
    """

    def __init__(
        self,
        topic: str,
        sub: Subscription,
        stats: TopicStats,
        wake: threading.Event | None = None,
    ) -> None:
        self.topic, self.sub, self.stats = topic, sub, stats
        self._wake = wake if sub.wake else None
        self._items: collections.deque = collections.deque(
            maxlen=LATEST_KEEP if sub.latest else sub.queue_size
        )
        self.arrivals = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh callback: store (payload, receive wall time, publisher timestamp)."""
        stats = self.stats
        if len(self._items) == self._items.maxlen:
            stats.drops += 1
        self.arrivals += 1
        # Counted on arrival, so the rate shows what came in (a flood too), read or not.
        stats.count += 1
        stats.window_count += 1
        self._items.append((sample.payload.to_bytes(), time.time(), sample.timestamp))
        if self._wake is not None:
            self._wake.set()

    def drain(self) -> list[tuple[bytes, float, Any]]:
        out = []
        while True:
            try:
                out.append(self._items.popleft())
            except IndexError:
                return out


class Tap(Inbox):
    """An inbox for tools on any key expression (wildcards too): echo, hz, monitors.

    It keeps each sample's key relative to the prefix with the raw payload and decodes
    nothing, so the tool sees every schema, and garbage too, and decides what to do with it.
    Items are (key, payload, receive wall time, publisher timestamp).
    """

    def __init__(self, topic: str, prefix: str, stats: TopicStats, queue_size: int) -> None:
        super().__init__(topic, Subscription(Message, latest=False, queue_size=queue_size), stats)
        self._strip = len(prefix) + 1

    def on_sample(self, sample: zenoh.Sample) -> None:
        if len(self._items) == self._items.maxlen:
            self.stats.drops += 1
        key = str(sample.key_expr)[self._strip :]
        self._items.append((key, sample.payload.to_bytes(), time.time(), sample.timestamp))


# --- the bus --------------------------------------------------------------------------


class Bus:
    """A service's view of the bus: prefixed keys, typed publish/subscribe, stats."""

    def __init__(self, session: zenoh.Session, prefix: str, service: str) -> None:
        self.session, self.prefix, self.service = session, prefix, service
        self.stamper = Stamper(service)
        self.stats: dict[str, TopicStats] = collections.defaultdict(TopicStats)
        self.out_stats: dict[str, TopicStats] = collections.defaultdict(TopicStats)
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._inboxes: list[Inbox] = []
        self._declared: list[Any] = []

    def key(self, topic: str) -> str:
        return f"{self.prefix}/{topic}"

    def publish(self, topic: str, msg: Message) -> bytes:
        """Stamp, encode and put a message on <prefix>/<topic>; returns the payload (empty
        when the message fails its schema: then nothing is sent)."""
        pub = self._publishers.get(topic)
        if pub is None:
            express = topic in COMMAND_TOPICS
            pub = self.session.declare_publisher(
                self.key(topic),
                congestion_control=zenoh.CongestionControl.DROP,
                express=express,
                priority=zenoh.Priority.INTERACTIVE_HIGH if express else zenoh.Priority.DATA,
            )
            self._publishers[topic] = pub
        stats = self.out_stats[topic]
        try:
            payload = encode(self.stamper.stamp(topic, msg))
        except MessageError as exc:
            # A core's output outside its schema (a belief diverged): dropped and counted as
            # the topic's bad outputs, so one bad value never takes the service down.
            stats.bad += 1
            now = time.monotonic()
            if now - stats.last_bad_log > BAD_LOG_PERIOD_S:
                stats.last_bad_log = now
                log.error("%s: did not publish an invalid %s: %s", self.service, topic, exc)
            return b""
        pub.put(payload)
        stats.count += 1
        stats.window_count += 1
        return payload

    def put_raw(self, topic: str, payload: bytes) -> None:
        """Put raw bytes (tools: replay, fuzzing)."""
        self.session.put(self.key(topic), payload)

    def subscribe(
        self, topic: str, sub: Subscription, wake: threading.Event | None = None
    ) -> Inbox:
        """Declare a subscriber on <prefix>/<topic>; ``wake`` is set on each arrival
        when the subscription asks for it."""
        inbox = Inbox(topic, sub, self.stats[topic], wake)
        self._declared.append(self.session.declare_subscriber(self.key(topic), inbox.on_sample))
        self._inboxes.append(inbox)
        return inbox

    def tap(self, topic: str, queue_size: int = 65536) -> Tap:
        """Raw keyed samples of <prefix>/<topic> (wildcards allowed), for tools."""
        tap = Tap(topic, self.prefix, self.stats[topic], queue_size)
        self._declared.append(self.session.declare_subscriber(self.key(topic), tap.on_sample))
        return tap

    def receive(self, inbox: Inbox) -> list[tuple[Message, float]]:
        """Decode what arrived on an inbox: (message, receive wall time), bad ones counted.

        A latest-value inbox yields at most one message, its newest valid sample: samples
        are decoded from the newest back; the held samples older than the one taken are
        decoded too, so that garbage among them counts as bad and only valid ones as
        superseded drops (a slow reader of a busy topic would otherwise hardly ever see,
        and so never count, the garbage on it).
        """
        items = inbox.drain()
        stats = inbox.stats
        if inbox.sub.latest:
            for i in range(len(items) - 1, -1, -1):
                got = self._decode(inbox, *items[i])
                if got is not None:
                    older = items[:i]
                    stats.drops += sum(self._decode(inbox, *item) is not None for item in older)
                    return [got]
            return []
        return [got for item in items if (got := self._decode(inbox, *item)) is not None]

    def _decode(
        self, inbox: Inbox, payload: bytes, recv_wall: float, stamp: Any
    ) -> tuple[Message, float] | None:
        """One sample as (message, receive wall time), or None (counted and logged) when
        it is not a valid message of the inbox's schema."""
        stats = inbox.stats
        try:
            msg = decode(payload, inbox.sub.schema)
        except MessageError as exc:
            stats.bad += 1
            now = time.monotonic()
            if now - stats.last_bad_log > BAD_LOG_PERIOD_S:
                stats.last_bad_log = now
                log.warning("%s: dropped bad message on %s: %s", self.service, inbox.topic, exc)
            return None
        if stamp is not None:
            stats.latencies_ms.append((recv_wall - stamp.get_time().timestamp()) * 1e3)
        return msg, recv_wall

    def declare_token(self, name: str | None = None) -> zenoh.LivelinessToken:
        token = self.session.liveliness().declare_token(self.key(f"alive/{name or self.service}"))
        self._declared.append(token)
        return token

    def declare_queryable(self, topic: str, answer: Callable[[], Message]) -> None:
        """Answer queries on <prefix>/<topic> with a fresh message from ``answer``."""

        def on_query(query: zenoh.Query) -> None:
            try:
                query.reply(query.key_expr, encode(self.stamper.stamp(topic, answer())))
            except Exception as exc:  # a failing answer must not kill the zenoh thread
                log.warning("%s: query on %s failed: %s", self.service, topic, exc)

        self._declared.append(self.session.declare_queryable(self.key(topic), on_query))

    def query(self, topic: str, schema: type[Message], timeout_s: float = 2.0) -> list[Message]:
        """Ask <prefix>/<topic>; return the valid replies."""
        replies = []
        for reply in self.session.get(self.key(topic), timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                replies.append(decode(reply.ok.payload.to_bytes(), schema))
            except MessageError as exc:
                log.warning("bad reply on %s: %s", topic, exc)
        return replies

    def peers_sim_time(self, timeout_s: float = 0.5) -> float | None:
        """The newest sim time the other services' stats report now (their clocks follow
        their newest stamped input), or None when none answers."""
        times = [
            s.t
            for s in self.query("*/stats/now", Stats, timeout_s=timeout_s)
            if s.service != self.service and math.isfinite(s.t)
        ]
        return max(times) if times else None

    def alive(self) -> list[str]:
        """Names of services whose liveliness tokens are present under this prefix."""
        names = []
        for reply in self.session.liveliness().get(self.key("alive/**"), timeout=1.0):
            if reply.ok is not None:
                names.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        # A client sees its own token twice (locally and through the router).
        return sorted(set(names))

    def close(self) -> None:
        for entity in reversed(self._declared):
            # Already gone with the session means nothing is left to release.
            with contextlib.suppress(Exception):
                entity.undeclare()
        self._declared.clear()
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()


# --- the rate loop ---------------------------------------------------------------------


class RateLoop:
    """Paces a loop at a fixed period on the monotonic clock; counts overruns.

    A loop that falls behind by up to max_lag_s (CATCH_UP_S, at least one period) runs its
    missed iterations back to back, so a moment of scheduling delay (another process on
    the core, a slow tick) costs no ticks and the mean rate holds; one further behind has
    stalled: its deadline starts over from now (an overrun), so a long stall never
    snowballs into a burst. With a wake event, an arrival ends the wait early (a reactive
    tick) without moving the periodic deadline.
    """

    def __init__(self, rate_hz: float, max_lag_s: float | None = None) -> None:
        self.period = 1.0 / rate_hz
        self.max_lag = max(self.period, CATCH_UP_S if max_lag_s is None else max_lag_s)
        self.overruns = 0
        self.iterations = 0
        self._next = time.monotonic() + self.period

    def wait(self, wake: threading.Event | None = None) -> None:
        self.iterations += 1
        delay = self._next - time.monotonic()
        if delay > 0:
            if wake is None:
                time.sleep(delay)
            elif wake.wait(delay):
                # A reactive tick: the period now bounds the gap between ticks, so a core
                # woken at its input's rate does not also tick periodically in between.
                wake.clear()
                self._next = time.monotonic() + self.period
                return
        elif delay < -self.max_lag:
            self.overruns += 1
            self._next = time.monotonic()
        self._next += self.period


class SimClock:
    """Sim time now, from the newest stamped input: t_last + (wall now - wall at receipt)."""

    def __init__(self) -> None:
        self._t: float | None = None
        self._wall = 0.0

    @property
    def started(self) -> bool:
        """Whether an input has set the clock yet."""
        return self._t is not None

    def observe(self, t: float, wall: float) -> None:
        if self._t is None or t >= self._t:
            self._t, self._wall = t, wall

    def restart(self, t: float, wall: float) -> None:
        """Set the clock to t at wall time ``wall``, backwards too (a resynchronisation)."""
        self._t, self._wall = t, wall

    def now(self, wall: float | None = None) -> float:
        if self._t is None:
            return 0.0
        return self._t + ((time.time() if wall is None else wall) - self._wall)


# --- running a core as a node ----------------------------------------------------------


class Node:
    """Runs one core on the bus: its subscriptions, its rate loop, its stats and token.

    ``own_clock`` is for the world core, whose tick(t) is driven by wall time elapsed since
    start (so the simulation keeps real time); every other core follows the sim time of its
    newest input, and is not ticked before its first input. A core that ticked before
    would stamp its outputs with a clock that never started (t = 0): a peer whose first
    input was such a stamp would set its own clock by it, and from then on drop the world's
    every message as "future" while the world drops its answers as stale, two clocks seconds
    apart for good. Not ticking until an input arrives makes every stamp on the bus descend
    from the world's clock.
    """

    def __init__(
        self,
        core: Core,
        bus: Bus,
        stats_period_s: float = 1.0,
        own_clock: bool = False,
        start_t: float = 0.0,
        after_step: Callable[[], None] | None = None,
    ) -> None:
        self.core, self.bus = core, bus
        self.after_step = after_step
        self.stats_period_s = stats_period_s
        self.own_clock = own_clock
        self.clock = SimClock()
        self.resyncs = 0  # clock restarts after RESYNC_S of untimely inputs only
        self._untimely_since: float | None = None  # wall time of the first of them
        self.loop = RateLoop(core.rate_hz)
        self.stop_event = threading.Event()
        # An own clock reads start_t now (a restarted world resumes its peers' sim time).
        self.started = time.time() - start_t
        self.wake = threading.Event()
        self._inboxes = [
            bus.subscribe(topic, sub, self.wake) for topic, sub in core.subscriptions.items()
        ]
        self._sent_at: collections.OrderedDict[float, float] = collections.OrderedDict()
        self.loop_latencies_ms: collections.deque = collections.deque(maxlen=LATENCY_WINDOW)
        self._last_stats = time.monotonic()
        bus.declare_token()
        bus.declare_queryable(f"{core.name}/stats/now", self.stats_message)

    def step(self) -> None:
        """One loop iteration: deliver inputs, tick (once the clock runs) and publish the
        outputs, maybe stats."""
        for inbox in self._inboxes:
            for msg, recv_wall in self.bus.receive(inbox):
                if not self._timely(msg.t, recv_wall):
                    inbox.stats.untimely += 1
                    self._note_untimely(msg.t, recv_wall)
                    continue
                self._untimely_since = None
                self._note_loop_latency(msg.t, recv_wall)
                self.clock.observe(msg.t, recv_wall)
                self.core.handle(inbox.topic, msg)
        if self.own_clock or self.clock.started:
            self._tick(time.time() - self.started if self.own_clock else self.clock.now())
        if self.after_step is not None:
            self.after_step()  # the service's own side effects (files), off the core
        now = time.monotonic()
        if now - self._last_stats >= self.stats_period_s:
            self._last_stats = now
            self.bus.publish(f"{self.core.name}/stats", self.stats_message())

    def _tick(self, t: float) -> None:
        """Tick the core at sim time t and publish what it returns."""
        for topic, msg in self.core.tick(t):
            self._remember_sent(msg.t)  # before the put: the loop time includes it
            self.bus.publish(topic, msg)

    def _timely(self, t: float, recv_wall: float) -> bool:
        """Whether a message's sim time lies within [now - STALE_S, now + FUTURE_S] of this
        node's clock at its receipt (any t before the clock has heard anything)."""
        if self.own_clock:
            now = recv_wall - self.started
        elif self.clock.started:
            now = self.clock.now(recv_wall)
        else:
            return True
        return now - STALE_S <= t <= now + FUTURE_S

    def _note_untimely(self, t: float, recv_wall: float) -> None:
        """Count toward a resynchronisation: once every input for RESYNC_S has been
        untimely, the clock restarts at this one (the newest), and the core's next tick
        reads it (its own handling of a jump in time, such as a restarted world's, then
        applies)."""
        if self.own_clock:
            return  # the world is the time source: its clock follows nobody
        if self._untimely_since is None:
            self._untimely_since = recv_wall
        elif recv_wall - self._untimely_since >= RESYNC_S:
            log.warning(
                "%s: every input untimely for %.1f s; clock restarted from %.3f to %.3f",
                self.bus.service,
                recv_wall - self._untimely_since,
                self.clock.now(recv_wall),
                t,
            )
            self.clock.restart(t, recv_wall)
            self.resyncs += 1
            self._untimely_since = None

    def _remember_sent(self, t: float) -> None:
        if t not in self._sent_at:
            self._sent_at[t] = time.time()
            while len(self._sent_at) > 512:
                self._sent_at.popitem(last=False)

    def _note_loop_latency(self, t: float, recv_wall: float) -> None:
        """An input stamped with the t of one of our outputs closes a loop: time it."""
        sent = self._sent_at.get(t)
        if sent is not None:
            self.loop_latencies_ms.append((recv_wall - sent) * 1e3)

    def stats_message(self) -> Stats:
        now = time.monotonic()
        topics = {}
        for name, st in list(self.bus.stats.items()):
            st.roll(now)
            topics[name] = {"dir": "in", **st.summary()}
        for name, st in list(self.bus.out_stats.items()):
            st.roll(now)
            topics[name] = {"dir": "out", **st.summary()}
        loop = percentiles_ms(self.loop_latencies_ms)
        extra = {
            "loop_latency_ms_p50": loop["p50"],
            "loop_latency_ms_p99": loop["p99"],
            "overruns": self.loop.overruns,
            "clock_resyncs": self.resyncs,
            "pid": os.getpid(),
            **self.core.extra_stats(),
        }
        elapsed = max(time.time() - self.started, 1e-9)
        return Stats(
            t=self.clock.now() if not self.own_clock else elapsed,
            service=self.core.name,
            rate_hz=self.loop.iterations / elapsed,
            uptime_s=elapsed,
            topics=topics,
            extra=extra,
        )

    def run(self, duration_s: float | None = None) -> None:
        """Loop until stop() (or duration_s); the caller closes the bus and session."""
        end = None if duration_s is None else time.monotonic() + duration_s
        while not self.stop_event.is_set():
            self.step()
            if end is not None and time.monotonic() >= end:
                break
            self.loop.wait(self.wake)

    def stop(self) -> None:
        self.stop_event.set()


def config_answer(cfg_dict: dict[str, Any]) -> Callable[[], Info]:
    """A queryable answer returning a service's configuration."""
    return lambda: Info(body=cfg_dict)


def run_service(
    core: Core,
    cfg: Any,
    *,
    connect: list[str] | None = None,
    own_clock: bool = False,
    resume: Callable[[Bus], float] | None = None,
    queryables: dict[str, Callable[[], Message]] | None = None,
    duration_s: float | None = None,
    stop_event: threading.Event | None = None,
    after_step: Callable[[], None] | None = None,
) -> None:
    """The imperative shell of every service: session, node, queryables, run, close.

    ``resume`` (own-clock cores) asks the bus, before the node starts, for the sim time to
    start from, and the node's clock starts there. ``after_step`` runs after each loop step
    (a service's own I/O, such as level 4's checkpoints, kept out of its pure core).

    SIGINT/SIGTERM stop the loop cleanly (tokens undeclared, session closed). ``cfg`` is the
    whole validated Config: its bus section sets the session, and the full config answers
    queries on <prefix>/<service>/config.
    """
    import signal

    with connected_bus(cfg.bus, core.name, connect=connect) as bus:
        start_t = resume(bus) if resume is not None else 0.0
        node = Node(
            core,
            bus,
            stats_period_s=cfg.bus.stats_period_s,
            own_clock=own_clock,
            start_t=start_t,
            after_step=after_step,
        )
        if stop_event is not None:
            node.stop_event = stop_event
        bus.declare_queryable(f"{core.name}/config", config_answer(cfg.to_dict()))
        for topic, answer in (queryables or {}).items():
            bus.declare_queryable(topic, answer)
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                signal.signal(signum, lambda *_: node.stop())
        log.info("%s running at %.1f Hz on %s", core.name, core.rate_hz, cfg.bus.prefix)
        node.run(duration_s)
