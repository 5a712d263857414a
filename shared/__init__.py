"""aif-pong's common library: geometry, messages, config, bus, world model, engines."""

import os

# Headless rendering on the CPU (Mesa EGL); must be set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
