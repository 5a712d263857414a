"""`aifpong up`: a router in this process, every service as a supervised child, a monitor.

Each service runs as ``python -m aifpong.cli run NAME --connect <router>`` with this run's
--config/--set, in its own session (process group), so the whole group can be signalled
and nothing is left behind; children also ask the kernel to SIGTERM them if this
supervisor dies. A child that exits is restarted after a delay that doubles from
up.restart_backoff_s to up.restart_backoff_max_s (reset once a child has run longer than
the maximum). Stopping sends SIGTERM to every group, then SIGKILL after a grace period.

The run ends on SIGINT/SIGTERM or after --duration seconds counted from the moment every
service is alive; a JSON summary (score, hit rate, per-service rate/restarts/liveliness,
CPU use in cores: in all since start, and per process in the steady state since every
service was alive) then goes to stdout, which carries nothing else without the monitor.

With --secure the router starts from configs/zenoh/router-secure.json5 (user/password
authentication, access control) and each child signs in as its own service: its name goes
on its command line (--set bus.user=NAME), its password in its environment
(AIFPONG_BUS_PASSWORD), never in an argument that `ps` shows. TLS is a matter of the
endpoints and files: --listen tls/HOST:PORT with bus.tls_certificate/tls_private_key (and
bus.tls_root_ca, which the children inherit with the run's --set options).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import psutil
from rich.console import Console
from rich.live import Live

from aifpong.monitor import Watcher, console_width, render
from aifpong.options import SUPERVISOR_ENV, UsageError, known_services
from shared.bus import Bus, open_router
from shared.config import BusConfig, Config, ConfigError, repo_path
from shared.credentials import (
    MONITOR,
    PASSWORD_ENV,
    new_passwords,
    read_credentials,
    write_credentials,
)

log = logging.getLogger("aifpong.up")

TICK_S = 0.1  # supervision period: how soon a dead child is noticed
STOP_GRACE_S = 5.0  # SIGTERM to SIGKILL
ALIVE_PERIOD_S = 0.5  # liveliness queries while waiting and without a monitor
SECURE_ROUTER_CONFIG = "configs/zenoh/router-secure.json5"  # `up --secure`'s router


@dataclass
class Child:
    """One supervised service: its command, its current process and its history."""

    name: str
    argv: list[str]
    backoff_s: float
    proc: subprocess.Popen | None = None
    started: float = 0.0
    restarts: int = 0
    restart_at: float | None = None
    exit_codes: list[int] = field(default_factory=list)
    log_file: IO[bytes] | None = None
    env: dict[str, str] = field(default_factory=dict)  # its own variables (its password)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def note(self, now: float) -> str:
        if self.running:
            return f"pid {self.proc.pid}, {self.restarts} restarts"
        if self.restart_at is not None:
            last = self.exit_codes[-1] if self.exit_codes else "?"
            return f"exit {last}; restart in {max(self.restart_at - now, 0):.1f}s"
        return "stopped"


def _signal_group(proc: subprocess.Popen, signum: int) -> None:
    """Signal a child's whole process group (its leader is the child itself)."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signum)


class Supervisor:
    """Starts, restarts and stops the service processes."""

    def __init__(self, cfg: Config, children: list[Child], log_dir: Path | None) -> None:
        self.cfg, self.children, self.log_dir = cfg, children, log_dir
        self.grace_s = STOP_GRACE_S
        self.force = threading.Event()  # a second ^C: no grace period

    def spawn(self, child: Child) -> None:
        out: Any = sys.stderr  # children must never write to our stdout (the JSON summary)
        if self.log_dir is not None:
            if child.log_file is None:
                child.log_file = open(self.log_dir / f"{child.name}.log", "ab")  # noqa: SIM115
            out = child.log_file
        env = {
            **os.environ,
            **child.env,
            SUPERVISOR_ENV: str(os.getpid()),
            "PYTHONUNBUFFERED": "1",
        }
        child.proc = subprocess.Popen(
            child.argv, stdin=subprocess.DEVNULL, stdout=out, stderr=out, env=env,
            start_new_session=True,
        )  # fmt: skip
        child.started, child.restart_at = time.monotonic(), None
        log.info("started %s (pid %d)", child.name, child.proc.pid)

    def supervise(self, now: float) -> None:
        """Notice exits, schedule restarts with backoff, and carry out the due ones."""
        up = self.cfg.up
        for child in self.children:
            if child.running:
                continue
            if child.restart_at is None:
                code = child.proc.returncode if child.proc is not None else -1
                _signal_group(child.proc, signal.SIGKILL)  # whatever it left in its group
                child.exit_codes.append(code)
                if now - child.started > up.restart_backoff_max_s:
                    child.backoff_s = up.restart_backoff_s  # it had been healthy: start over
                child.restart_at = now + child.backoff_s
                log.warning(
                    "%s exited with %s; restarting in %.2f s", child.name, code, child.backoff_s
                )
                child.backoff_s = min(2 * child.backoff_s, up.restart_backoff_max_s)
            elif now >= child.restart_at:
                child.restarts += 1
                self.spawn(child)

    def stop_all(self) -> None:
        """SIGTERM every group, wait for the grace period, SIGKILL what is left; reap all."""
        procs = [c.proc for c in self.children if c.proc is not None]
        for proc in procs:
            if proc.poll() is None:
                _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_s
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            if self.force.wait(0.05):
                break
        for proc in procs:
            # Also the groups of leaders that did exit: a grandchild may linger there.
            _signal_group(proc, signal.SIGKILL)
            proc.wait()
        for child in self.children:
            if child.log_file is not None:
                child.log_file.close()

    def notes(self) -> dict[str, str]:
        now = time.monotonic()
        return {c.name: c.note(now) for c in self.children}


# --- the command -----------------------------------------------------------------------


def _connectable(endpoint: str) -> str:
    """Where a child connects for a listen endpoint (a wildcard host means loopback)."""
    for wildcard in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{wildcard}:", "/127.0.0.1:")
    return endpoint


# Services that command the player's paddle (physics/cmd/paddle): one at a time.
PLAYERS = ("proprio", "baseline")


def _service_names(args: argparse.Namespace, cfg: Config) -> list[str]:
    names = [n.strip() for n in args.services.split(",")] if args.services else cfg.up.services
    names = [n for n in names if n]
    known = known_services()
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise UsageError(
            f"unknown service(s) {', '.join(unknown) or '(none given)'}; "
            f"known services: {', '.join(known) or '(none yet)'}"
        )
    players = [n for n in PLAYERS if n in names]
    if len(players) > 1:
        raise UsageError(
            f"{' and '.join(players)} both command the player's paddle; start only one of them"
        )
    _check_evidence(names, cfg)
    return list(dict.fromkeys(names))


def _check_evidence(names: list[str], cfg: Config) -> None:
    """sensory and proprio.evidence must agree: level 3 listens to level 2 only with
    fovea evidence, and fovea evidence without level 2 would leave it blind; level 4
    without level 3 would have nothing to read and nobody to steer."""
    if "intero" in names and "proprio" not in names:
        raise UsageError("intero is started without proprio: level 4 reads and steers level 3")
    if "proprio" not in names:
        return
    fovea = cfg.proprio.evidence == "fovea"
    if "sensory" in names and not fovea:
        raise UsageError(
            "sensory is started but proprio.evidence is 'oracle', so level 3 would not use "
            "it; add --set proprio.evidence='fovea' (or leave sensory out)"
        )
    if fovea and "sensory" not in names:
        raise UsageError(
            "proprio.evidence is 'fovea' but sensory (and camera) are not started: level 3 "
            "would never see the ball; add camera,sensory to --services"
        )


def _child_argv(
    args: argparse.Namespace, name: str, connect: list[str], kept: Sequence[str] = ()
) -> list[str]:
    argv = [sys.executable, "-m", "aifpong.cli"]
    if args.config:
        argv += ["--config", str(Path(args.config).resolve())]
    for text in args.overrides:
        argv += ["--set", text]
    argv += list(kept)
    if args.secure:  # its identity only: the password travels in its environment
        argv += ["--set", f"bus.user='{name}'"]
    if args.log_level:
        argv += ["--log-level", args.log_level]
    argv += ["run", name]
    for endpoint in connect:
        argv += ["--connect", endpoint]
    return argv


@dataclass
class Credentials:
    """The passwords `up --secure` signs its services in with, and the file its router
    checks them against: bus.credentials_file when set (it must hold every service), else
    one made for this run with fresh random passwords in a private directory (0700, the
    file 0600), removed when the run ends, where monitor.credentials holds the monitor's
    line alone for `aifpong monitor --set bus.user=monitor`."""

    path: Path
    passwords: dict[str, str]
    run_dir: Path | None = None

    @classmethod
    def for_run(cls, bus: BusConfig, names: list[str]) -> Credentials:
        if bus.credentials_file:
            path = repo_path(bus.credentials_file)
            passwords = read_credentials(path)
            missing = [name for name in names if name not in passwords]
            if missing:
                raise ConfigError(
                    f"config key 'bus.credentials_file': {path} holds no password for "
                    f"{', '.join(missing)} (one user:password line per service)"
                )
            return cls(path, passwords)
        run_dir = Path(tempfile.mkdtemp(prefix="aifpong-secure-"))
        passwords = new_passwords([*names, MONITOR])
        write_credentials(run_dir / "monitor.credentials", {MONITOR: passwords[MONITOR]})
        return cls(write_credentials(run_dir / "credentials", passwords), passwords, run_dir)

    def router_bus(self, bus: BusConfig) -> BusConfig:
        """The router's bus settings: the secured zenoh config (unless bus.router_config
        names another) checking clients against this file."""
        router_config = bus.router_config or SECURE_ROUTER_CONFIG
        return dataclasses.replace(
            bus, router_config=router_config, credentials_file=str(self.path)
        )

    def summary(self) -> dict[str, Any]:
        return {
            "identities": sorted(self.passwords),
            "credentials_file": str(self.path),
            "generated": self.run_dir is not None,
        }

    def close(self) -> None:
        """Remove what this run made (the passwords are worthless once its router is gone)."""
        if self.run_dir is not None:
            shutil.rmtree(self.run_dir, ignore_errors=True)


def _cpu_seconds() -> float:
    """CPU seconds of this process plus all its reaped children (dead or restarted ones too)."""
    t = psutil.Process().cpu_times()
    return t.user + t.system + t.children_user + t.children_system


def _own_cpu_seconds(pid: int | None = None) -> float | None:
    """User + system CPU seconds of one process (this one by default) without its
    children; None when it is gone."""
    try:
        t = psutil.Process(pid).cpu_times()
    except psutil.Error:
        return None
    return t.user + t.system


def steady_cpu_cores(
    before: dict[str, tuple[int, float | None, float]],
    after: dict[str, tuple[int, float | None, float]],
) -> dict[str, float | None]:
    """name -> CPU cores of the process between two samples (pid, CPU s, monotonic s):
    (cpu_after - cpu_before) / (t_after - t_before); None for a process that changed (a
    restart), vanished, or was not sampled twice."""
    cores: dict[str, float | None] = {}
    for name, (pid, cpu, t) in after.items():
        pid0, cpu0, t0 = before.get(name, (None, None, t))
        same = pid == pid0 and cpu is not None and cpu0 is not None and t > t0
        cores[name] = (cpu - cpu0) / (t - t0) if same else None
    return cores


class Run:
    """One `up` run: the router, the supervisor, the watcher and the optional display."""

    def __init__(self, args: argparse.Namespace, cfg: Config) -> None:
        self.args, self.cfg = args, cfg
        self.names = _service_names(args, cfg)
        self.view: Any = None  # --view: the live page's server (aifpong.view), once started
        if getattr(args, "view", False):
            from aifpong.view import check_up_view

            check_up_view()  # a missing extra stops `up` before anything starts
        self.listen = args.listen or list(cfg.bus.router_listen)
        connect = [_connectable(ep) for ep in self.listen]
        self.log_dir = self._log_dir()
        self.run_dir = self._run_dir()
        self.credentials = self._credentials()
        kept = self._kept_settings()
        children = [
            Child(name, _child_argv(args, name, connect, kept), cfg.up.restart_backoff_s)
            for name in self.names
        ]
        if self.credentials is not None:
            for child in children:
                child.env[PASSWORD_ENV] = self.credentials.passwords[child.name]
        self.supervisor = Supervisor(cfg, children, self.log_dir)
        self.stop = threading.Event()
        self.live: Live | None = None
        self._next_refresh = 0.0
        # When every service was first alive (monotonic): the start --duration counts from.
        self.alive_since: float | None = None
        self.cpu_at_alive: dict[str, tuple[int, float | None, float]] = {}

    def _log_dir(self) -> Path | None:
        if self.args.log_dir:
            path = Path(self.args.log_dir)
            path.mkdir(parents=True, exist_ok=True)
            return path
        if not self.args.no_monitor:  # logs would tear the live table apart
            return Path(tempfile.mkdtemp(prefix="aifpong-up-"))
        return None

    def _run_dir(self) -> Path:
        """The run's folder (--run-dir, else a new runs/up-<UTC time>-<pid> under the
        repository root), made now."""
        if self.args.run_dir:
            path = Path(self.args.run_dir).resolve()
        else:
            stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
            path = repo_path(f"runs/up-{stamp}-{os.getpid()}")
        path.mkdir(parents=True, exist_ok=True)
        return path

    def _kept_settings(self) -> list[str]:
        """The --set options that keep what the run learns in its folder: level 4's
        checkpoints in <run>/intero, unless intero.checkpoint_dir is set already."""
        if self.cfg.intero.checkpoint_dir:
            return []
        return ["--set", f"intero.checkpoint_dir='{self.run_dir / 'intero'}'"]

    def _credentials(self) -> Credentials | None:
        if self.args.secure:
            if "proprio" in self.names and self.cfg.proprio.evidence == "oracle":
                # The secure router denies the agent's levels the true state the oracle reads.
                raise UsageError(
                    "--secure denies the agent's levels the world's true state, which "
                    "proprio.evidence='oracle' reads; play from vision (the default) or "
                    "leave out --secure"
                )
            return Credentials.for_run(self.cfg.bus, self.names)
        if self.cfg.bus.credentials_file:
            # The router would check clients that `up` does not sign in: none could join.
            raise UsageError("bus.credentials_file is set: add --secure to sign the services in")
        return None

    def close(self) -> None:
        if self.credentials is not None:
            self.credentials.close()

    def _on_signal(self, *_: object) -> None:
        if self.stop.is_set():
            self.supervisor.force.set()
        self.stop.set()

    def tick(self, watcher: Watcher) -> None:
        """Supervise; refresh liveliness, stats and the display when due."""
        now = time.monotonic()
        self.supervisor.supervise(now)
        if now < self._next_refresh:
            return
        period = ALIVE_PERIOD_S if self.live is None else 1.0 / self.cfg.up.monitor_rate_hz
        self._next_refresh = now + period
        state = watcher.poll()
        if self.live is not None:
            footer = f"service logs: {self.log_dir}   Ctrl-C stops everything"
            if self.view is not None:
                footer += f"   view: {self.view.url}"
            self.live.update(
                render(state.snapshot(), self.supervisor.notes(), footer), refresh=True
            )

    def wait_alive(self, watcher: Watcher) -> list[str]:
        """Supervise until every token is present; the names still missing at the timeout."""
        deadline = time.monotonic() + self.cfg.up.start_timeout_s
        missing = list(self.names)
        while not self.stop.is_set() and time.monotonic() < deadline:
            self.tick(watcher)
            alive = {n for n, v in watcher.state.services.items() if v.alive}
            missing = [n for n in self.names if n not in alive]
            if not missing:
                return []
            self.stop.wait(TICK_S)
        return [] if self.stop.is_set() else missing

    def execute(self) -> dict[str, Any]:
        started, cpu0 = time.monotonic(), _cpu_seconds()
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)
        secure = self.credentials
        router_bus = self.cfg.bus if secure is None else secure.router_bus(self.cfg.bus)
        router = open_router(router_bus, listen=self.listen)
        bus = Bus(router, self.cfg.bus.prefix, "up")
        summary: dict[str, Any] = {}
        try:
            self._start_view(router)
            watcher = Watcher(bus, self.cfg.bus.stats_period_s, tuple(self.names))
            log.info("router on %s; starting %s", ", ".join(self.listen), ", ".join(self.names))
            if secure is not None:
                log.info("secured by %s; credentials in %s", router_bus.router_config, secure.path)
            if self.log_dir is not None:
                log.info("service logs in %s", self.log_dir)
            for child in self.supervisor.children:
                self.supervisor.spawn(child)
            with self._display():
                summary = self._supervise(watcher)
            watcher.poll()
            summary.update(self._services(watcher))
        finally:
            self.supervisor.stop_all()
            if self.view is not None:
                self.view.close()
            bus.close()
            router.close()
        wall = time.monotonic() - started
        cpu = _cpu_seconds() - cpu0
        summary.update(wall_s=wall, cpu_seconds=cpu, cpu_cores=cpu / wall if wall > 0 else 0.0)
        summary["run_dir"] = str(self.run_dir)
        return summary

    def _start_view(self, router: Any) -> None:
        """--view: serve the live page against this router before any child starts, so a
        port in use stops `up` at once (UsageError, exit 2)."""
        if not getattr(self.args, "view", False):
            return
        from aifpong.view import serve_live

        self.view = serve_live(self.cfg, router, self.args.view_port)
        log.info("view on %s", self.view.url)

    def _supervise(self, watcher: Watcher) -> dict[str, Any]:
        missing = self.wait_alive(watcher)
        if missing:
            error = f"not alive after {self.cfg.up.start_timeout_s:g} s: {', '.join(missing)}"
            log.error(error)
            return {"ok": False, "error": error, "duration_s": 0.0}
        log.info("all services alive")
        self.cpu_at_alive = self._cpu_sample()
        run_start = self.alive_since = time.monotonic()
        end = None if self.args.duration is None else run_start + self.args.duration
        while not self.stop.is_set() and (end is None or time.monotonic() < end):
            self.tick(watcher)
            self.stop.wait(TICK_S)
        return {"ok": True, "duration_s": time.monotonic() - run_start}

    @contextlib.contextmanager
    def _display(self):
        if self.args.no_monitor:
            yield
            return
        console = Console(file=sys.stdout, width=console_width())
        with Live(console=console, auto_refresh=False) as live:
            self.live = live
            try:
                yield
            finally:
                self.live = None

    def _cpu_sample(self) -> dict[str, tuple[int, float | None, float]]:
        """(pid, CPU s, monotonic s) of each running child and of `up` itself (with the
        router it hosts, and the watcher)."""
        now = time.monotonic()
        sample = {"up": (os.getpid(), _own_cpu_seconds(), now)}
        for child in self.supervisor.children:
            if child.running:
                sample[child.name] = (child.proc.pid, _own_cpu_seconds(child.proc.pid), now)
        return sample

    def _services(self, watcher: Watcher) -> dict[str, Any]:
        snapshot = watcher.state.snapshot()
        game = snapshot["game"]
        # CPU from "all alive" to now: the steady state, without the start-up's imports.
        cores = steady_cpu_cores(self.cpu_at_alive, self._cpu_sample())
        services = {}
        for child in self.supervisor.children:
            view = snapshot["services"].get(child.name, {})
            services[child.name] = {
                "alive": bool(view.get("alive")) and child.running,
                "rate_hz": view.get("rate_hz"),
                "out_hz": _rates(view, "out"),
                "in_hz": _rates(view, "in"),
                "restarts": child.restarts,
                "exit_codes": list(child.exit_codes),
                "pid": child.proc.pid if child.proc is not None else None,
                "cpu_cores": cores.get(child.name),
            }
        steady = [c for c in cores.values() if c is not None]
        return {
            "steady_cpu_cores": sum(steady) if len(steady) == len(cores) > 1 else None,
            "up_cpu_cores": cores.get("up"),
            "score": game.get("score"),
            "hit_rate": game.get("hit_rate"),
            "physics_realtime_ratio": realtime_ratio(snapshot["services"].get("physics", {})),
            "hits": game.get("hits"),
            "misses": game.get("misses"),
            "services": services,
            "prefix": self.cfg.bus.prefix,
            "router": self.listen,
            "secure": None if self.credentials is None else self.credentials.summary(),
            "log_dir": None if self.log_dir is None else str(self.log_dir),
        }


def _rates(view: dict[str, Any], direction: str) -> dict[str, float | None]:
    """topic -> rate (Hz) of a service's inputs ("in") or outputs ("out"), stats aside."""
    return {
        topic: info.get("rate_hz")
        for topic, info in (view.get("topics") or {}).items()
        if info.get("dir") == direction and not topic.endswith("/stats")
    }


def realtime_ratio(physics: dict[str, Any]) -> float | None:
    """Sim time over wall time of the physics service since it started (1.0 = real time)."""
    sim_time, uptime = physics.get("extra", {}).get("sim_time"), physics.get("uptime_s")
    if sim_time is None or not uptime:
        return None
    return sim_time / uptime


def run(args: argparse.Namespace, cfg: Config) -> int:
    """`aifpong up`: run, then print the JSON summary; exit 1 if the start failed. Levels
    1+2 need the vision model: it is trained first when missing (about a minute, once)."""
    run = Run(args, cfg)
    try:
        if "sensory" in run.names:
            from aifpong.vision import ensure_default_model

            ensure_default_model(cfg)
        summary = run.execute()
    finally:
        run.close()
    print(json.dumps(summary), flush=True)
    return 0 if summary.get("ok") else 1
