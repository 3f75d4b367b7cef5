"""``sample``: the simulated demonstrations ``espada sample aloha`` records."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tasks.params.base import _Section


class SampleParams(_Section):
    """``espada sample aloha``: simulated scripted demonstrations (the default data set)."""

    task: Literal["transfer_cube", "insertion"] = "transfer_cube"
    episodes: int = Field(50, ge=1, le=100_000)
    seed: int = 0
    jitter: float = Field(0.3, ge=0.0, lt=1.0)
    """Tempo jitter: every waypoint interval is scaled by a factor drawn from [1 - jitter, 1 + jitter]."""
    render: Literal["none", "top"] = "none"
    pose_noise: float = Field(0.02, ge=0.0, le=0.1)
    """Waypoint position noise in metres per unit of jitter: at most ``jitter * pose_noise`` per axis
    (6 mm at the default jitter 0.3; none at jitter 0, which reproduces ACT's nominal schedule)."""
    image_height: int = Field(480, ge=16, le=480)
    """Rendered ``top`` camera size (only with ``render: top``); MuJoCo's offscreen buffer is 480x640."""
    image_width: int = Field(640, ge=16, le=640)
