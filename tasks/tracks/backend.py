"""What a tracks backend hands to the tracks stage (:func:`tasks.tracks.build.build_tracks`).

Kept apart from the backends so the default CPU path (the ``oracle`` backend) imports no torch.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from tasks.dataset.cameras import camera_matches
from tasks.errors import InputError


@dataclass
class BackendRun:
    episodes: Iterator[pa.Table]
    """One tracks table per episode (consumed once, in order)."""
    info: dict[str, Any]
    """Deterministic facts about the backend (models, cameras, entities): the manifest's ``backend``."""
    metrics: dict[str, Any] = field(default_factory=dict)
    """Filled while ``episodes`` is consumed (tracked fractions...)."""
    timings: dict[str, Any] = field(default_factory=dict)
    """Filled while ``episodes`` is consumed (frames per second, GPU memory): the run record's."""


def select_cameras(available: list[str], wanted: tuple[str, ...], where: str) -> list[str]:
    """The available cameras matching ``wanted`` (all when ``wanted`` is empty), in ``available`` order."""
    if not wanted:
        return list(available)
    chosen = [c for c in available if any(camera_matches(c, w) for w in wanted)]
    if not chosen:
        raise InputError(
            f"{where}: none of the cameras {list(wanted)} (tracks.cameras in params.yaml) is present; "
            f"available cameras: {available or '(none)'}"
        )
    return chosen
