"""Simulated sample demonstrations (``espada sample ...``): :mod:`tasks.sample.stage` (the stage),
:mod:`tasks.sample.sim` (simulation) and :mod:`tasks.sample.tables` (ground-truth tables)."""

import os

# Headless machines have no display: let MuJoCo / dm_control render through EGL unless told otherwise.
os.environ.setdefault("MUJOCO_GL", "egl")
