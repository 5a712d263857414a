"""A baseline player as a Zenoh node: follows the sim time of the physics states it gets."""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config

from .core import BaselineCore


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run the baseline agent named by baseline.agent on the bus until stopped."""
    run_service(BaselineCore(cfg), cfg, connect=connect, own_clock=False, duration_s=duration_s)
