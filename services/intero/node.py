"""Level 4 as a Zenoh node: follows the sim time of level 3's beliefs; the learned counts
are written to intero.save_counts when it stops."""

from __future__ import annotations

import logging

from shared.bus import run_service
from shared.config import Config

from .core import InteroCore

log = logging.getLogger("aifpong.intero")


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 4 (intero) on the bus until stopped; SystemExit naming the file when
    intero.load_counts cannot be used."""
    try:
        core = InteroCore(cfg)
    except ValueError as exc:
        raise SystemExit(f"intero: cannot start from the counts: {exc}") from None
    run_service(core, cfg, connect=connect, own_clock=False, duration_s=duration_s)
    saved = core.close()
    if saved is not None:
        log.info("intero: learned counts written to %s", saved)
