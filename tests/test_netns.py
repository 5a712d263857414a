"""Many hosts, emulated on one machine with Linux network namespaces.

Three namespaces stand for three hosts: the router's, the world's (physics, camera) and
the agent's (a baseline player). The router's namespace is the hub: one veth pair to each
of the others, on two /24s. The hub's router listens only on its address toward the world
(10.231.1.1); the agent reaches that address through a route via the hub's other side, as
a host on another subnet would. Loopback is down in the world's and the agent's
namespaces, so nothing there reaches a router but by IP, except where a test gives the
agent's host a router of its own (README's "A router per host", its config verbatim).
Every process is a real subprocess started with `ip netns exec`.

Needs root and iproute2 (`.ci/run` installs iproute2 when `ip` is missing).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import Children  # tests/ is on sys.path

pytestmark = pytest.mark.e2e

ROOT = Path(__file__).resolve().parent.parent
ROUTER_IP = "10.231.1.1"  # the hub's address on the world's link: the only one it listens on
ENDPOINT = f"tcp/{ROUTER_IP}:7447"
# The hub's two links, /24 each: (the leaf's role, the hub's address, the leaf's address).
LINKS = (("world", ROUTER_IP, "10.231.1.2"), ("agent", "10.231.2.1", "10.231.2.2"))
START_S = 60.0  # a loaded 2-core machine may need long to import MuJoCo and render
MATCH_S = 24.0
# The intercept baseline returns 99.5-100 % of 200 serves in lockstep (README, `aifpong sim
# --agent intercept`). Over the bus it plays on states a few ms old, which costs little;
# commands delayed toward the 0.2 s staleness limit would cost far more.
EXPECTED_HIT_RATE = 0.995
HIT_RATE_MARGIN = 0.2
# A slow opponent misses often, so more serves (more tries for the player) fit the match.
GAME = ["--set", "opponent.speed=0.35", "--set", "baseline.agent='intercept'"]
LINKED_MATCH_S = 8.0
# A router from a Zenoh config text (what zenohd does with --config), until SIGTERM.
LINKED_ROUTER = """
import signal, sys, threading, zenoh
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
session = zenoh.open(zenoh.Config.from_json5(sys.argv[1]))
stop.wait()
session.close()
"""
NS_NAME = re.compile(r"^aifpong-[a-z]+-(\d+)$")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_namespaces() -> None:
    """Delete the namespaces of earlier runs whose test process is gone (a killed run
    never reached its finally)."""
    listing = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    for line in listing.splitlines():
        name = line.split()[0] if line.split() else ""
        match = NS_NAME.match(name)
        if match and not _pid_alive(int(match.group(1))):
            with contextlib.suppress(subprocess.CalledProcessError):
                _ip("netns", "delete", name)


@dataclass
class Hosts:
    """The three namespaces and the processes started in them."""

    names: dict[str, str]  # role -> namespace name
    children: Children

    def spawn(self, role: str, argv: list[str], stdout: Any = subprocess.DEVNULL):
        """``argv`` in the namespace of ``role``, ended with the test."""
        proc = subprocess.Popen(
            ["ip", "netns", "exec", self.names[role], *argv],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=stdout,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # ip execs its command: the group is the child's own
        )
        self.children.procs.append(proc)
        return proc

    def start(self, role: str, *args: str, stdout: Any = subprocess.DEVNULL) -> subprocess.Popen:
        """`aifpong ARGS` in the namespace of ``role``."""
        return self.spawn(role, [sys.executable, "-m", "aifpong.cli", *args], stdout)

    def run(self, role: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        """`aifpong ARGS` to completion in the namespace of ``role``."""
        proc = self.start(role, *args, stdout=subprocess.PIPE)
        out, err = proc.communicate(timeout=timeout)
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _build_network(names: dict[str, str]) -> None:
    """The hub and its two links; each leaf routes the other subnet through the hub."""
    for name in names.values():
        _ip("netns", "add", name)
    hub = names["router"]
    for role, hub_ip, host_ip in LINKS:
        leaf = names[role]
        # Both ends are made inside their namespaces: no link name ever exists on the host.
        _ip(
            *("link", "add", "name", f"to-{role}", "netns", hub, "type", "veth"),
            *("peer", "name", "eth0", "netns", leaf),
        )
        _ip("-n", hub, "addr", "add", f"{hub_ip}/24", "dev", f"to-{role}")
        _ip("-n", leaf, "addr", "add", f"{host_ip}/24", "dev", "eth0")
        _ip("-n", hub, "link", "set", f"to-{role}", "up")
        _ip("-n", leaf, "link", "set", "eth0", "up")
        _ip("-n", leaf, "route", "add", "10.231.0.0/16", "via", hub_ip)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """Three fresh namespaces linked through the router's; processes and namespaces are
    removed at the end whatever happened."""
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    if shutil.which("ip") is None:
        pytest.skip("`ip` (iproute2) is not installed")
    _remove_stale_namespaces()
    names = {role: f"aifpong-{role}-{os.getpid()}" for role in ("router", "world", "agent")}
    group = Children()
    try:
        _build_network(names)
        yield Hosts(names, group)
    finally:
        group.close()
        for name in names.values():
            with contextlib.suppress(subprocess.CalledProcessError):
                _ip("netns", "delete", name)


def _wait_listening(hosts: Hosts, role: str, router: subprocess.Popen) -> list[str]:
    """The router's listening sockets on 7447 (`ss` in its namespace), once it has one."""
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        assert router.poll() is None, router.stderr.read()[-3000:]
        ss = subprocess.run(
            ["ip", "netns", "exec", hosts.names[role], "ss", "-Hltn", "sport = :7447"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        sockets = [line.split()[3] for line in ss.stdout.splitlines() if line.strip()]
        if sockets:
            return sockets
        time.sleep(0.2)
    pytest.fail(f"no router listened in {role}'s namespace within {START_S} s")


def _start_services(hosts: Hosts, services: dict[str, tuple[str, list[str]]]) -> list:
    """Each service in its host's namespace: name -> (role, extra arguments)."""
    return [
        hosts.start(role, *GAME, "run", name, *extra) for name, (role, extra) in services.items()
    ]


def _wait_alive(hosts: Hosts, role: str, names: list[str], procs: list, *connect: str) -> None:
    """`aifpong alive --wait` from ``role``'s host until every one of ``names`` is up."""
    up = hosts.run(role, "alive", *names, *connect, "--wait", str(START_S), timeout=START_S + 30)
    died = "".join(p.stderr.read()[-2000:] for p in procs if p.poll() is not None)
    assert up.returncode == 0, up.stderr + died


def _watch(monitor: subprocess.Popen, procs: list) -> tuple[dict, int, int]:
    """The monitor's last snapshot, and the player's hits and misses between its first
    and last snapshots with physics figures (what was played while everything was up)."""
    out, err = monitor.communicate(timeout=MATCH_S + 30)
    assert monitor.returncode == 0, err[-3000:]
    for proc in procs:
        assert proc.poll() is None, proc.stderr.read()[-3000:]
    played = [s for s in map(json.loads, out.splitlines()) if s["game"]["hits"] is not None]
    assert len(played) >= 2, out[-2000:]
    first, last = played[0]["game"], played[-1]["game"]
    return played[-1], last["hits"] - first["hits"], last["misses"] - first["misses"]


def _rate(snapshot: dict[str, Any], service: str, topic: str, direction: str) -> float:
    """A topic's rate (Hz) in a service's last stats, in or out."""
    stats = snapshot["services"][service]["topics"][topic]
    assert stats["dir"] == direction, (service, topic, stats)
    return stats["rate_hz"]


def _assert_the_loop_runs(snapshot: dict[str, Any], services: list[str]) -> float:
    """Every service alive and each hop of world -> agent -> world at the state rate;
    returns the physics' loop latency p50 (ms)."""
    for name in services:
        assert snapshot["services"][name]["alive"] is True, name
    assert _rate(snapshot, "physics", "physics/state", "out") > 80.0
    assert _rate(snapshot, "baseline", "physics/state", "in") > 80.0
    assert _rate(snapshot, "physics", "physics/cmd/paddle", "in") > 80.0
    return snapshot["services"]["physics"]["extra"]["loop_latency_ms_p50"]


def test_a_match_between_three_hosts(hosts: Hosts) -> None:
    """One router, the world and the agent on three "hosts": the match runs at its rates,
    the agent returns what the baseline returns on one host, and each host sees the
    others' tokens through the router alone."""
    router = hosts.start("router", "router", "--listen", ENDPOINT)
    assert _wait_listening(hosts, "router", router) == [f"{ROUTER_IP}:7447"]  # no wildcard
    connect = ["--connect", ENDPOINT]
    services = {"physics": ("world", connect), "camera": ("world", connect)}
    services["baseline"] = ("agent", connect)
    procs = _start_services(hosts, services)
    _wait_alive(hosts, "agent", list(services), procs, *connect)

    monitor = hosts.start(
        "agent", "monitor", "--json", *connect, "--duration", str(MATCH_S), stdout=subprocess.PIPE
    )
    # While the match runs: the world's host sees the agent's token (held in another
    # namespace, known to it only through the router), and the agent's loopback leads to
    # no router at all.
    across = hosts.run("world", "alive", "baseline", *connect)
    loopback = hosts.run("agent", "alive", "baseline", "--connect", "tcp/127.0.0.1:7447")
    last, hits, misses = _watch(monitor, procs)
    assert across.returncode == 0, across.stderr
    assert loopback.returncode == 1 and "aifpong: zenoh:" in loopback.stderr, loopback.stderr

    rate = hits / max(hits + misses, 1)
    loop_ms = _assert_the_loop_runs(last, list(services))
    print(f"\n{hits} hits, {misses} misses ({rate:.3f}); loop p50 {loop_ms:.2f} ms")
    assert hits > 0
    assert hits + misses >= 5, (hits, misses)  # enough tries for the rate to mean something
    assert rate >= EXPECTED_HIT_RATE - HIT_RATE_MARGIN, (hits, misses)
    assert _rate(last, "camera", "physics/state", "in") > 80.0
    assert _rate(last, "camera", "camera/fovea", "out") > 0.5 * 250.0
    # Two routed veth links add little: about 1 ms p50 on one host's loopback (and here).
    assert loop_ms < 20.0


def _linked_router_config() -> str:
    """README's config of a router that connects to another ("A router per host")."""
    readme = (ROOT / "docs" / "usage.md").read_text()
    section = readme.split("**A router per host.**", 1)[1]
    (block,) = re.findall(r"```json5\n(.*?)```", section.split("**The network.**", 1)[0], re.S)
    assert "HOST_A" in block
    return block.replace("HOST_A", ROUTER_IP)


def test_a_router_per_host_linked_by_the_readme_config(hosts: Hosts) -> None:
    """The agent's host runs its own router, configured as README says, linked to the
    hub's; its baseline connects to it on loopback (the default endpoint). The world still
    connects to the hub: every message between them crosses the router-to-router link."""
    _ip("-n", hosts.names["agent"], "link", "set", "lo", "up")
    hub = hosts.start("router", "router", "--listen", ENDPOINT)
    _wait_listening(hosts, "router", hub)
    local = hosts.spawn("agent", [sys.executable, "-c", LINKED_ROUTER, _linked_router_config()])
    assert _wait_listening(hosts, "agent", local) == ["0.0.0.0:7447"]
    services = {"physics": ("world", ["--connect", ENDPOINT]), "baseline": ("agent", [])}
    procs = _start_services(hosts, services)
    # Each side's router knows the other side's token.
    _wait_alive(hosts, "world", list(services), procs, "--connect", ENDPOINT)
    _wait_alive(hosts, "agent", list(services), procs)

    monitor = hosts.start(
        "agent", "monitor", "--json", "--duration", str(LINKED_MATCH_S), stdout=subprocess.PIPE
    )
    last, hits, misses = _watch(monitor, procs)
    loop_ms = _assert_the_loop_runs(last, list(services))
    print(f"\n{hits} hits, {misses} misses; loop p50 {loop_ms:.2f} ms")
    assert hits > 0
    assert loop_ms < 20.0
