"""How much faster than real time the lockstep plays, one process, the agent's cores as
``aifpong sim`` runs them:

- ``sim_realtime_factor``: sim seconds / wall seconds of the whole hierarchy from vision
  (physics, camera, sensory, proprio with fovea evidence, intero);
- ``sim_realtime_factor_oracle``: the same for levels 3+4 on the true ball (physics,
  proprio with oracle evidence, intero).

Each plays ``sim_seconds`` of a match from seed 0 (serve after serve, whatever happens);
the cores are built and the numba kernels loaded (or compiled) before the clock starts, as
every node does before it joins the bus (neither the vision model's loading or training
nor the kernels' one-off load, under a second from numba's cache, is timed), and the
scheduler's first tick is.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from shared.config import Config


def realtime_factor(cfg: Config, evidence: str, sim_seconds: float) -> float:
    """sim seconds / wall seconds of the whole hierarchy the evidence allows."""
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
    sched = Lockstep(cores)
    start = time.perf_counter()
    played = sched.run(lambda: False, sim_seconds)
    wall = time.perf_counter() - start
    for core in cores:
        close = getattr(core, "close", None)
        if close is not None:
            close()
    return played / wall


def _warm_kernels() -> None:
    """Load (or compile) every numba kernel a match calls: level 3's ball, the generalised
    filter's step, the retina's pyramid."""
    from services.proprio import ballistics
    from shared.aif import gf_kernels
    from shared.vision import wavelets

    for module in (ballistics, gf_kernels, wavelets):
        module.warm()


def bench_lockstep(cfg: Config, quick: bool) -> dict[str, Any]:
    """``sim_realtime_factor`` (60 sim s; quick: 10) and ``..._oracle`` (60 s; quick: 10)."""
    seconds = 10.0 if quick else 60.0
    return {
        "sim_realtime_factor": realtime_factor(cfg, "fovea", seconds),
        "sim_realtime_factor_oracle": realtime_factor(cfg, "oracle", seconds),
        "sim_realtime_seconds": seconds,
    }
