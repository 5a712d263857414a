"""The camera's imperative shell: its core on the Zenoh bus, plus the pyramid queryable.

The core (and so its EGL renderer) is built, ticked and closed in the calling thread, the
one that runs the Node loop; the ``camera/pyramid`` queryable answers from zenoh threads
out of the core's cached snapshot and never renders.
"""

from __future__ import annotations

from services.camera.core import CameraCore
from shared.bus import run_service
from shared.config import Config
from shared.vision import wavelets


def main(cfg: Config, connect: list[str] | None = None, duration_s: float | None = None) -> None:
    """Run the camera until stopped (or for duration_s), then free the renderer. The
    pyramid's kernel is compiled (or loaded from numba's cache) before it joins the bus,
    not at the first frame."""
    wavelets.warm()
    core = CameraCore(cfg)
    try:
        run_service(
            core,
            cfg,
            connect=connect,
            queryables={"camera/pyramid": core.pyramid_message},
            duration_s=duration_s,
        )
    finally:
        core.close()
