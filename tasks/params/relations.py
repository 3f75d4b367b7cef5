"""``relations``: back-projection and gripper-object distances, and each camera's lens distortion."""

from __future__ import annotations

import math
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from tasks.params.base import _Section

DISTORTION_COUNTS: dict[str, tuple[int, ...]] = {"opencv": (4, 5, 8), "fisheye": (4,), "none": (0,)}
"""Coefficient counts each lens model takes (OpenCV's ``distCoeffs`` and ``cv2.fisheye``'s ``D``)."""
DISTORTION_NAMES = {
    "opencv": "k1 k2 p1 p2, then k3, then k4 k5 k6",  # no brackets: the CLI prints errors as rich markup
    "fisheye": "k1 k2 k3 k4",
    "none": "a distortion-free camera",
}


class Distortion(_Section):
    """Lens distortion of one camera in OpenCV's conventions (pixels are undistorted before Eq. 1).

    ``opencv``: the Brown–Conrady / rational model of ``cv2.undistortPoints``, 4, 5 or 8 coefficients
    ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``; ``fisheye``: the equidistant model of ``cv2.fisheye``, 4 coefficients
    ``k1 k2 k3 k4``; ``none``: a distortion-free camera (overrides a calibration in the dataset).
    """

    model: Literal["opencv", "fisheye", "none"]
    coefficients: tuple[float, ...] = ()

    @model_validator(mode="after")
    def _count(self) -> Distortion:
        counts = DISTORTION_COUNTS[self.model]
        n = len(self.coefficients)
        if n not in counts:
            expected = ", ".join(str(c) for c in counts[:-1]) + " or " * (len(counts) > 1) + str(counts[-1])
            raise ValueError(
                f"model {self.model!r} takes {expected} coefficients ({DISTORTION_NAMES[self.model]}), got {n}"
            )
        bad = [c for c in self.coefficients if not math.isfinite(c)]
        if bad:
            raise ValueError(f"distortion coefficients must be finite numbers, got {list(self.coefficients)}")
        return self


def _distortion_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def parse_distortion(entry: Any, where: str) -> Distortion:
    """A :class:`Distortion` from a ``{"model": ..., "coefficients": [...]}`` mapping; ``ValueError`` naming
    ``where`` (a file and camera, or a params key) otherwise."""
    if isinstance(entry, Distortion):
        return entry
    if not isinstance(entry, dict):
        raise ValueError(
            f"{where}: expected {{model: opencv|fisheye|none, coefficients: [...]}}, got {entry!r}"
        )
    try:
        return Distortion.model_validate(entry)
    except ValidationError as exc:
        raise ValueError(f"{where}: {_distortion_message(exc)}") from None


class RelationsParams(_Section):
    """relations stage: back-projection (paper Eq. 1) and gripper–object distances (Eq. 2)."""

    source: Literal["camera", "world"] = "world"
    """``camera``: back-project tracked centroids with depth; ``world``: simulator 3D positions."""
    z_scale: float = Field(1.0, gt=0.0)
    preferred_cameras: tuple[str, ...] = ("observation.images.top", "observation.images.cam_high")
    intrinsics: (
        tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] | None
    ) = None
    """Camera matrix K; when absent it comes from ``sim/cameras.json`` or the dataset."""
    fov_deg: float | None = Field(None, gt=0.0, lt=180.0)
    """Horizontal field of view for a pinhole K (principal point at the image centre) when neither
    ``intrinsics`` nor the dataset has a calibration; only the temporal trend of r_t matters (paper §A)."""
    distortion: dict[str, Distortion] | None = None
    """Lens distortion per camera (key: camera name, ``wrist`` or ``observation.images.wrist``), e.g.
    ``{wrist: {model: opencv, coefficients: [k1, k2, p1, p2, k3]}}``; it overrides the dataset's own
    (``"distortion"`` next to ``K`` in ``cameras.json`` or ``meta/info.json``). Cameras without one are
    pinhole."""
    grippers: tuple[str, ...] = ("left_gripper", "right_gripper")
    """Entities that are grippers (the g of r_t(g, o)); every other entity is an object."""
    objects: tuple[str, ...] | None = None
    """Objects to relate to the grippers; ``None``: every non-gripper entity present."""

    @field_validator("distortion", mode="before")
    @classmethod
    def _distortion(cls, v: Any) -> Any:
        if v is None:
            return None
        if not isinstance(v, dict):
            raise ValueError(
                "expected a mapping camera -> {model: opencv|fisheye|none, coefficients: [...]}, "
                f"got {type(v).__name__}"
            )
        return {str(cam): parse_distortion(entry, f"camera {cam!r}") for cam, entry in v.items()}
