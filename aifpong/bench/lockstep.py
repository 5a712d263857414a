"""How much faster than real time the lockstep plays, one process, the agent's cores as
``aifpong sim`` runs them:

- ``sim_realtime_factor``: sim seconds / wall seconds of the whole hierarchy from vision
  (physics, camera, sensory, proprio with fovea evidence, intero);
- ``sim_realtime_factor_oracle``: the same for levels 3+4 on the true ball (physics,
  proprio with oracle evidence, intero);
- ``sim_cpu_ms_per_sim_s`` and ``..._oracle``: CPU ms per sim second of each run by core,
  and the scheduler's share (``lockstep``).

Each plays ``sim_seconds`` of a match from seed 0 (serve after serve, whatever happens);
the cores are built and the numba kernels loaded (or compiled) before the clock starts, as
every node does before it joins the bus (neither the vision model's loading or training
nor the kernels' one-off load is timed), and the scheduler's first tick is.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from shared.config import Config


def realtime_factor(cfg: Config, evidence: str, sim_seconds: float) -> float:
    """sim seconds / wall seconds of the whole hierarchy the evidence allows."""
    return realtime_profile(cfg, evidence, sim_seconds)[0]


def realtime_profile(
    cfg: Config, evidence: str, sim_seconds: float
) -> tuple[float, dict[str, float]]:
    """(sim s / wall s, CPU ms per sim second by core): each core's ticks and deliveries
    (``handle``) timed by the process's CPU clock (so the renderer's Mesa threads count
    with the camera), and ``lockstep`` the rest of the run's CPU (the scheduler's
    validating and handing over of messages). The timing itself costs about a microsecond
    a call, under 1 % of the run."""
    from aifpong import match
    from aifpong.lockstep import Lockstep
    from services.physics.core import PhysicsCore

    cfg = match.with_seed(
        dataclasses.replace(cfg, proprio=dataclasses.replace(cfg.proprio, evidence=evidence)),
        0,
    )
    cores = [
        PhysicsCore(cfg),
        *match.agent_cores(cfg, match.AIF_AGENT, match.parse_levels(None, evidence)),
    ]
    _warm_kernels()
    spent = {core.name: 0.0 for core in cores}
    for core in cores:
        _time_calls(core, "tick", spent)
        _time_calls(core, "handle", spent)
    sched = Lockstep(cores)
    start, cpu_start = time.perf_counter(), time.process_time()
    played = sched.run(lambda: False, sim_seconds)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    for core in cores:
        close = getattr(core, "close", None)
        if close is not None:
            close()
    per_core = {name: 1e3 * seconds / played for name, seconds in spent.items()}
    per_core["lockstep"] = 1e3 * (cpu - sum(spent.values())) / played
    return played / wall, per_core


def _time_calls(core: Any, method: str, spent: dict[str, float]) -> None:
    """Wrap core.<method> (an instance attribute over the class's) to add its CPU time
    to spent[core.name]; what it computes is unchanged."""
    inner = getattr(core, method)

    def timed(*args: Any) -> Any:
        begin = time.process_time()
        try:
            return inner(*args)
        finally:
            spent[core.name] += time.process_time() - begin

    setattr(core, method, timed)


def _warm_kernels() -> None:
    """Load (or compile) every numba kernel a match calls: level 3's ball, the generalised
    filter's step, the retina's pyramid."""
    from services.proprio import ballistics
    from shared.aif import gf_kernels
    from shared.vision import wavelets

    for module in (ballistics, gf_kernels, wavelets):
        module.warm()


def bench_lockstep(cfg: Config, quick: bool) -> dict[str, Any]:
    """``sim_realtime_factor`` (60 sim s; quick: 10) and ``..._oracle`` (60 s; quick: 10),
    with ``sim_cpu_ms_per_sim_s`` and ``..._oracle``: where each run's CPU went, by core
    (:func:`realtime_profile`)."""
    seconds = 10.0 if quick else 60.0
    vision, vision_cpu = realtime_profile(cfg, "fovea", seconds)
    oracle, oracle_cpu = realtime_profile(cfg, "oracle", seconds)
    return {
        "sim_realtime_factor": vision,
        "sim_realtime_factor_oracle": oracle,
        "sim_realtime_seconds": seconds,
        "sim_cpu_ms_per_sim_s": vision_cpu,
        "sim_cpu_ms_per_sim_s_oracle": oracle_cpu,
    }
