"""``propagate``: banded DTW label transfer from the seed episodes (paper §B)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from tasks.params.base import MAX_FRAMES, MAX_SECONDS, _Section


class PropagateParams(_Section):
    """propagate stage: banded DTW label transfer from seed episode(s) (paper §B)."""

    rho: float | Literal["auto"] = "auto"
    """Band half-width ``b = floor(rho * max(T0, Tk))``; the paper's default is 0.08. ``auto`` (the project
    default) widens the band from 0.05 while the alignment cost still improves materially: demonstrations
    differ in the tempo of each phase, not only overall, and a fixed 0.08 can clip the true alignment
    (see ``benchmarks/sim_propagation.py`` and ``benchmarks/g1_propagation.py``)."""
    snap_window: int = Field(12, ge=0, le=MAX_FRAMES)
    snap_pool: int = Field(5, ge=1, le=MAX_FRAMES)
    snap_window_s: float | None = Field(None, ge=0.0, le=MAX_SECONDS)
    """The boundary snap window in seconds; when set it replaces ``snap_window`` (frames), so one setting
    means the same at 12, 30 and 50 fps (12 frames is 0.24 s at 50 fps but 1 s at 12 fps)."""
    snap_pool_s: float | None = Field(None, gt=0.0, le=MAX_SECONDS)
    """The snap's feature-summary pool in seconds; when set it replaces ``snap_pool`` (frames)."""
    features: tuple[Literal["action", "kinematics", "norms", "angles"], ...] = (
        "action",
        "kinematics",
        "norms",
        "angles",
    )
    seed_episodes: tuple[int, ...] | None = None
    """Which labelled episodes of the seed-labels input act as seeds; ``None``: every one."""
    auto_rho_tol: float = Field(0.02, gt=0.0, lt=1.0)
    """``rho: auto``: keep widening the band while the normalised cost falls by at least this fraction."""
    auto_rho_max: float = Field(0.4, gt=0.05, le=1.0)
    auto_rho_min: float = Field(0.05, gt=0.0, le=1.0)
    """``rho: auto``: the band it starts from (and the narrowest it keeps)."""
    force_seeds: bool = False
    """Apply gripper-event forcing to the seed episodes too. Off by default: a seed's labels (often a
    person's) come back exactly as given; target episodes are always forced."""
    min_segment_s: float = Field(0.2, ge=0.0, le=MAX_SECONDS)
    """Shortest propagated segment, seconds: a shorter span is absorbed by its neighbours, gripper-forced
    precision winning over casual (:mod:`tasks.propagate.refine`). Seeds keep their labels as given.
    0.2 s removes the 1-5 frame slivers and changes no labelled figure: the shortest true segment is
    10 frames at 50 fps on the simulator, 40 at 30 fps on the G1 (benchmarks/results/labels); 0 is off."""
    combine: Literal["best", "vote"] = "best"
    """Several seeds: ``best``, each target takes the labels of the seed it aligns with best; ``vote``,
    every seed votes at every frame, weighted by its local alignment cost (:mod:`tasks.propagate.vote`)."""
    vote_window_s: float = Field(0.5, gt=0.0, le=MAX_SECONDS)
    """Window, seconds, over which the local alignment cost behind votes and confidence is averaged."""
    boundary_events: tuple[Literal["gripper", "speed", "relation"], ...] = ()
    """Move each mapped boundary to the target's signal event of the kind next to the seed's boundary
    (gripper command onset/end, joint-speed minimum, an ``r_t`` threshold crossing of the same pair and
    direction: needs the relations stage's output); empty: off (:mod:`tasks.propagate.refine`)."""
    relation_thresholds: tuple[float, ...] = Field((0.14,), min_length=1)
    """``boundary_events: [relation]``: the ``r_t`` values (the relations' units, metres for the
    simulator's world positions) whose crossings are events; 0.14 is the rules segmenter's ``near_zone``."""
    event_window_s: float = Field(0.3, gt=0.0, le=MAX_SECONDS)
    """How far, seconds, an event may be from a boundary (seed) and from its predicted place (target)."""
    event_windows_s: dict[Literal["gripper", "speed", "relation"], float] = {}  # noqa: RUF012 (a pydantic field)
    """A window, seconds, per event kind (``{gripper: 0.5, speed: 0.15}``), replacing ``event_window_s``
    for the kinds it names; empty: ``event_window_s`` for every kind."""
    vote_temperature: float | None = Field(None, gt=0.0, le=1000.0)
    """``combine: vote``: ``None`` weights each seed by ``exp(-(c - c_min) / median c)``; a temperature
    ``T`` by ``softmax(-c / (T * D))`` over the seeds, ``c`` the local alignment cost, ``D`` the feature
    dimension (:mod:`tasks.propagate.vote`)."""
    method: Literal["dtw", "learned", "dtw+learned"] = "dtw"
    """``dtw``: the paper's transfer; ``learned``: a frame classifier on the seeds' frames, HMM-smoothed
    (:mod:`tasks.propagate.learned`); ``dtw+learned``: their probabilities averaged (``learned_weight``)."""
    learned_model: Literal["gbt", "logreg"] = "gbt"
    learned_weight: float = Field(0.5, ge=0.0, le=1.0)
    """``dtw+learned``: the classifier's share of the per-frame precision probability."""

    @field_validator("event_windows_s")
    @classmethod
    def _event_windows(cls, v: dict[str, float]) -> dict[str, float]:
        bad = {k: w for k, w in v.items() if not 0.0 < w <= MAX_SECONDS}
        if bad:
            raise ValueError(f"event_windows_s must be in (0, {MAX_SECONDS:g}] seconds, got {bad}")
        return v

    @field_validator("rho")
    @classmethod
    def _rho_range(cls, v: float | str) -> float | str:
        if isinstance(v, float) and not 0.0 < v <= 1.0:
            raise ValueError("rho must be in (0, 1] or 'auto' (the paper uses 0.05 to 0.10)")
        return v
