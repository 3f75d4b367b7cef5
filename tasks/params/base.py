"""The base of every ``params.yaml`` section model: frozen, unknown keys rejected."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


MAX_FRAMES = 100_000
"""The most frames a window, pad or lag may span: 33 minutes at 50 fps, longer than any demonstration.
A bound, so that ``--propagate.snap_window 1e40`` is an error naming the key, not a silent no-op."""
MAX_SECONDS = 3_600.0
"""The most seconds a window or duration parameter may span (an hour), for the same reason."""
