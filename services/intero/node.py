"""Level 4 as a Zenoh node: follows the sim time of level 3's beliefs."""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config

from .core import InteroCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 4 (intero) on the bus until stopped."""
    run_service(InteroCore(cfg), cfg, connect=connect, own_clock=False, duration_s=duration_s)
