"""`aifpong soak`: the stack of `aifpong up`, run long and sampled, to see what drifts.

The router and the services start as under `up` (its Run: the same supervisor, restarts
and Watcher). From the moment every service is alive, every --interval seconds one sample
is taken, per process:

- ``rss_mb``: resident memory of the service's process and any it started (psutil),
  the lowest of its readings each second since the previous sample (what the process
  keeps; ``rss_mb_peak`` the highest: what its allocator held for a while);
- ``cpu_cores``: the CPU seconds they used since the previous sample over the wall
  seconds between (a process new since then: since it started);
- ``rate_hz``: its loop rate over the same span, from two of its stats messages (loop
  iterations = rate_hz * uptime_s in each), against ``rate_target_hz``, the rate its
  configuration sets; ``out_hz``: the rates of the topics it publishes;
- ``drops_per_s``: its input drops (superseded in a latest-value inbox, or lost from a
  full queue) per second over the span; ``restarts``: how often `up` restarted it;

and the same for this process, ``soak``, which holds the router and the watcher; with the
match's hits and misses so far. Each sample is one JSON line in --out as soon as it is
taken, so a run that is stopped loses none of them.

At the end (--duration, or SIGINT/SIGTERM) the summary, from the samples at or after
--warmup: per process the RSS at the first and last of them, its growth, its slope by
least squares and its median slope (MB per hour), the mean CPU and its slope, the mean
loop rate, its lowest fraction of the target and its slope, the drops per second and
their slope, the restarts; the hit rate per --window from the start, and its slope. It
goes out as a table (stdout; stderr with --json) and as JSON (stdout with --json, and
the last line of --out). With --max-rss-slope, a process whose RSS climbs faster fails
the run (exit 1); the verdict takes the median slope (Theil-Sen) of the RSS, which a
sample or two lifted by the allocator's holding move little, where the least-squares
slope follows them.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import psutil

from aifpong.options import UsageError, non_negative_number, positive_number
from aifpong.up import Child, Run
from shared.config import Config

log = logging.getLogger("aifpong.soak")

SELF = "soak"  # the row of this process: the router and the watcher run in it
MB = 1024 * 1024
HOUR_S = 3600.0
# The run lasts this much past --duration, so the tick that takes the sample due at
# --duration (up's loop ticks every 0.1 s) falls inside it.
LAST_SAMPLE_SLACK_S = 0.5


def target_rates(cfg: Config) -> dict[str, float]:
    """The loop rate each service's core runs at: the configuration key its core reads
    its rate_hz from."""
    return {
        "physics": cfg.physics.state_rate_hz,
        "camera": cfg.camera.eye_rate_hz,
        "sensory": cfg.sensory.rate_hz,
        "proprio": cfg.proprio.rate_hz,
        "intero": cfg.intero.rate_hz,
        "baseline": cfg.baseline.rate_hz,
    }


# --- the pure part: slopes and the summary of samples ------------------------------------


def slope_per_hour(times_s: Sequence[float], values: Sequence[float | None]) -> float | None:
    """The least-squares slope of values over times (seconds), per hour; None with fewer
    than two values or no spread in time. Missing values (None) are left out."""
    pairs = [(t, v) for t, v in zip(times_s, values, strict=True) if v is not None]
    if len(pairs) < 2:
        return None
    t = [p[0] for p in pairs]
    v = [p[1] for p in pairs]
    t_mean, v_mean = sum(t) / len(t), sum(v) / len(v)
    spread = sum((x - t_mean) ** 2 for x in t)
    if spread <= 0:
        return None
    covariance = sum((x - t_mean) * (y - v_mean) for x, y in zip(t, v, strict=True))
    return covariance / spread * HOUR_S


def median_slope_per_hour(times_s: Sequence[float], values: Sequence[float | None]) -> float | None:
    """The Theil-Sen slope per hour: the median of the slopes between every two values
    (None as for slope_per_hour). A few samples lifted for a while (an allocator holding
    memory it gives back later) move it little; a steady climb moves it fully."""
    pairs = [(t, v) for t, v in zip(times_s, values, strict=True) if v is not None]
    slopes = sorted(
        (v2 - v1) / (t2 - t1)
        for i, (t1, v1) in enumerate(pairs)
        for t2, v2 in pairs[i + 1 :]
        if t2 != t1
    )
    if not slopes:
        return None
    mid = len(slopes) // 2
    median = slopes[mid] if len(slopes) % 2 else (slopes[mid - 1] + slopes[mid]) / 2
    return median * HOUR_S


def _mean(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None


def _round(value: Any, digits: int = 4) -> Any:
    return round(value, digits) if isinstance(value, float) else value


def process_summary(rows: Sequence[tuple[float, dict[str, Any]]]) -> dict[str, Any]:
    """One process's figures from its (t_s, sample) rows after the warm-up."""
    times = [t for t, _ in rows]

    def series(key: str) -> list[float | None]:
        return [row.get(key) for _, row in rows]

    rss = series("rss_mb")
    known_rss = [v for v in rss if v is not None]
    rate, target = series("rate_hz"), _mean(series("rate_target_hz"))
    fractions = [r / target for r in rate if r is not None and target]
    return {
        "samples": len(rows),
        "rss_mb_first": known_rss[0] if known_rss else None,
        "rss_mb_last": known_rss[-1] if known_rss else None,
        "rss_growth_mb": known_rss[-1] - known_rss[0] if known_rss else None,
        "rss_slope_mb_per_h": slope_per_hour(times, rss),
        "rss_median_slope_mb_per_h": median_slope_per_hour(times, rss),
        "rss_peak_mb": max((v for v in series("rss_mb_peak") if v is not None), default=None),
        "cpu_cores_mean": _mean(series("cpu_cores")),
        "cpu_slope_cores_per_h": slope_per_hour(times, series("cpu_cores")),
        "rate_hz_mean": _mean(rate),
        "rate_target_hz": target,
        "rate_fraction_min": min(fractions) if fractions else None,
        "rate_slope_hz_per_h": slope_per_hour(times, rate),
        "drops_per_s_mean": _mean(series("drops_per_s")),
        "drops_slope_per_s_per_h": slope_per_hour(times, series("drops_per_s")),
        "restarts": max((row.get("restarts") or 0 for _, row in rows), default=0),
    }


def hit_windows(samples: Sequence[dict[str, Any]], window_s: float) -> list[dict[str, Any]]:
    """Hits, misses and the hit rate in each window of window_s from the first sample
    (the last window may be shorter), from the running counts the samples carry."""
    counted = [s for s in samples if s.get("hits") is not None and s.get("misses") is not None]
    if len(counted) < 2:
        return []
    windows = []
    start = counted[0]
    end_t = counted[-1]["t_s"]
    k = 1
    while start["t_s"] < end_t:
        edge = counted[0]["t_s"] + k * window_s
        inside = [s for s in counted if start["t_s"] < s["t_s"] <= edge + 1e-6]
        k += 1
        if not inside:
            continue
        end = inside[-1]
        hits, misses = end["hits"] - start["hits"], end["misses"] - start["misses"]
        tries = hits + misses
        windows.append(
            {
                "from_s": start["t_s"],
                "to_s": end["t_s"],
                "hits": hits,
                "misses": misses,
                "hit_rate": hits / tries if tries else None,
            }
        )
        start = end
    return windows


def summarise(
    samples: Sequence[dict[str, Any]],
    warmup_s: float,
    window_s: float,
    max_rss_slope: float | None = None,
) -> dict[str, Any]:
    """The soak's summary (see the module doc) from its samples, each
    ``{"t_s", "processes": {name: {...}}, "hits", "misses"}``. ``leaks`` names the
    processes whose median RSS slope exceeds max_rss_slope (MB per hour; None: no
    bound)."""
    after = [s for s in samples if s["t_s"] >= warmup_s]
    names = list(dict.fromkeys(name for s in samples for name in s["processes"]))
    processes = {
        name: process_summary(
            [(s["t_s"], s["processes"][name]) for s in after if name in s["processes"]]
        )
        for name in names
    }
    # Restarts count over the whole run, warm-up included.
    for name in names:
        seen = [
            s["processes"][name].get("restarts") or 0 for s in samples if name in s["processes"]
        ]
        processes[name]["restarts"] = max(seen, default=0)
    windows = hit_windows(samples, window_s)
    counted = [s for s in samples if s.get("hits") is not None]
    hits = counted[-1]["hits"] - counted[0]["hits"] if counted else 0
    misses = counted[-1]["misses"] - counted[0]["misses"] if counted else 0
    leaks = []
    if max_rss_slope is not None:
        leaks = [
            name
            for name, p in processes.items()
            if (p["rss_median_slope_mb_per_h"] or 0.0) > max_rss_slope
        ]
    return {
        "samples": len(samples),
        "span_s": samples[-1]["t_s"] - samples[0]["t_s"] if samples else 0.0,
        "warmup_s": warmup_s,
        "window_s": window_s,
        "processes": {n: {k: _round(v) for k, v in p.items()} for n, p in processes.items()},
        "hits": hits,
        "misses": misses,
        "hit_rate": hits / (hits + misses) if hits + misses else None,
        "hit_rate_windows": [{k: _round(v) for k, v in w.items()} for w in windows],
        "hit_rate_slope_per_h": _round(
            slope_per_hour(
                [(w["from_s"] + w["to_s"]) / 2 for w in windows], [w["hit_rate"] for w in windows]
            )
        ),
        "max_rss_slope_mb_per_h": max_rss_slope,
        "leaks": leaks,
    }


# --- sampling the processes and their stats ------------------------------------------------


def _processes(pid: int, tree: bool) -> list[psutil.Process]:
    """A process, and with ``tree`` every process below it."""
    proc = psutil.Process(pid)
    return [proc, *proc.children(recursive=True)] if tree else [proc]


def _rss_mb(pid: int, tree: bool) -> float | None:
    """Resident memory (MB) of a process (and, with ``tree``, its descendants); None when
    it is gone."""
    total = 0.0
    try:
        procs = _processes(pid, tree)
    except psutil.Error:
        return None
    for proc in procs:
        try:
            total += proc.memory_info().rss / MB
        except psutil.Error:  # a descendant that ended meanwhile
            continue
    return total


def _cpu_s(pid: int, tree: bool) -> tuple[float, float] | None:
    """(user + system CPU seconds, start time) of a process (and, with ``tree``, its
    descendants); None when it is gone."""
    try:
        procs = _processes(pid, tree)
        start = procs[0].create_time()
    except psutil.Error:
        return None
    cpu = 0.0
    for proc in procs:
        try:
            times = proc.cpu_times()
            cpu += times.user + times.system
        except psutil.Error:
            continue
    return cpu, start


class Sampler:
    """Takes the samples: keeps each process's previous CPU and stats figures, so each
    sample holds what happened since the one before, and its memory readings in between.

    Memory is read every READ_PERIOD_S, not only at the sample: a process's RSS moves by
    what its allocator holds for a while and gives back (sensory's swings by about 15 MB
    within seconds), so a sample reports the interval's lowest reading, ``rss_mb`` (what
    the process keeps; a leak lifts it), and its highest, ``rss_mb_peak``.
    """

    READ_PERIOD_S = 1.0

    def __init__(self, cfg: Config) -> None:
        self.targets = target_rates(cfg)
        self._cpu: dict[str, tuple[int, float, float]] = {}  # name -> (pid, cpu s, wall)
        self._loop: dict[str, tuple[Any, float, float, int]] = {}  # (pid, iters, up, drops)
        self._rss: dict[str, list[float]] = {}  # the readings since the last sample
        self._next_read = 0.0

    @staticmethod
    def pids(children: Sequence[Child]) -> dict[str, int | None]:
        """Each service's current pid (None while it is down), and this process's."""
        pids = {c.name: c.proc.pid if c.running else None for c in children}
        return {**pids, SELF: os.getpid()}

    def read_memory(self, children: Sequence[Child], now: float | None = None) -> None:
        """Note every process's RSS, at most every READ_PERIOD_S (monotonic ``now``)."""
        now = time.monotonic() if now is None else now
        if now < self._next_read:
            return
        self._next_read = now + self.READ_PERIOD_S
        for name, pid in self.pids(children).items():
            rss = None if pid is None else _rss_mb(pid, tree=name != SELF)
            if rss is not None:
                self._rss.setdefault(name, []).append(rss)

    def _process(self, name: str, pid: int | None, now: float) -> dict[str, Any]:
        readings = self._rss.pop(name, [])
        row: dict[str, Any] = {
            "pid": pid,
            "rss_mb": min(readings) if readings else None,
            "rss_mb_peak": max(readings) if readings else None,
            "cpu_cores": None,
        }
        got = None if pid is None else _cpu_s(pid, tree=name != SELF)
        if got is None:
            self._cpu.pop(name, None)
            return row
        cpu, start = got
        previous = self._cpu.get(name)
        if previous is not None and previous[0] == pid and now > previous[2]:
            row["cpu_cores"] = (cpu - previous[1]) / (now - previous[2])
        elif now > start:
            row["cpu_cores"] = cpu / (now - start)
        self._cpu[name] = (pid, cpu, now)
        return row

    def _stats(self, name: str, view: dict[str, Any]) -> dict[str, Any]:
        """Loop rate and drops per second since the previous sample, from the service's
        newest stats (None without two stats of one process, or none newer)."""
        row: dict[str, Any] = {
            "rate_hz": None,
            "rate_target_hz": self.targets.get(name),
            "drops_per_s": None,
            "out_hz": {},
        }
        rate, uptime = view.get("rate_hz"), view.get("uptime_s")
        if rate is None or not uptime:
            return row
        topics = view.get("topics") or {}
        row["out_hz"] = {
            topic: t.get("rate_hz")
            for topic, t in topics.items()
            if t.get("dir") == "out" and not topic.endswith("/stats")
        }
        stats_pid = (view.get("extra") or {}).get("pid")
        iterations = rate * uptime
        drops = sum(int(t.get("drops") or 0) for t in topics.values() if t.get("dir") == "in")
        previous = self._loop.get(name)
        if previous is not None and previous[0] == stats_pid and uptime > previous[2]:
            span = uptime - previous[2]
            row["rate_hz"] = (iterations - previous[1]) / span
            row["drops_per_s"] = (drops - previous[3]) / span
        if previous is None or previous[0] != stats_pid or uptime > previous[2]:
            self._loop[name] = (stats_pid, iterations, uptime, drops)
        return row

    def sample(
        self, t_s: float, children: Sequence[Child], snapshot: dict[str, Any]
    ) -> dict[str, Any]:
        """One sample at t_s (seconds since every service was alive)."""
        self._next_read = 0.0
        self.read_memory(children)  # the reading at the sample itself
        now = time.time()
        services = snapshot.get("services", {})
        pids = self.pids(children)
        processes: dict[str, dict[str, Any]] = {}
        for child in children:
            row = self._process(child.name, pids[child.name], now)
            row.update(self._stats(child.name, services.get(child.name, {})))
            row["restarts"] = child.restarts
            row["alive"] = bool(services.get(child.name, {}).get("alive")) and child.running
            processes[child.name] = row
        processes[SELF] = {**self._process(SELF, pids[SELF], now), "restarts": 0}
        game = snapshot.get("game", {})
        return {
            "t_s": round(t_s, 3),
            "wall_time": round(now, 3),
            "processes": {n: {k: _round(v) for k, v in p.items()} for n, p in processes.items()},
            "hits": game.get("hits"),
            "misses": game.get("misses"),
            "score": game.get("score"),
        }


# --- the run -------------------------------------------------------------------------------


class SoakRun(Run):
    """up's Run that also takes a sample every interval_s once every service is alive,
    handing each to on_sample."""

    def __init__(self, args: argparse.Namespace, cfg: Config, on_sample: Any) -> None:
        super().__init__(args, cfg)
        self.interval_s = args.interval
        self.sampler = Sampler(cfg)
        self.on_sample = on_sample
        self.samples: list[dict[str, Any]] = []
        self._next_s = 0.0

    def tick(self, watcher: Any) -> None:
        super().tick(watcher)
        if self.alive_since is None:
            return
        self.sampler.read_memory(self.supervisor.children)
        elapsed = time.monotonic() - self.alive_since
        if elapsed < self._next_s:
            return
        state = watcher.poll()
        sample = self.sampler.sample(elapsed, self.supervisor.children, state.snapshot())
        self.samples.append(sample)
        self.on_sample(sample)
        while self._next_s <= elapsed:
            self._next_s += self.interval_s


def check_arguments(args: argparse.Namespace) -> None:
    """UsageError for a soak that could not say anything: the warm-up must leave at least
    two samples for the slopes, and a window must hold at least one interval."""
    if args.warmup >= args.duration:
        raise UsageError(
            f"--warmup {args.warmup:g} is not shorter than --duration {args.duration:g}: "
            "nothing would be measured after it"
        )
    first = math.ceil(args.warmup / args.interval - 1e-9)
    last = math.floor(args.duration / args.interval + 1e-9)
    if last - first + 1 < 2:
        raise UsageError(
            f"--interval {args.interval:g} leaves fewer than two samples between --warmup "
            f"{args.warmup:g} and --duration {args.duration:g}: a slope needs two"
        )
    if args.window < args.interval:
        raise UsageError(
            f"--window {args.window:g} is shorter than --interval {args.interval:g}: "
            "a window would hold no sample"
        )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of `aifpong soak`."""
    parser.add_argument(
        "--duration",
        type=positive_number,
        default=3600.0,
        metavar="S",
        help="how long to run once every service is alive (default 3600)",
    )
    parser.add_argument(
        "--interval",
        type=positive_number,
        default=60.0,
        metavar="S",
        help="seconds between two samples (default 60)",
    )
    parser.add_argument(
        "--warmup",
        type=non_negative_number,
        default=300.0,
        metavar="S",
        help="samples before this (s) are left out of the slopes and means (default 300)",
    )
    parser.add_argument(
        "--window",
        type=positive_number,
        default=600.0,
        metavar="S",
        help="the hit rate is given per window of S seconds (default 600)",
    )
    parser.add_argument(
        "--out", metavar="FILE", help="write every sample as a JSON line as it is taken"
    )
    parser.add_argument(
        "--json", action="store_true", help="the summary as JSON on stdout (the table on stderr)"
    )
    parser.add_argument(
        "--max-rss-slope",
        type=positive_number,
        metavar="MB_PER_H",
        help="fail (exit 1) when a process's RSS grows faster than this after the warm-up",
    )
    parser.add_argument(
        "--services", metavar="A,B,C", help="comma-separated services (default: up.services)"
    )
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="where the router listens (default: bus.router_listen); repeatable",
    )
    parser.add_argument(
        "--log-dir",
        metavar="DIR",
        help="each service's log in DIR/<name>.log (default: a new temporary directory)",
    )
    parser.add_argument(
        "--run-dir",
        metavar="DIR",
        help="where the run keeps what it learns (as `up --run-dir`)",
    )
    parser.epilog = (
        "Starts what `aifpong up` starts, without the live table, and samples every "
        "process (the services and this one, which holds the router) each --interval. "
        "SIGINT stops it early; the summary covers the samples taken."
    )


def run(args: argparse.Namespace) -> int:
    """`aifpong soak`: 0 when it ran and no process exceeded --max-rss-slope, 1 if not."""
    check_arguments(args)
    from aifpong.vision import ensure_default_model  # after the check: it loads OpenGL

    cfg = args.cfg
    args.no_monitor, args.secure, args.view = True, False, False
    if args.log_dir is None:
        args.log_dir = tempfile.mkdtemp(prefix="aifpong-soak-")
    soak_duration = args.duration
    args.duration = soak_duration + LAST_SAMPLE_SLACK_S
    out: IO[str] | None = None

    def on_sample(sample: dict[str, Any]) -> None:
        if out is not None:
            _write(out, {"kind": "sample", **sample})
        log.info("soak: %s", sample_line(sample))

    soak = SoakRun(args, cfg, on_sample)  # refuses bad services before anything starts
    out = _open_out(args.out)
    try:
        if "sensory" in soak.names:
            ensure_default_model(cfg)
        log.info(
            "soak: %g s, a sample every %g s, warm-up %g s; service logs in %s",
            soak_duration,
            args.interval,
            args.warmup,
            args.log_dir,
        )
        if out is not None:
            params = {"duration_s": soak_duration, "interval_s": args.interval}
            params.update(warmup_s=args.warmup, window_s=args.window, services=soak.names)
            _write(out, {"kind": "start", **params})
        result = soak.execute()
    finally:
        soak.close()
    summary = summarise(soak.samples, args.warmup, args.window, args.max_rss_slope)
    summary.update(
        ok=bool(result.get("ok")) and not summary["leaks"],
        started=bool(result.get("ok")),
        error=result.get("error"),
        duration_s=round(result.get("duration_s", 0.0), 3),
        interrupted=bool(result.get("ok")) and result.get("duration_s", 0.0) < soak_duration,
        interval_s=args.interval,
        score=result.get("score"),
        physics_realtime_ratio=_round(result.get("physics_realtime_ratio")),
        cpu_cores=_round(result.get("cpu_cores")),
        run_dir=result.get("run_dir"),
        log_dir=args.log_dir,
        out=args.out,
    )
    if out is not None:
        _write(out, {"kind": "summary", **summary})
        out.close()
    print_table(summary, sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(summary), flush=True)
    return 0 if summary["ok"] else 1


def _open_out(path: str | None) -> IO[str] | None:
    if path is None:
        return None
    target = Path(path)
    if not target.parent.is_dir():
        raise UsageError(f"--out {path}: no such directory {target.parent}")
    return open(target, "w", buffering=1)  # closed at the end of run()


def _write(out: IO[str], record: dict[str, Any]) -> None:
    out.write(json.dumps(record) + "\n")
    out.flush()


def sample_line(sample: dict[str, Any]) -> str:
    """One sample in a line: per process RSS, CPU and loop rate; the running score."""
    parts = [f"t={sample['t_s']:.0f} s"]
    for name, p in sample["processes"].items():
        rss = "-" if p.get("rss_mb") is None else f"{p['rss_mb']:.0f} MB"
        cpu = "-" if p.get("cpu_cores") is None else f"{p['cpu_cores']:.2f}"
        rate = "" if p.get("rate_hz") is None else f" {p['rate_hz']:.0f} Hz"
        parts.append(f"{name} {rss} {cpu} cores{rate}")
    if sample.get("hits") is not None:
        parts.append(f"hits {sample['hits']}, misses {sample['misses']}")
    return " | ".join(parts)


def _num(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def print_table(summary: dict[str, Any], stream: IO[str]) -> None:
    """The summary as two tables: the processes, and the hit rate per window."""
    from rich.console import Console
    from rich.table import Table

    console = Console(file=stream, width=None if stream.isatty() else 160)
    title = (
        f"aifpong soak: {summary['samples']} samples over {summary['span_s']:.0f} s; "
        f"figures from t >= {summary['warmup_s']:g} s"
    )
    table = Table(title=title, header_style="bold")
    columns = (
        "process",
        "RSS MB first→last",
        "growth MB",
        "MB/h lsq",
        "MB/h median",
        "CPU cores",
        "CPU /h",
        "loop Hz",
        "target Hz",
        "min frac",
        "drops/s",
        "restarts",
    )
    for name in columns:
        table.add_column(name, justify="left" if name == "process" else "right")
    for name, p in summary["processes"].items():
        first, last = p["rss_mb_first"], p["rss_mb_last"]
        table.add_row(
            name,
            f"{_num(first, '.1f')}→{_num(last, '.1f')}",
            _num(p["rss_growth_mb"], "+.1f"),
            _num(p["rss_slope_mb_per_h"], "+.1f"),
            _num(p["rss_median_slope_mb_per_h"], "+.1f"),
            _num(p["cpu_cores_mean"], ".3f"),
            _num(p["cpu_slope_cores_per_h"], "+.3f"),
            _num(p["rate_hz_mean"], ".1f"),
            _num(p["rate_target_hz"], "g"),
            _num(p["rate_fraction_min"], ".3f"),
            _num(p["drops_per_s_mean"], ".1f"),
            str(p["restarts"]),
        )
    console.print(table)
    hits = Table(title="hit rate per window", header_style="bold")
    for name in ("from s", "to s", "hits", "misses", "hit rate"):
        hits.add_column(name, justify="right")
    for w in summary["hit_rate_windows"]:
        hits.add_row(
            f"{w['from_s']:.0f}",
            f"{w['to_s']:.0f}",
            str(w["hits"]),
            str(w["misses"]),
            _num(w["hit_rate"], ".3f"),
        )
    console.print(hits)
    rate = _num(summary["hit_rate"], ".3f")
    slope = _num(summary["hit_rate_slope_per_h"], "+.3f")
    line = f"hit rate {rate} ({summary['hits']} hits, {summary['misses']} misses), slope {slope}/h"
    if summary.get("max_rss_slope_mb_per_h") is not None:
        leaks = ", ".join(summary["leaks"]) or "none"
        bound = summary["max_rss_slope_mb_per_h"]
        line += f"; median RSS slope over {bound:g} MB/h: {leaks}"
    console.print(line)
