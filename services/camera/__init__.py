"""Level 0 camera (the eye): renders the world, keeps the Haar pyramid, samples the fovea."""

# `shared` sets MUJOCO_GL=egl, which mujoco reads when it is first imported; importing it
# here, before any camera module imports mujoco, keeps a headless run off GLFW/X11.
import shared  # noqa: F401
