"""supertrack: train simulated characters to track motion capture with SuperTrack."""

import os as _os

# MuJoCo picks its OpenGL platform when it is first imported: offscreen rendering (EGL, Mesa on
# machines without a GPU) unless the user chose another (osmesa, glfw).
_os.environ.setdefault("MUJOCO_GL", "egl")
