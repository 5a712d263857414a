"""Level 3 as a Zenoh node: follows the sim time of the senses (physics/sense) it gets."""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config

from .core import ProprioCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 3 (proprio) on the bus until stopped."""
    run_service(ProprioCore(cfg), cfg, connect=connect, own_clock=False, duration_s=duration_s)
