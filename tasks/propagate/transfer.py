"""Segment-wise label transfer along a DTW alignment (paper §B, "Segment-wise Label Transfer").

Pure functions on arrays; :mod:`tasks.propagate.stage` applies them to every episode.

1. :func:`index_map`: the warping path becomes a monotone map ``m: [0, T0) -> [0, Tk)`` by averaging the
   target indices matched to each seed frame and enforcing non-decreasing values.
2. :func:`transfer_segments`: each seed segment ``[s, e)`` maps to ``[m(s), m(e))`` (``m(T0) = Tk``), both
   ends snapped within ``±W`` frames to the target frame whose short mean-pooled feature summary is
   closest (L2) to the seed's at that boundary; mapped segments are sorted and trimmed so none overlap;
   a segment that the mapping collapses to nothing (a path break) is dropped alone; frames no segment
   covers default to precision.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tasks.segments import PRECISION, UNCOVERED, Segment, label_code


def index_map(path: np.ndarray, t0: int, tk: int) -> np.ndarray:
    """Monotone map from seed frames to target frames (int64, shape ``(t0,)``) from a DTW path."""
    path = np.asarray(path, dtype=np.int64)
    sums = np.bincount(path[:, 0], weights=path[:, 1].astype(np.float64), minlength=t0)
    counts = np.bincount(path[:, 0], minlength=t0)
    if (counts[:t0] == 0).any():
        raise ValueError("index_map: the path does not visit every seed frame (not a full DTW path)")
    mean = sums[:t0] / counts[:t0]
    m = np.rint(np.maximum.accumulate(mean)).astype(np.int64)
    return np.clip(m, 0, tk - 1)


def _cumulative(x: np.ndarray) -> np.ndarray:
    """``(T + 1, d)`` float64 running sums of the frames' features, starting at 0."""
    return np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0, dtype=np.float64)])


def _summaries(csum: np.ndarray, c: np.ndarray, pool: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the ``pool`` frames before and from each boundary of ``c`` (in ``[0, T]``, clipped at the
    ends), from the :func:`_cumulative` sums ``csum``: only the boundaries asked for are computed, each
    by the same arithmetic whichever others are."""
    t = csum.shape[0] - 1
    lo = np.maximum(c - pool, 0)
    hi = np.minimum(c + pool, t)
    before = (csum[c] - csum[lo]) / np.maximum(c - lo, 1)[:, None]
    after = (csum[hi] - csum[c]) / np.maximum(hi - c, 1)[:, None]
    return before, after


def snap_boundary(
    seed_before: np.ndarray,
    seed_after: np.ndarray,
    tgt_csum: np.ndarray,
    guess: int,
    window: int,
    tk: int,
    pool: int,
) -> int:
    """The boundary in ``[guess - window, guess + window] ∩ [1, tk - 1]`` whose summary (:func:`_summaries`
    of the target's running sums ``tgt_csum``) is closest to the seed's.

    Ties go to the candidate nearest ``guess``. Boundaries at the episode's ends are not moved.
    """
    if guess <= 0 or guess >= tk or window == 0:
        return guess
    lo, hi = max(1, guess - window), min(tk - 1, guess + window)
    cand = np.arange(lo, hi + 1)
    tgt_before, tgt_after = _summaries(tgt_csum, cand, pool)
    d = ((tgt_before - seed_before) ** 2).sum(1) + ((tgt_after - seed_after) ** 2).sum(1)
    order = np.lexsort((np.abs(cand - guess), d))
    return int(cand[order[0]])


@dataclass(frozen=True)
class MappedSegment:
    start: int
    end: int
    label: str
    snap_start: int
    snap_end: int
    seed_start: int
    seed_end: int


def transfer_segments(
    seed_segments: Sequence[Segment],
    m: np.ndarray,
    x_seed: np.ndarray,
    x_target: np.ndarray,
    window: int = 12,
    pool: int = 5,
) -> list[MappedSegment]:
    """Map, snap, sort and trim the seed's segments onto the target (see module docstring)."""
    t0, tk = x_seed.shape[0], x_target.shape[0]
    seed_csum, tgt_csum = _cumulative(x_seed), _cumulative(x_target)

    def mapped(b: int) -> int:
        return tk if b >= t0 else (0 if b <= 0 else int(m[b]))

    def snapped(b: int) -> tuple[int, int]:
        guess = mapped(b)
        if b <= 0 or b >= t0:
            return guess, 0
        sb, sa = _summaries(seed_csum, np.array([b]), pool)
        s = snap_boundary(sb[0], sa[0], tgt_csum, guess, window, tk, pool)
        return s, s - guess

    out: list[MappedSegment] = []
    for seg in seed_segments:
        a, da = snapped(seg.start)
        b, db = snapped(seg.end)
        out.append(MappedSegment(a, b, seg.label, da, db, seg.start, seg.end))
    out.sort(key=lambda s: (s.start, s.seed_start))
    trimmed: list[MappedSegment] = []
    cursor = 0
    for s in out:
        start = max(s.start, cursor)
        if s.end <= start:
            continue  # collapsed by the mapping or fully overlapped: drop this segment only
        trimmed.append(
            MappedSegment(start, s.end, s.label, s.snap_start, s.snap_end, s.seed_start, s.seed_end)
        )
        cursor = s.end
    return trimmed


def mapped_codes(segments: Sequence[MappedSegment], tk: int) -> np.ndarray:
    """Per-frame codes of the transferred segments; uncovered frames become precision."""
    codes = np.full(tk, UNCOVERED, dtype=np.int8)
    for s in segments:
        codes[s.start : s.end] = label_code(s.label)
    codes[codes == UNCOVERED] = PRECISION
    return codes
