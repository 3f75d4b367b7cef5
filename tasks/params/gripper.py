"""``gripper``: gripper-event precision forcing, read by seed_labels and propagate."""

from __future__ import annotations

from pydantic import Field

from tasks.params.base import MAX_FRAMES, MAX_SECONDS, _Section


class GripperParams(_Section):
    """Gripper-event precision forcing (paper §C)."""

    dims: tuple[int, ...] | None = None
    """Action dimensions that are grippers; ``None`` finds them from the dataset's feature names."""
    lookahead: int = Field(4, ge=1, le=MAX_FRAMES)
    threshold: float = Field(0.03, gt=0.0)
    eps: float = Field(3.0, gt=0.0, le=MAX_FRAMES)
    """DBSCAN neighbourhood in frames."""
    min_samples: int = Field(1, ge=1)
    pad: int = Field(2, ge=0, le=MAX_FRAMES)
    max_event_s: float | None = Field(1.2, gt=0.0, le=MAX_SECONDS)
    """A cluster of candidate frames lasting longer than this (seconds) is a slow, continuous gripper
    motion (a scripted gripper opening all along an approach, a hand drifting), not a grasp or release:
    it is not forced. ``None`` applies the paper's rule literally."""
