"""The physics service as a Zenoh node: the world keeps real time on its own clock.

The node ticks the core at ``physics.state_rate_hz`` with t = wall seconds since start; the
core steps until its sim time reaches t, so the world runs in real time. When the process
falls behind (a pause, an overloaded machine) the core steps at most its catch-up cap per
tick and drops the rest (counted as ``catchups_capped`` and ``dropped_s`` in its stats), so
a delay never snowballs.
"""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config

from .core import PhysicsCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run the world on the bus until stopped (or for duration_s)."""
    run_service(PhysicsCore(cfg), cfg, connect=connect, own_clock=True, duration_s=duration_s)
