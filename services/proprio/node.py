"""Level 3 as a Zenoh node: follows the sim time of the senses (physics/sense) it gets."""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config

from . import ballistics
from .core import ProprioCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 3 (proprio) on the bus until stopped, its kernels compiled (or loaded
    from numba's cache) before it joins: not at the first ball, mid-match."""
    ballistics.warm()
    run_service(ProprioCore(cfg), cfg, connect=connect, own_clock=False, duration_s=duration_s)
