"""Faults against real processes over a real router: kill -9, a router restart, a stalled
subscriber, a command flood, and a fuzzing publisher during a match.

Each test measures what it asserts on (recovery times, rates, counts) and prints it, so
`pytest -s tests/test_faults.py` shows the figures the issue asks for.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh
from conftest import Children, free_port, small_vision_settings  # tests/ is on sys.path
from test_e2e import START_TIMEOUT_S, own_bus

from shared.bus import Bus
from shared.config import Config
from shared.messages import EyeCmd, MessageError, PaddleCmd, Stats, decode

pytestmark = pytest.mark.e2e

HIERARCHY = ("physics", "camera", "sensory", "proprio", "intero")
# What each service publishes at its own rate: its sign of life after a restart.
OUTPUT = {
    "physics": "physics/state",
    "camera": "camera/fovea",
    "sensory": "sensory/belief",
    "proprio": "proprio/belief",
    "intero": "intero/belief",
    "baseline": "physics/cmd/paddle",
}
REJOIN_S = 2.0  # the bound: a restarted level speaks again within this
RECONNECT_S = 5.0  # and every service within this of a router's restart
STATE_HZ = 100.0
# The longest gap between two world states while another service is down and restarting
# that still counts as the world running on: 13-51 ms measured on an idle machine, 103 ms
# once with other tests loading both cores; a stalled world would miss far more.
WORLD_GAP_S = 0.25


class Heard:
    """Every sample on the prefix with its wall time of arrival (a callback thread fills
    it), and the liveliness changes of the services."""

    def __init__(self, bus: Bus) -> None:
        self.lock = threading.Lock()
        self.samples: list[tuple[str, float, bytes]] = []
        self.tokens: list[tuple[str, str, float]] = []  # (service, "put" | "delete", wall)
        strip = len(bus.prefix) + 1
        session = bus.session

        def on_sample(sample: zenoh.Sample) -> None:
            with self.lock:
                self.samples.append(
                    (str(sample.key_expr)[strip:], time.time(), sample.payload.to_bytes())
                )

        def on_token(sample: zenoh.Sample) -> None:
            kind = "put" if sample.kind == zenoh.SampleKind.PUT else "delete"
            with self.lock:
                self.tokens.append((str(sample.key_expr).rsplit("/", 1)[-1], kind, time.time()))

        self._subs = [
            session.declare_subscriber(bus.key("**"), on_sample),
            session.liveliness().declare_subscriber(bus.key("alive/*"), on_token),
        ]

    def on(self, key: str, since: float = 0.0) -> list[tuple[float, bytes]]:
        with self.lock:
            return [(w, p) for k, w, p in self.samples if k == key and w >= since]

    def first(self, key: str, since: float) -> float | None:
        found = self.on(key, since)
        return found[0][0] if found else None

    def token(self, name: str, kind: str, since: float) -> float | None:
        with self.lock:
            times = [w for n, k, w in self.tokens if n == name and k == kind and w >= since]
        return times[0] if times else None

    def valid(self, key: str, since: float = 0.0) -> list[tuple[float, Any]]:
        """(wall, message) of the samples on key that decode (a fuzzer may be on)."""
        out = []
        for wall, payload in self.on(key, since):
            try:
                out.append((wall, decode(payload)))
            except MessageError:
                continue
        return out

    def stats(self, service: str, since: float = 0.0) -> list[Stats]:
        return [msg for _, msg in self.valid(f"{service}/stats", since) if isinstance(msg, Stats)]

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def wait_until(what, timeout_s: float, step_s: float = 0.05):
    """Poll ``what()`` until it returns something truthy (returned) or time runs out (None)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = what()
        if got:
            return got
        time.sleep(step_s)
    return None


def states(heard: Heard, since: float, until: float = float("inf")) -> list[tuple[float, Any]]:
    return [(wall, msg) for wall, msg in heard.valid("physics/state", since) if wall <= until]


def max_gap(walls: list[float]) -> float:
    return float(np.max(np.diff(walls))) if len(walls) > 1 else float("inf")


def no_tracebacks(log_dir: Path) -> dict[str, int]:
    """Unhandled exceptions logged per service log (Python prints "Traceback")."""
    return {p.stem: p.read_text(errors="replace").count("Traceback") for p in log_dir.glob("*.log")}


def settings(endpoint: str, model_file: Path) -> list[str]:
    return ["--set", f'bus.connect=["{endpoint}"]', *small_vision_settings(model_file)]


@pytest.fixture
def model_file(small_vision_model, tmp_path: Path) -> Path:
    return small_vision_model[0].save(tmp_path / "vision.npz")


@pytest.fixture
def heard(cfg: Config, request) -> Iterator[Any]:
    """A factory: Heard on a router endpoint, closed with its bus at the end."""
    opened = []

    def make(endpoint: str, proc: subprocess.Popen | None = None) -> Heard:
        ctx = own_bus(cfg, endpoint, retry_s=20)
        try:
            bus = ctx.__enter__()
        except zenoh.ZError:
            if proc is not None and proc.poll() is not None:
                pytest.fail(f"exited {proc.returncode}: {proc.stderr.read()[-3000:]}")
            raise
        h = Heard(bus)
        opened.append((ctx, h))
        return h

    yield make
    for ctx, h in reversed(opened):
        h.close()
        ctx.__exit__(None, None, None)


def up_summary(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[dict[str, Any], str]:
    """Stop `up` with SIGINT and read its JSON summary."""
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=timeout_s)
    err_text = err.decode(errors="replace")
    assert proc.returncode == 0, err_text[-3000:]
    return json.loads(out.decode().splitlines()[-1]), err_text


def start_match(
    children: Children, model_file: Path, heard, tmp_path: Path
) -> tuple[subprocess.Popen, Heard, Path, str]:
    """`up` with the whole hierarchy on a free port, its logs in tmp_path/logs, heard;
    (process, what is heard, log folder, endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path / "logs"
    logs.mkdir()
    up_args = ["up", "--duration", "600", "--no-monitor", "--listen", endpoint]
    proc = children.start(
        *settings(endpoint, model_file), *up_args, "--log-dir", str(logs), stdout=subprocess.PIPE
    )
    return proc, heard(endpoint, proc), logs, endpoint


# --- kill -9 ---------------------------------------------------------------------------


def test_every_service_survives_kill_9_in_turn(
    cfg: Config, children: Children, model_file: Path, heard, tmp_path: Path
) -> None:
    """Under `up` with the whole hierarchy, each service in turn is killed with SIGKILL:
    the world runs on, `up` restarts the service, it speaks again within REJOIN_S of its
    token's return, and the match goes on; no log holds a traceback."""
    proc, h, logs, _ = start_match(children, model_file, heard, tmp_path)
    ready = wait_until(
        lambda: all(h.stats(name) for name in HIERARCHY), START_TIMEOUT_S + 30, step_s=0.2
    )
    assert ready, f"not every service reported: {no_tracebacks(logs)}"
    time.sleep(2.0)
    report = {}
    for name in HIERARCHY:
        report[name] = kill_and_watch(h, name)
        time.sleep(1.5)
    end = time.time()
    events = wait_until(lambda: h.on("physics/event", end), 10.0)
    summary, err = up_summary(proc)
    print(json.dumps(report, indent=1))

    for name, r in report.items():
        assert r["rejoin_s"] is not None and r["rejoin_s"] < REJOIN_S, (name, r, err[-2000:])
        assert r["new_pid"] != r["pid"], name
        service = summary["services"][name]
        assert service["restarts"] == 1 and service["alive"] is True, (name, service)
        assert -signal.SIGKILL in service["exit_codes"], (name, service)
    for name in HIERARCHY[1:]:  # the world ran on while the others were down
        assert report[name]["state_gap_s"] < WORLD_GAP_S, (name, report[name])
    assert report["proprio"]["stale_cmd_seen"], "no state showed the dead agent's command stale"
    assert report["physics"]["resumed_at"] >= report["physics"]["last_t"] - 0.05
    assert events, "no game event after the last restart: the match stopped"
    assert sum(no_tracebacks(logs).values()) == 0, no_tracebacks(logs)


def kill_and_watch(h: Heard, name: str) -> dict[str, Any]:
    """SIGKILL one service (its pid from its stats) and measure its return."""
    pid = h.stats(name)[-1].extra["pid"]
    last_t = states(h, time.time() - 0.5)[-1][1].t
    killed = time.time()
    os.kill(pid, signal.SIGKILL)
    back = wait_until(lambda: h.token(name, "put", killed), 30.0)
    spoke = wait_until(lambda: back and h.first(OUTPUT[name], back), 30.0)
    fresh = wait_until(lambda: [s for s in h.stats(name, killed) if s.extra["pid"] != pid], 10.0)
    during = states(h, killed, spoke or time.time())
    after = states(h, spoke or time.time())
    return {
        "pid": pid,
        "new_pid": fresh[-1].extra["pid"] if fresh else None,
        "down_s": None if spoke is None else round(spoke - killed, 3),
        "rejoin_s": None if spoke is None or back is None else round(spoke - back, 3),
        "state_gap_s": round(max_gap([w for w, _ in during]), 3),
        "stale_cmd_seen": any(not s.cmd_fresh for _, s in during),
        "last_t": last_t,
        "resumed_at": after[0][1].t if after else None,
    }


# --- the router ------------------------------------------------------------------------


def test_every_service_reconnects_after_the_router_restarts(
    cfg: Config, children: Children, model_file: Path, heard
) -> None:
    """The router (its own process) is killed with SIGKILL and started again on the same
    endpoint: every service speaks again within RECONNECT_S, none exits, and the world
    goes on from where it was (its sim time did not start over)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = children.start("router", "--listen", endpoint)
    h = heard(endpoint, router)  # retries until the router listens: services need it up
    procs = {
        name: children.start(*settings(endpoint, model_file), "run", name) for name in HIERARCHY
    }
    assert wait_until(lambda: all(h.first(OUTPUT[n], 0.0) for n in HIERARCHY), START_TIMEOUT_S)
    time.sleep(2.0)
    last_t = states(h, time.time() - 0.5)[-1][1].t
    os.killpg(router.pid, signal.SIGKILL)
    router.wait(timeout=10)
    time.sleep(1.0)
    restarted = time.time()
    children.start("router", "--listen", endpoint)
    h2 = heard(endpoint)  # this test's own session is a client like the others
    back = {
        name: wait_until(lambda n=name: h2.first(OUTPUT[n], restarted), RECONNECT_S + 5.0)
        for name in HIERARCHY
    }
    time.sleep(1.0)
    after = states(h2, restarted)
    reconnect_s = {n: None if w is None else round(w - restarted, 3) for n, w in back.items()}
    print(json.dumps({"reconnect_s": reconnect_s, "last_t": last_t, "t_after": after[0][1].t}))

    for name, seconds in reconnect_s.items():
        assert seconds is not None and seconds < RECONNECT_S, (name, reconnect_s)
        assert procs[name].poll() is None, (name, procs[name].stderr.read()[-2000:])
    assert after[0][1].t > last_t  # the world kept its clock through the outage


# --- a stalled subscriber and a command flood ------------------------------------------

STALLED_SUBSCRIBER = """
import sys, time, zenoh
session = zenoh.open(zenoh.Config.from_json5(
    '{mode: "client", connect: {endpoints: ["%s"]}, scouting: {multicast: {enabled: false}}}'))
def stall(sample):  # a monitor whose loop sleeps: the callback never keeps up
    time.sleep(0.5)
sub = session.declare_subscriber("%s/**", stall)
print("stalled", flush=True)
time.sleep(3600)
"""


def rate_of(h: Heard, key: str, since: float, until: float) -> float:
    walls = [w for w, _ in h.on(key, since) if w <= until]
    return (len(walls) - 1) / (walls[-1] - walls[0]) if len(walls) > 1 else 0.0


def test_a_stalled_subscriber_slows_nothing(
    cfg: Config, router: str, children: Children, heard
) -> None:
    """A subscriber to every topic whose callback sleeps 0.5 s per sample: the world and
    the agent keep their rates (the router drops what the stalled client cannot take)."""
    procs = [children.start("run", name, "--connect", router) for name in ("physics", "baseline")]
    h = heard(router)
    assert wait_until(lambda: h.first("physics/cmd/paddle", 0.0), START_TIMEOUT_S)
    time.sleep(1.0)
    before = time.time()
    time.sleep(4.0)
    code = STALLED_SUBSCRIBER % (router, cfg.bus.prefix)
    stalled = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert stalled.stdout.readline().strip() == "stalled"
        during = time.time()
        time.sleep(8.0)
        end = time.time()
    finally:
        stalled.kill()
        stalled.wait()
    rates = {
        key: (round(rate_of(h, key, before, during), 2), round(rate_of(h, key, during + 1, end), 2))
        for key in ("physics/state", "physics/cmd/paddle")
    }
    physics = h.stats("physics", during + 1)[-1]
    print(json.dumps({"rates_before_during": rates, "physics_rate_hz": physics.rate_hz}))
    for key, (_, stalled_rate) in rates.items():
        assert stalled_rate > 0.95 * STATE_HZ, (key, rates)
    assert physics.rate_hz > 0.95 * STATE_HZ
    assert all(p.poll() is None for p in procs)


def test_a_command_flood_is_coalesced_and_shows_in_the_stats(
    cfg: Config, router: str, children: Children, heard
) -> None:
    """Ten times the normal rate on both command topics (paddle 1000 Hz, eye 2500 Hz) for
    6 s: physics and camera hold their rates, take only the newest command per tick, and
    their stats show the flood (input rate, superseded drops)."""
    procs = [children.start("run", name, "--connect", router) for name in ("physics", "camera")]
    h = heard(router)
    assert wait_until(lambda: h.first("camera/fovea", 0.0), START_TIMEOUT_S)
    with own_bus(cfg, router) as flooder:
        start = time.time()
        n, t = 0, 0.0
        while time.time() - start < 6.0:
            if n % 100 == 0:  # stamped like a real agent's: the world's newest time
                t = states(h, time.time() - 0.2)[-1][1].t
            flooder.publish("physics/cmd/paddle", PaddleCmd(t=t, vy=0.0))
            for _ in range(2 + n % 2):  # 2.5 eye commands per paddle command
                flooder.publish("camera/cmd/eye", EyeCmd(t=t, vx=0.0, vy=0.0, acuity=3))
            n += 1
            time.sleep(max(start + n / 1000.0 - time.time(), 0.0))
        end = time.time()
    physics = h.stats("physics", start + 2.0)[0]  # a stats window inside the flood
    camera = h.stats("camera", start + 2.0)[0]
    flood_hz = n / (end - start)
    paddle_in = physics.topics["physics/cmd/paddle"]
    eye_in = camera.topics["camera/cmd/eye"]
    rates = {
        "flood_paddle_hz": round(flood_hz, 1),
        "physics_state_hz": round(rate_of(h, "physics/state", start + 1, end), 2),
        "camera_fovea_hz": round(rate_of(h, "camera/fovea", start + 1, end), 2),
        "physics_cmd_in_hz": paddle_in["rate_hz"],
        "physics_cmd_drops": paddle_in["drops"],
        "camera_cmd_in_hz": eye_in["rate_hz"],
        "camera_cmd_drops": eye_in["drops"],
    }
    print(json.dumps(rates))
    assert flood_hz > 800.0  # the flood did reach about 10x
    assert rates["physics_state_hz"] > 0.95 * STATE_HZ
    assert rates["camera_fovea_hz"] > 0.95 * cfg.camera.eye_rate_hz
    assert paddle_in["rate_hz"] > 5 * STATE_HZ and paddle_in["drops"] > 1000
    assert eye_in["rate_hz"] > 5 * cfg.camera.eye_rate_hz and eye_in["drops"] > 1000
    assert all(p.poll() is None for p in procs)


# --- a fuzzing publisher ---------------------------------------------------------------

FUZZ_S = 30.0


def rejected(h: Heard, service: str) -> dict[str, int]:
    """Per input topic of a service, the most bad + untimely messages its stats reported
    (the fuzzer replays old stats too, so the newest heard need not be the latest)."""
    out: dict[str, int] = {}
    for stats in h.stats(service):
        for topic, figures in stats.topics.items():
            if figures.get("dir") == "in":
                count = figures["bad"] + figures["untimely"]
                out[topic] = max(out.get(topic, 0), count)
    return out


def start_fuzzer(children: Children, endpoint: str, seconds: float) -> subprocess.Popen:
    return children.start(
        "fuzz", "--connect", endpoint, "--duration", str(seconds), "--rate", "200",
        stdout=subprocess.PIPE,
    )  # fmt: skip


def test_fuzzing_every_topic_during_a_match_crashes_nothing_and_is_counted(
    cfg: Config, children: Children, model_file: Path, heard, tmp_path: Path
) -> None:
    """`aifpong fuzz` on every topic for FUZZ_S during a match of the whole hierarchy: no
    service restarts or logs a traceback, every input topic of every service counts its
    rejections, and the match goes on."""
    proc, h, logs, endpoint = start_match(children, model_file, heard, tmp_path)
    assert wait_until(lambda: all(h.stats(n) for n in HIERARCHY), START_TIMEOUT_S + 30, 0.2)
    time.sleep(2.0)
    fuzzer = start_fuzzer(children, endpoint, FUZZ_S)
    started = time.time()
    out, err = fuzzer.communicate(timeout=FUZZ_S + 30)
    assert fuzzer.returncode == 0, err[-2000:]
    sent = json.loads(out.decode().splitlines()[-1])
    time.sleep(1.5)  # the services' next stats
    hits = [e for _, e in h.valid("physics/event", started) if getattr(e, "kind", "") == "hit"]
    summary, _ = up_summary(proc)
    counts = {name: rejected(h, name) for name in HIERARCHY}
    print(json.dumps({"sent": sent, "rejected": counts, "hits_during": len(hits)}))

    assert sent["sent"] > 0.9 * 200 * FUZZ_S and min(sent["by_kind"].values()) > 0
    for name in HIERARCHY:
        service = summary["services"][name]
        assert service["restarts"] == 0 and service["alive"], (name, service)
        assert counts[name] and min(counts[name].values()) > 0, (name, counts[name])
    assert set(counts["proprio"]) >= {"physics/sense", "sensory/belief", "intero/belief"}
    assert hits, "the player hit nothing while the bus was fuzzed"
    assert sum(no_tracebacks(logs).values()) == 0, no_tracebacks(logs)


def play(children: Children, heard, seconds: float, fuzz: bool) -> dict[str, Any]:
    """The world and the intercept baseline over a fresh router for ``seconds`` of play
    (the same serves each time: the physics seed is fixed), the fuzzer on every topic if
    asked; the world's figures at the end."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = children.start("router", "--listen", endpoint)
    h = heard(endpoint, router)  # retries until the router listens: services need it up
    agent = ["--set", "baseline.agent='intercept'"]
    procs = [
        children.start(*agent, "run", name, "--connect", endpoint)
        for name in ("physics", "baseline")
    ]
    assert wait_until(lambda: h.first("physics/cmd/paddle", 0.0), START_TIMEOUT_S)
    begun = time.time()
    fuzzer = start_fuzzer(children, endpoint, seconds) if fuzz else None
    time.sleep(seconds + 1.5)  # and the world's next stats
    stats = h.stats("physics", begun)  # the fuzzer replays old stats too: the newest is kept
    assert all(p.poll() is None for p in procs)
    if fuzzer is not None:
        fuzzer.wait(timeout=30)
    for p in [*procs, router]:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=10)
    extra = max(stats, key=lambda s: s.extra["sim_time"]).extra
    return {k: extra[k] for k in ("hits", "misses", "hit_rate", "serve", "sim_time")}


def test_the_hit_rate_under_fuzzing_stays_within_5_points_of_an_undisturbed_run(
    children: Children, heard
) -> None:
    """The same serves twice, the second time with the fuzzer on every topic: the
    intercept agent's hit rate moves by less than 5 points."""
    calm = play(children, heard, 25.0, fuzz=False)
    fuzzed = play(children, heard, 25.0, fuzz=True)
    print(json.dumps({"undisturbed": calm, "fuzzed": fuzzed}))
    assert calm["hits"] >= 5 and fuzzed["hits"] >= 5
    assert abs(fuzzed["hit_rate"] - calm["hit_rate"]) < 0.05
