"""Camera names: a LeRobot feature key (``observation.images.top``) and a simulator or calibration name
(``top``) refer to the same camera."""

from __future__ import annotations


def camera_matches(name: str, wanted: str) -> bool:
    """``observation.images.top`` and ``top`` name the same camera (LeRobot key vs simulator name)."""
    return name == wanted or name.rsplit(".", 1)[-1] == wanted.rsplit(".", 1)[-1]
