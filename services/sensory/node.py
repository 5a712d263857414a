"""Levels 1+2 as a Zenoh node: the weak models from vision.model_path, then the core.

The node only reads the model; training it needs the physics and camera cores, which is
the composition root's job (`aifpong vision train`, or `aifpong sim --vision fovea`,
which trains and caches it when missing).
"""

from __future__ import annotations

from shared.bus import run_service
from shared.config import Config, repo_path
from shared.vision.model import WeakModels

from .core import SensoryCore


def load_model(cfg: Config) -> WeakModels:
    """The weak models at vision.model_path; SystemExit with what to do when absent."""
    path = repo_path(cfg.vision.model_path)
    if not path.exists():
        raise SystemExit(
            f"sensory: no vision model at {path}; train it first with `aifpong vision train` "
            "(about a minute here)"
        )
    try:
        return WeakModels.load(path)
    except Exception as exc:  # a truncated or foreign file: say which and why
        raise SystemExit(f"sensory: cannot read the vision model {path}: {exc}") from None


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run levels 1+2 (sensory) on the bus until stopped."""
    core = SensoryCore(cfg, load_model(cfg))
    run_service(core, cfg, connect=connect, own_clock=False, duration_s=duration_s)
