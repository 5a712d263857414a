"""The physics service as a Zenoh node: the world keeps real time on its own clock.

The node ticks the core at ``physics.state_rate_hz`` with t = wall seconds since start; the
core steps until its sim time reaches t, so the world runs in real time. When the process
falls behind (a pause, an overloaded machine) the core steps at most its catch-up cap per
tick and drops the rest (counted as ``catchups_capped`` and ``dropped_s`` in its stats), so
a delay never snowballs.

A world started while other services run (restarted after a crash) resumes at the newest
sim time they report, so their clocks, beliefs and schedules carry on; only the rally in
flight is lost (the ball starts at rest and serves anew). The scoreboard starts over with
the process: the monitor adds up the world's incarnations.
"""

from __future__ import annotations

import logging

from shared.bus import Bus, run_service
from shared.config import Config

from .core import PhysicsCore

log = logging.getLogger("aifpong.physics")


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run the world on the bus until stopped (or for duration_s)."""
    core = PhysicsCore(cfg)

    def resume(bus: Bus) -> float:
        t0 = bus.peers_sim_time()
        if t0 is None or t0 <= 0.0:
            return 0.0
        core.resume(t0)
        log.warning("physics resumes at sim time %.2f s, where its peers are", core.time)
        return core.time

    run_service(core, cfg, connect=connect, own_clock=True, resume=resume, duration_s=duration_s)
