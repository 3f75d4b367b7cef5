"""Simulated sample demonstrations (``espada sample ...``); see :mod:`tasks.sample.aloha`."""

import os

# Headless machines have no display: let MuJoCo / dm_control render through EGL unless told otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")
