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
from shared.messages import MessageError, Stats, decode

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

    def stats(self, service: str, since: float = 0.0) -> list[Stats]:
        out = []
        for _, payload in self.on(f"{service}/stats", since):
            try:
                out.append(decode(payload, Stats))
            except MessageError:
                continue
        return out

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
    out = []
    for wall, payload in heard.on("physics/state", since):
        if wall <= until:
            out.append((wall, decode(payload)))
    return out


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


# --- kill -9 ---------------------------------------------------------------------------


def test_every_service_survives_kill_9_in_turn(
    cfg: Config, children: Children, model_file: Path, heard, tmp_path: Path
) -> None:
    """Under `up` with the whole hierarchy, each service in turn is killed with SIGKILL:
    the world runs on, `up` restarts the service, it speaks again within REJOIN_S of its
    token's return, and the match goes on; no log holds a traceback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path / "logs"
    logs.mkdir()
    up_args = ["up", "--duration", "600", "--no-monitor", "--listen", endpoint]
    proc = children.start(
        *settings(endpoint, model_file), *up_args, "--log-dir", str(logs), stdout=subprocess.PIPE
    )
    h = heard(endpoint, proc)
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
        assert report[name]["state_gap_s"] < 0.1, (name, report[name])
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
