"""Level 4 as a Zenoh node: follows the sim time of level 3's beliefs; checkpoints what it
learns every intero.checkpoint_s of play into intero.checkpoint_dir (and at a clean stop),
resumes from the newest checkpoint there, and writes intero.save_counts when it stops."""

from __future__ import annotations

import logging

from shared.bus import run_service
from shared.config import Config, repo_path

from .checkpoints import Checkpoints
from .core import InteroCore

log = logging.getLogger("aifpong.intero")


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run level 4 (intero) on the bus until stopped; SystemExit naming the file when
    intero.load_counts cannot be used."""
    try:
        core = InteroCore(cfg)
    except ValueError as exc:
        raise SystemExit(f"intero: cannot start from the counts: {exc}") from None
    checkpoints = None
    if cfg.intero.checkpoint_dir:
        checkpoints = Checkpoints(repo_path(cfg.intero.checkpoint_dir), core.bins)
        resume(core, checkpoints)

    def keep() -> None:
        if checkpoints is not None and core.checkpoint_due():
            checkpoints.write(core.counts, core.belief_t, core.steps)
            core.checkpointed()

    run_service(core, cfg, connect=connect, own_clock=False, duration_s=duration_s, after_step=keep)
    if checkpoints is not None and core.steps:
        path = checkpoints.write(core.counts, core.belief_t, core.steps)
        log.info("intero: stopped; counts checkpointed to %s", path)
    saved = core.close()
    if saved is not None:
        log.info("intero: learned counts written to %s", saved)


def resume(core: InteroCore, checkpoints: Checkpoints) -> None:
    """Start core from the newest readable checkpoint, if any (logged and in its stats:
    resumed_from, resumed_t, resumed_steps, and the files refused on the way)."""
    found = checkpoints.newest()
    if found is None:
        log.info("intero: no checkpoint in %s; starting from the prior", checkpoints.folder)
        return
    core.counts = found.counts
    core.resumed = {
        "resumed_from": str(found.path),
        "resumed_t": found.t,
        "resumed_steps": found.steps,
        "resumed_digest": found.counts.digest(),
        "checkpoints_refused": list(found.refused),
    }
    log.info("intero: resumed from %s (sim t %.2f s, %d steps)", found.path, found.t, found.steps)
