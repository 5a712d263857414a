"""Levels 1+2 as a Zenoh node: the weak models from vision.model_path, then the core.

The node only reads the model; training it needs the physics and camera cores, which is
the composition root's job (`aifpong vision train`, or `aifpong sim --vision fovea`,
which trains and caches it when missing).
"""

from __future__ import annotations

from shared.aif import gf_kernels
from shared.bus import run_service
from shared.config import Config, repo_path
from shared.vision.model import WeakModels, config_hash

from .core import SensoryCore


def load_model(cfg: Config) -> WeakModels:
    """The weak models at vision.model_path; SystemExit saying what to do when the file is
    absent, unreadable, or trained under another configuration (its confusions would
    describe another world or another training: never used silently)."""
    path = repo_path(cfg.vision.model_path)
    retrain = "train it with `aifpong vision train` (about a minute here)"
    if not path.exists():
        raise SystemExit(f"sensory: no vision model at {path}; {retrain}")
    try:
        model = WeakModels.load(path)
    except Exception as exc:  # a truncated or foreign file: say which and why
        raise SystemExit(f"sensory: cannot read the vision model {path}: {exc}") from None
    have, want = model.meta.get("config_hash"), config_hash(cfg)
    if have != want:
        raise SystemExit(
            f"sensory: the vision model {path} was trained under another configuration "
            f"(config hash {have}, this one's {want}); {retrain}"
        )
    return model


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run levels 1+2 (sensory) on the bus until stopped; the eye filter's kernels are
    compiled (or loaded from numba's cache) before it joins, not at its first step."""
    gf_kernels.warm()
    core = SensoryCore(cfg, load_model(cfg))
    run_service(core, cfg, connect=connect, own_clock=False, duration_s=duration_s)
