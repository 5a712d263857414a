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
- the level sections' figures (their own modules in aifpong.bench: ``vision``,
  ``discrete``, ``continuous``, ``proprio``, ``sensory``, ``intero``) and
  ``latency_<hop>_ms_p50/p99`` along the whole hierarchy in real time (``hierarchy``:
  physics state -> camera -> sensory -> proprio -> the command in force, and level 4's
  loop);
- ``sim_realtime_factor`` and ``sim_realtime_factor_oracle``: sim seconds per wall second
  of the whole hierarchy in one process (``lockstep``: from vision, and levels 3+4 on the
  true ball); ``sim_cpu_ms_per_sim_s`` and ``..._oracle`` where their CPU went, by core.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from typing import Any

import numpy as np

from aifpong.bench.common import running_services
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


def run_bench(cfg: Config, quick: bool, config_args: list[str], progress: bool) -> dict[str, Any]:
    """Every figure of the benchmark, measured in one run."""
    steps = 20_000 if quick else 200_000
    sections = [
        ("raw MuJoCo and the physics core", lambda: bench_physics(cfg, steps)),
        ("camera", lambda: bench_camera(cfg, 50 if quick else 500, 2000 if quick else 20000)),
        ("bus loop", lambda: bench_bus_loop(cfg, 3.0 if quick else 8.0, config_args)),
        # Each section's module is imported when its turn comes (pymdp and jax are heavy).
        (
            "vision recognition",
            lambda: importlib.import_module("aifpong.bench.vision").bench_vision(cfg, quick),
        ),
        (
            "discrete engine vs pymdp",
            lambda: importlib.import_module("aifpong.bench.discrete").bench_discrete(quick),
        ),
        (
            "generalised filter",
            lambda: importlib.import_module("aifpong.bench.continuous").bench_continuous(quick),
        ),
        (
            "level 3 (proprio)",
            lambda: importlib.import_module("aifpong.bench.proprio").bench_proprio(cfg, quick),
        ),
        (
            "levels 1+2 (sensory)",
            lambda: importlib.import_module("aifpong.bench.sensory").bench_sensory(cfg, quick),
        ),
        (
            "level 4 (intero)",
            lambda: importlib.import_module("aifpong.bench.intero").bench_intero(cfg, quick),
        ),
        (
            "the lockstep's speed",
            lambda: importlib.import_module("aifpong.bench.lockstep").bench_lockstep(cfg, quick),
        ),
        (
            "the hierarchy in real time (latency)",
            lambda: importlib.import_module("aifpong.bench.hierarchy").bench_hierarchy(
                cfg, quick, config_args
            ),
        ),
    ]
    out: dict[str, Any] = {}
    for label, fn in sections:
        if progress:
            print(f"bench: {label} ...", file=sys.stderr, flush=True)
        out.update(fn())
    out["physics_vs_raw"] = out["physics_steps_per_s"] / out["raw_mujoco_steps_per_s"]
    return {key: _round(value) for key, value in out.items()}


def _round(value: Any) -> Any:
    if isinstance(value, dict):
        return {key: _round(item) for key, item in value.items()}
    return round(value, 4) if isinstance(value, float) else value


def _rows(result: dict[str, Any]) -> list[tuple[str, Any]]:
    """The table's (figure, value) rows: a dict of figures (one per core) as key.name rows;
    lists (the discrete sizes) have a table of their own."""
    rows = []
    for key, value in result.items():
        if isinstance(value, dict):
            rows += [(f"{key}.{name}", item) for name, item in value.items()]
        elif not isinstance(value, list):
            rows.append((key, value))
    return rows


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
        for key, value in _rows(result):
            table.add_row(key, f"{value:,.4g}" if isinstance(value, float) else str(value))
        Console().print(
            table, importlib.import_module("aifpong.bench.discrete").sizes_table(result)
        )
    return 0
