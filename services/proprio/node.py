"""Level 3 as a Zenoh node: follows the sim time of the senses (physics/sense) it gets."""

from __future__ import annotations

from shared.aif import gf_kernels
from shared.bus import run_service
from shared.config import Config

from . import ballistics
from .core import ProprioCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 3 (proprio) on the bus until stopped, its kernels (the ball's, the
    filter's) compiled or loaded from numba's cache before it joins: not mid-match."""
    ballistics.warm()
    gf_kernels.warm()
    run_service(ProprioCore(cfg), cfg, connect=connect, own_clock=False, duration_s=duration_s)
