"""One folder per process; each holds a pure core and a thin Zenoh node.

Importing ``shared`` first sets MUJOCO_GL=egl before any service module imports mujoco.
"""

import shared  # noqa: F401
