"""The bus over a real in-process Zenoh router: delivery, validation, stats, liveliness."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import pytest

from shared.bus import Bus, Inbox, Node, RateLoop, SimClock, open_session
from shared.config import Config
from shared.messages import Info, PaddleCmd, PhysicsEvent, Stats
from shared.service import Subscription


@pytest.fixture
def buses(cfg: Config, router: str) -> Iterator[tuple[Bus, Bus]]:
    sessions = [open_session(cfg.bus, connect=[router]) for _ in range(2)]
    pair = (Bus(sessions[0], "bustest", "alpha"), Bus(sessions[1], "bustest", "beta"))
    time.sleep(0.3)  # let both clients attach to the router
    try:
        yield pair
    finally:
        for bus, session in zip(pair, sessions, strict=True):
            bus.close()
            session.close()


def wait_for(predicate, timeout: float = 3.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def publish_until_arrived(inbox: Inbox, publish: Callable[[], object]) -> None:
    """Publish once and wait until the message has arrived in the inbox.

    Our topics use Zenoh's DROP congestion control, so a burst on a loaded machine may lose
    messages before they reach the router; pacing by arrival makes these tests about our
    bus (validation, counting, latest-only delivery), not about the transport's queue.
    """
    before = inbox.arrivals
    publish()
    assert wait_for(lambda: inbox.arrivals > before), "a paced message never arrived"


def test_publish_subscribe_validates_and_counts(buses: tuple[Bus, Bus]) -> None:
    alpha, beta = buses
    topic = "physics/cmd/paddle"
    inbox = beta.subscribe(topic, Subscription(PaddleCmd, latest=False))
    time.sleep(0.2)
    for i in range(5):
        msg = PaddleCmd(t=0.01 * i, vy=0.1 * i)
        publish_until_arrived(inbox, lambda m=msg: alpha.publish(topic, m))
    publish_until_arrived(inbox, lambda: alpha.put_raw(topic, b"\xc1 not msgpack"))
    publish_until_arrived(inbox, lambda: alpha.put_raw(topic, b"Info"))
    got = beta.receive(inbox)
    assert [msg.seq for msg, _ in got] == [1, 2, 3, 4, 5]
    assert all(msg.sender == "alpha" for msg, _ in got)
    stats = beta.stats[topic]
    assert stats.bad == 2 and stats.count == 7
    assert stats.latencies_ms and all(0 <= lat < 1000 for lat in stats.latencies_ms)


def test_latest_delivery_keeps_only_the_newest_and_counts_drops(buses: tuple[Bus, Bus]) -> None:
    alpha, beta = buses
    topic = "physics/cmd/paddle"
    inbox = beta.subscribe(topic, Subscription(PaddleCmd, latest=True))
    time.sleep(0.2)
    for i in range(20):
        msg = PaddleCmd(t=float(i), vy=0.0)
        publish_until_arrived(inbox, lambda m=msg: alpha.publish(topic, m))
    got = beta.receive(inbox)
    assert len(got) == 1 and got[0][0].t == 19.0
    # Every arrival but the last was overwritten before anyone read it.
    assert beta.stats[topic].drops == 19
    assert beta.receive(inbox) == []


def test_wrong_schema_on_a_topic_is_dropped(buses: tuple[Bus, Bus]) -> None:
    alpha, beta = buses
    inbox = beta.subscribe("physics/event", Subscription(PhysicsEvent, latest=False))
    time.sleep(0.2)
    alpha.publish("physics/event", PaddleCmd(t=0.0, vy=0.0))
    assert wait_for(lambda: beta.receive(inbox) == [] and beta.stats["physics/event"].bad == 1)


def test_liveliness_and_queryable(buses: tuple[Bus, Bus]) -> None:
    alpha, beta = buses
    token = alpha.declare_token()
    alpha.declare_queryable("alpha/config", lambda: Info(body={"answer": 42}))
    assert wait_for(lambda: "alpha" in beta.alive())
    replies = beta.query("alpha/config", Info)
    assert [reply.body for reply in replies] == [{"answer": 42}]
    token.undeclare()
    assert wait_for(lambda: "alpha" not in beta.alive())


class EchoCore:
    """A minimal core: answers every paddle command with one stamped with its t."""

    name = "echo"
    rate_hz = 200.0
    subscriptions = {"physics/cmd/paddle": Subscription(PaddleCmd, latest=True)}

    def __init__(self) -> None:
        self.pending: list[PaddleCmd] = []

    def handle(self, topic: str, msg: PaddleCmd) -> None:
        self.pending.append(msg)

    def tick(self, t: float) -> list:
        out = [("echo/out", PaddleCmd(t=msg.t, vy=msg.vy)) for msg in self.pending]
        self.pending.clear()
        return out

    def extra_stats(self) -> dict:
        return {"kind": "echo"}


def test_node_runs_a_core_and_publishes_stats(cfg: Config, router: str) -> None:
    session = open_session(cfg.bus, connect=[router])
    driver_session = open_session(cfg.bus, connect=[router])
    bus, driver = Bus(session, "nodetest", "echo"), Bus(driver_session, "nodetest", "driver")
    node = Node(EchoCore(), bus, stats_period_s=0.2)
    thread = threading.Thread(target=node.run, daemon=True)
    try:
        echoes = driver.subscribe("echo/out", Subscription(PaddleCmd, latest=False))
        stats = driver.subscribe("echo/stats", Subscription(Stats, latest=True))
        thread.start()
        time.sleep(0.3)
        for i in range(10):
            driver.publish("physics/cmd/paddle", PaddleCmd(t=float(i), vy=0.5))
            time.sleep(0.02)
        got: list = []
        assert wait_for(lambda: got.extend(driver.receive(echoes)) or len(got) >= 10)
        assert [msg.t for msg, _ in got] == [float(i) for i in range(10)]
        latest: list = []

        def counted_all() -> bool:
            latest.extend(driver.receive(stats))
            return bool(latest) and latest[-1][0].topics["physics/cmd/paddle"]["count"] >= 10

        assert wait_for(counted_all)
        report = latest[-1][0]
        assert report.service == "echo" and report.extra["kind"] == "echo"
        assert report.topics["echo/out"]["dir"] == "out"
        assert "echo" in driver.alive()
    finally:
        node.stop()
        thread.join(timeout=2)
        bus.close()
        driver.close()
        session.close()
        driver_session.close()
    assert not thread.is_alive()


def test_rate_loop_keeps_its_period_without_bursts() -> None:
    loop = RateLoop(200.0)
    start = time.monotonic()
    for _ in range(40):
        loop.wait()
    elapsed = time.monotonic() - start
    assert elapsed >= 40 * loop.period * 0.95
    time.sleep(0.1)  # a stall of 20 periods must not cause 20 instant iterations
    before = time.monotonic()
    loop.wait()
    loop.wait()
    assert time.monotonic() - before >= loop.period * 0.9


def test_rate_loop_catches_up_a_short_delay_and_skips_a_stall() -> None:
    """Behind by less than max_lag (a pre-empted moment): the missed ticks run back to back
    and the loop is on its schedule again; behind by more: one overrun, no burst."""
    loop = RateLoop(100.0, max_lag_s=0.05)
    loop.wait()
    time.sleep(0.035)  # about 3 periods late
    before = time.monotonic()
    for _ in range(3):
        loop.wait()
    assert time.monotonic() - before < 2 * loop.period  # caught up: sleeping would take 3
    assert loop.overruns == 0
    time.sleep(0.2)  # a stall of 20 periods: skipped, not replayed
    loop.wait()
    before = time.monotonic()
    loop.wait()
    assert time.monotonic() - before >= 0.9 * loop.period and loop.overruns == 1


def test_sim_clock_follows_the_newest_input() -> None:
    clock = SimClock()
    assert clock.now(10.0) == 0.0
    clock.observe(5.0, wall=100.0)
    clock.observe(4.0, wall=101.0)  # an older stamp arriving late does not move time back
    assert clock.now(100.5) == pytest.approx(5.5)


def test_latest_delivery_keeps_the_newest_valid_sample_under_garbage(
    buses: tuple[Bus, Bus],
) -> None:
    """A valid sample followed by garbage: the reader still gets the valid one, and counts
    the garbage as bad and the older valid sample as superseded."""
    alpha, beta = buses
    topic = "physics/cmd/paddle"
    inbox = beta.subscribe(topic, Subscription(PaddleCmd, latest=True))
    time.sleep(0.2)
    publish_until_arrived(inbox, lambda: alpha.publish(topic, PaddleCmd(t=1.0, vy=0.1)))
    publish_until_arrived(inbox, lambda: alpha.publish(topic, PaddleCmd(t=2.0, vy=0.2)))
    publish_until_arrived(inbox, lambda: alpha.put_raw(topic, b"\xc1garbage"))
    got = beta.receive(inbox)
    assert [msg.t for msg, _ in got] == [2.0]
    stats = beta.stats[topic]
    assert stats.bad == 1 and stats.drops == 1 and stats.count == 3


def test_latest_delivery_counts_garbage_older_than_the_newest_as_bad(
    buses: tuple[Bus, Bus],
) -> None:
    """Garbage, then a valid sample, read at once: the reader gets the valid one and counts
    the garbage it held as bad, not as superseded, though it came before the sample taken
    (a slow reader of a busy topic rarely finds garbage newest)."""
    alpha, beta = buses
    topic = "physics/cmd/paddle"
    inbox = beta.subscribe(topic, Subscription(PaddleCmd, latest=True))
    time.sleep(0.2)
    publish_until_arrived(inbox, lambda: alpha.publish(topic, PaddleCmd(t=1.0, vy=0.1)))
    publish_until_arrived(inbox, lambda: alpha.put_raw(topic, b"\xc1garbage"))
    publish_until_arrived(inbox, lambda: alpha.publish(topic, PaddleCmd(t=2.0, vy=0.2)))
    got = beta.receive(inbox)
    assert [msg.t for msg, _ in got] == [2.0]
    stats = beta.stats[topic]
    assert stats.bad == 1 and stats.drops == 1 and stats.count == 3


class _Clocked:
    """A core that records the sim times of what it was handed."""

    name, rate_hz = "clocked", 100.0

    def __init__(self) -> None:
        self.subscriptions = {"physics/cmd/paddle": Subscription(PaddleCmd, latest=False)}
        self.seen: list[float] = []

    def handle(self, topic: str, msg) -> None:
        self.seen.append(msg.t)

    def tick(self, t: float) -> list:
        return []

    def extra_stats(self) -> dict:
        return {}


def test_a_node_drops_stale_and_future_stamps_and_counts_them(buses: tuple[Bus, Bus]) -> None:
    """Once its clock reads about 100 s, a node takes t within [now - STALE_S, now +
    FUTURE_S] and drops a stamp far behind or ahead (counted untimely), so a forged or
    replayed stamp cannot move its clock."""
    from shared.bus import FUTURE_S, STALE_S

    alpha, beta = buses
    core = _Clocked()
    node = Node(core, beta)
    topic = "physics/cmd/paddle"
    time.sleep(0.2)
    stamps = [100.0, 100.0 - STALE_S - 5.0, 100.0 + FUTURE_S + 5.0, 100.5, 1e6]
    for i, t in enumerate(stamps):
        alpha.publish(topic, PaddleCmd(t=t, vy=0.0))
        assert wait_for(lambda i=i: node._inboxes[0].arrivals > i)
        node.step()
    assert core.seen == [100.0, 100.5]
    assert beta.stats[topic].untimely == 3
    assert node.clock.now() < 110.0


class _Talkative(_Clocked):
    """A core that publishes a command at every tick, input or not."""

    def __init__(self) -> None:
        super().__init__()
        self.ticks: list[float] = []

    def tick(self, t: float) -> list:
        self.ticks.append(t)
        return [("talkative/out", PaddleCmd(t=t, vy=0.0))]


def test_a_node_that_follows_its_inputs_is_silent_until_one_arrives(
    buses: tuple[Bus, Bus],
) -> None:
    """Before its first input a node neither ticks nor publishes (its clock has not
    started: it would stamp t = 0, and a peer hearing that first would keep a clock
    seconds behind the world's); its first tick reads the input's time."""
    alpha, beta = buses
    core = _Talkative()
    node = Node(core, beta)
    for _ in range(5):
        node.step()
    assert core.ticks == [] and "talkative/out" not in beta.out_stats
    alpha.publish("physics/cmd/paddle", PaddleCmd(t=50.0, vy=0.0))
    assert wait_for(lambda: node._inboxes[0].arrivals > 0)
    node.step()
    assert len(core.ticks) == 1 and 50.0 <= core.ticks[0] < 51.0
    assert beta.out_stats["talkative/out"].count == 1


def test_a_clock_that_no_input_agrees_with_restarts_at_theirs(buses: tuple[Bus, Bus]) -> None:
    """A node whose clock ran ahead (started by a stamp of 500 s that nobody else keeps)
    drops the live inputs at about 10 s as stale, until every input has been stale for
    RESYNC_S: then its clock restarts at theirs, it takes them again, and counts the
    resync once. A stale stamp among timely ones restarts nothing."""
    from shared.bus import RESYNC_S

    alpha, beta = buses
    core = _Clocked()
    node = Node(core, beta)
    topic = "physics/cmd/paddle"
    time.sleep(0.2)

    def send(t: float) -> None:
        arrived = node._inboxes[0].arrivals
        alpha.publish(topic, PaddleCmd(t=t, vy=0.0))
        assert wait_for(lambda: node._inboxes[0].arrivals > arrived)
        node.step()

    send(500.0)
    start = time.time()
    while time.time() - start < RESYNC_S + 0.5 and node.resyncs == 0:
        send(10.0 + (time.time() - start))
        time.sleep(0.05)
    assert node.resyncs == 1 and core.seen == [500.0]
    send(10.0 + (time.time() - start))
    assert len(core.seen) == 2 and abs(node.clock.now() - core.seen[-1]) < 0.5
    for _ in range(5):
        send(1.0)  # stale now; the live ones keep arriving in between
        send(10.0 + (time.time() - start))
    assert node.resyncs == 1 and len(core.seen) == 7
    assert node.stats_message().extra["clock_resyncs"] == 1


def test_an_invalid_output_is_dropped_and_counted_not_raised(buses: tuple[Bus, Bus]) -> None:
    """A core whose belief diverged (a NaN in a command) must not take its service down."""
    alpha, beta = buses
    topic = "physics/cmd/paddle"
    inbox = beta.subscribe(topic, Subscription(PaddleCmd, latest=False))
    time.sleep(0.2)
    assert alpha.publish(topic, PaddleCmd(t=1.0, vy=float("nan"))) == b""
    publish_until_arrived(inbox, lambda: alpha.publish(topic, PaddleCmd(t=2.0, vy=0.5)))
    assert [msg.t for msg, _ in beta.receive(inbox)] == [2.0]
    assert alpha.out_stats[topic].bad == 1 and alpha.out_stats[topic].count == 1
