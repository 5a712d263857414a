"""`aifpong bench`: one run that measures every hot path and prints the numbers.

- ``raw_mujoco_steps_per_s``: a bare Python loop of ``mj_step`` on the world model with the
  ball in play (the limit any physics service can reach from Python);
  ``raw_mujoco_nstep_steps_per_s`` the same steps batched inside MuJoCo (``nstep``).
- ``physics_steps_per_s``: the physics core (rules, opponent, state messages) ticked at its
  state rate, MuJoCo steps per wall second; ``physics_vs_raw`` their ratio. Both are the
  best of three interleaved rounds (the machine is shared; the best round is the least
  disturbed one).
- ``render_ms``, ``wavedec_ms``, ``fovea_sample_us``: the camera's pipeline per frame/sample.
- ``bus_loop_latency_ms_p50/p99``: physics state -> baseline command -> physics, over a real
  router with physics and baseline as subprocesses, matched by the sim-time stamp t the
  command carries back; measured by the physics node (wall time from the state's put to the
  command's arrival).
- the level sections' figures (their own modules: ``bench_vision``, ``bench_discrete``,
  ``bench_continuous``, ``bench_proprio``, ``bench_sensory``, ``bench_intero``) and
  ``latency_<hop>_ms_p50/p99`` along the whole hierarchy in real time
  (``bench_hierarchy``: physics state -> camera -> sensory -> proprio -> the command in
  force, and level 4's loop).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from shared.config import Config


def bench_raw_mujoco(cfg: Config, steps: int) -> dict[str, float]:
    """Steps per second of a bare mj_step loop, single calls and batched."""
    import mujoco

    from shared import world

    model = world.build_model(cfg.physics, cfg.opponent)
    layout = world.Layout.of(model)
    out = {}
    for label, batch in (("raw_mujoco_steps_per_s", 1), ("raw_mujoco_nstep_steps_per_s", 100)):
        data = mujoco.MjData(model)
        data.qvel[layout.ball_x], data.qvel[layout.ball_y] = -1.5, 0.9
        start = time.perf_counter()
        if batch == 1:
            for _ in range(steps):
                mujoco.mj_step(model, data)
        else:
            for _ in range(steps // batch):
                mujoco.mj_step(model, data, nstep=batch)
        out[label] = steps / (time.perf_counter() - start)
    return out


def bench_physics_core(cfg: Config, sim_seconds: float) -> float:
    """MuJoCo steps per wall second of the physics core ticked at its state rate."""
    from services.physics.core import PhysicsCore

    core = PhysicsCore(cfg)
    period = 1.0 / core.rate_hz
    n_ticks = int(sim_seconds / period)
    start = time.perf_counter()
    for i in range(1, n_ticks + 1):
        core.tick(i * period)
    wall = time.perf_counter() - start
    return n_ticks * period / cfg.physics.timestep / wall


def bench_physics(cfg: Config, steps: int, rounds: int = 3) -> dict[str, float]:
    """Raw MuJoCo and the physics core, interleaved over rounds, best round of each.

    On a shared machine a round can be slowed by anything else running; the best of
    interleaved rounds compares the two under the same conditions.
    """
    best: dict[str, float] = {}
    for _ in range(rounds):
        figures = bench_raw_mujoco(cfg, steps // rounds)
        figures["physics_steps_per_s"] = bench_physics_core(
            cfg, steps // rounds * cfg.physics.timestep
        )
        for key, value in figures.items():
            best[key] = max(best.get(key, 0.0), value)
    return best


def bench_camera(cfg: Config, frames: int, samples: int) -> dict[str, float]:
    """Render ms per grey frame (pose set, scene updated, drawn, read back, made grey),
    wavedec2 ms per frame, foveal sample us per sample."""
    import mujoco

    from shared import geometry as geo
    from shared import world
    from shared.vision import render, wavelets

    model = world.build_model(cfg.physics, cfg.opponent)
    data = mujoco.MjData(model)
    layout = world.Layout.of(model)
    renderer = render.FrameRenderer(model)
    rng = np.random.default_rng(0)
    balls = rng.uniform(-0.9, 0.9, size=(frames, 2)) * [geo.FIELD_HALF_X, geo.FIELD_HALF_Y]
    try:
        renderer.grey(data)  # the first frame pays for the GL context
        start = time.perf_counter()
        for x, y in balls:  # every frame differs: the ball moves
            data.qpos[layout.ball_x], data.qpos[layout.ball_y] = x, y
            mujoco.mj_forward(model, data)
            image = renderer.grey(data)
        render_ms = (time.perf_counter() - start) / frames * 1e3
    finally:
        renderer.close()
    start = time.perf_counter()
    for _ in range(frames):
        pyr = wavelets.pyramid(image)
    wavedec_ms = (time.perf_counter() - start) / frames * 1e3
    eyes = rng.uniform(-1, 1, size=(samples, 2))
    acuities = rng.integers(1, 6, size=samples)
    start = time.perf_counter()
    for (nx, ny), h in zip(eyes, acuities, strict=True):
        wavelets.foveal_sample(pyr, float(nx), float(ny), int(h))
    fovea_us = (time.perf_counter() - start) / samples * 1e6
    return {"render_ms": render_ms, "wavedec_ms": wavedec_ms, "fovea_sample_us": fovea_us}


@contextlib.contextmanager
def running_services(cfg: Config, names: Sequence[str], config_args: list[str]) -> Iterator[Any]:
    """A router in this process and ``names`` as ``aifpong run`` subprocesses connected to
    it; yields this process's Bus on it. Everything is stopped at the end."""
    from shared.bus import Bus, open_router, open_session

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    router = open_router(cfg.bus, listen=[endpoint])
    session = open_session(cfg.bus, connect=[endpoint])
    bus = Bus(session, cfg.bus.prefix, "bench")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "aifpong.cli", *config_args, "run", name, "--connect", endpoint],
            stdout=subprocess.DEVNULL,
            start_new_session=True,
        )
        for name in names
    ]
    try:
        yield bus
    finally:
        for proc in procs:
            _stop(proc)
        bus.close()
        session.close()
        router.close()


def bench_bus_loop(cfg: Config, seconds: float, config_args: list[str]) -> dict[str, Any]:
    """Loop latency physics -> baseline -> physics over a real router (subprocesses)."""
    from shared.messages import Stats
    from shared.service import Subscription

    with running_services(cfg, ("physics", "baseline"), config_args) as bus:
        stats_inbox = bus.subscribe("physics/stats", Subscription(Stats, latest=True))
        time.sleep(seconds)
        last: Stats | None = None
        deadline = time.monotonic() + 3 * cfg.bus.stats_period_s + 2
        while time.monotonic() < deadline:
            got = bus.receive(stats_inbox)
            if got:
                last = got[-1][0]
                break
            time.sleep(0.05)
    if last is None:
        raise RuntimeError("no physics/stats arrived: did the physics service start?")
    return {
        "bus_loop_latency_ms_p50": last.extra.get("loop_latency_ms_p50"),
        "bus_loop_latency_ms_p99": last.extra.get("loop_latency_ms_p99"),
        "bus_physics_rate_hz": last.rate_hz,
    }


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, 15)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_bench(cfg: Config, quick: bool, config_args: list[str], progress: bool) -> dict[str, Any]:
    """Every figure of the benchmark, measured in one run."""
    steps = 20_000 if quick else 200_000
    sections = [
        ("raw MuJoCo and the physics core", lambda: bench_physics(cfg, steps)),
        ("camera", lambda: bench_camera(cfg, 50 if quick else 500, 2000 if quick else 20000)),
        ("bus loop", lambda: bench_bus_loop(cfg, 3.0 if quick else 8.0, config_args)),
        ("vision recognition", lambda: _section("bench_vision", "bench_vision")(cfg, quick)),
        ("discrete engine vs pymdp", lambda: _section("bench_discrete", "bench_discrete")(quick)),
        ("generalised filter", lambda: _section("bench_continuous", "bench_continuous")(quick)),
        ("level 3 (proprio)", lambda: _section("bench_proprio", "bench_proprio")(cfg, quick)),
        ("levels 1+2 (sensory)", lambda: _section("bench_sensory", "bench_sensory")(cfg, quick)),
        ("level 4 (intero)", lambda: _section("bench_intero", "bench_intero")(cfg, quick)),
        (
            "the hierarchy in real time (latency)",
            lambda: _section("bench_hierarchy", "bench_hierarchy")(cfg, quick, config_args),
        ),
    ]
    out: dict[str, Any] = {}
    for label, fn in sections:
        if progress:
            print(f"bench: {label} ...", file=sys.stderr, flush=True)
        out.update(fn())
    out["physics_vs_raw"] = out["physics_steps_per_s"] / out["raw_mujoco_steps_per_s"]
    return {key: _round(value) for key, value in out.items()}


def oracle_evidence(cfg: Config) -> Config:
    """cfg with level 3 on the true ball (proprio.evidence = oracle): the level benches
    record real play without the camera and level 2."""
    return dataclasses.replace(cfg, proprio=dataclasses.replace(cfg.proprio, evidence="oracle"))


def replay_seconds(core: Any, topic: str, schema: type, payloads: list[bytes]) -> float:
    """Mean wall seconds per payload for a core fed recorded messages: decode, handle,
    tick at the message's t, encode what it returns (a level's whole step)."""
    from shared.messages import decode, encode

    start = time.perf_counter()
    for payload in payloads:
        msg = decode(payload, schema)
        core.handle(topic, msg)
        for _topic, out in core.tick(msg.t):
            encode(out)
    return (time.perf_counter() - start) / len(payloads)


def _section(module: str, function: str) -> Callable[..., dict[str, Any]]:
    """A bench section of its own module (imported late: pymdp and jax are heavy)."""
    return getattr(importlib.import_module(f"aifpong.{module}"), function)


def _round(value: Any) -> Any:
    return round(value, 4) if isinstance(value, float) else value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")


def run(args: argparse.Namespace) -> int:
    """Entry of `aifpong bench`; args.cfg is the validated config (set by the CLI)."""
    cfg = args.cfg
    config_args = ([f"--config={args.config}"] if args.config else []) + [
        f"--set={item}" for item in args.set
    ]
    result = run_bench(cfg, args.quick, config_args, progress=not args.json)
    if args.json:
        print(json.dumps(result))
    else:
        from rich.console import Console
        from rich.table import Table

        table = Table(title="aifpong bench")
        table.add_column("figure")
        table.add_column("value", justify="right")
        for key, value in result.items():
            table.add_row(key, f"{value:,.4g}" if isinstance(value, float) else str(value))
        Console().print(table)
    return 0
