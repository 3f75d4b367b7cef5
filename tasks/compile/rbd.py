"""Replicate-before-downsample and geometric consistency (paper §"Segment-wise Downsampling", Eq. 4).

Pure functions on numpy arrays, no I/O; :mod:`tasks.compile.stage` calls them once per source episode.

* :func:`label_runs` turns per-frame label codes into segments: maximal runs of one label.
* :func:`plan_replicas` is RBD. An episode whose segments use factors ``N_i`` gets ``R = max N_i``
  replicas ``m = 0 .. R-1``; in a segment ``[s, e)`` of factor ``N`` replica ``m`` keeps the frames with
  ``(t - s) mod N == m mod N``. For one segment the offsets ``0 .. N-1`` partition its frames, so the
  union over replicas is every original frame.
* :func:`action_frames` picks, for every kept frame, which original action the compiled step uses.
* :func:`chunk_horizons` solves Eq. 4 for the compiled chunk horizon ``K'`` at every kept frame.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Run:
    """A maximal run ``[start, end)`` of one label code."""

    start: int
    end: int
    code: int


@dataclass(frozen=True)
class Replica:
    """One RBD replica of a source episode: offset ``m`` and the sorted source frames it keeps."""

    m: int
    frames: np.ndarray
    """Kept source frame indices, strictly increasing (int64)."""
    factors: np.ndarray
    """Downsampling factor of the segment each kept frame lies in (int32)."""


def label_runs(codes: np.ndarray) -> list[Run]:
    """Maximal runs of equal codes, in order; together they cover ``[0, len(codes))``."""
    codes = np.asarray(codes)
    if codes.size == 0:
        return []
    change = np.flatnonzero(codes[1:] != codes[:-1]) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [codes.size]])
    return [Run(int(a), int(b), int(codes[a])) for a, b in zip(starts, ends, strict=True)]


def replica_count(codes: np.ndarray, factors: Mapping[int, int] | Sequence[int]) -> int:
    """``R``: the largest factor among the labels present in ``codes`` (0 for an empty episode)."""
    present = np.unique(np.asarray(codes))
    return max((int(factors[int(c)]) for c in present), default=0)


def plan_replicas(codes: np.ndarray, factors: Mapping[int, int] | Sequence[int]) -> list[Replica]:
    """RBD replicas of one episode, given per-frame label codes and the factor of each code.

    ``R`` is the largest factor among the labels the episode actually has: a larger ``R`` would only
    repeat replicas (offset ``m`` and ``m + N`` keep the same frames of a factor-``N`` segment).
    Replicas that keep no frame are left out, and a replica identical to an earlier one (possible when a
    segment is shorter than its factor, so several offsets keep nothing of it) is dropped: it adds no
    coverage and would only double the weight of its frames in training. The union of the returned
    replicas' frames is still ``[0, len(codes))``.
    """
    runs = label_runs(codes)
    if not runs:
        return []
    seg_factor = [int(factors[r.code]) for r in runs]
    if min(seg_factor) < 1:
        raise ValueError(f"downsampling factors must be >= 1, got {sorted(set(seg_factor))}")
    n_rep = max(seg_factor)
    out: list[Replica] = []
    seen: set[bytes] = set()
    for m in range(n_rep):
        parts, fparts = [], []
        for run, n in zip(runs, seg_factor, strict=True):
            kept = np.arange(run.start + m % n, run.end, n, dtype=np.int64)
            parts.append(kept)
            fparts.append(np.full(kept.size, n, dtype=np.int32))
        frames = np.concatenate(parts)
        if frames.size == 0:
            continue
        key = frames.tobytes()
        if key in seen:
            continue
        seen.add(key)
        out.append(Replica(m, frames, np.concatenate(fparts)))
    return out


def action_frames(kept: np.ndarray, length: int) -> np.ndarray:
    """Source frame whose action the compiled step at each kept frame uses: ``a_{t'-1}``.

    With absolute joint-position actions, ``a_t`` is the target the controller reaches at ``t + 1``.
    At execution time the policy runs at the dataset's control rate, so one compiled step must move
    the robot as far as the whole stride: from the state at kept frame ``t`` to the state at the next
    kept frame ``t'``, i.e. the command ``a_{t'-1}``. Using ``a_t`` would move one original frame per
    compiled step and undo the speed-up. The last kept frame of the episode uses the last original
    action ``a_{T-1}`` (its stride runs to the end of the episode).
    """
    kept = np.asarray(kept, dtype=np.int64)
    if kept.size == 0:
        return kept.copy()
    if kept[-1] >= length:
        raise ValueError(f"kept frame {int(kept[-1])} is outside an episode of {length} frames")
    return np.concatenate([kept[1:] - 1, [length - 1]]).astype(np.int64)


def path_length(x: np.ndarray) -> np.ndarray:
    """Cumulative path length ``P[t] = sum_{u<t} ||x_{u+1} - x_u||``, shape ``(T,)``, ``P[0] = 0``."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[0] == 0:
        return np.zeros(0)
    step = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(step)])


def chunk_horizons(x: np.ndarray, kept: np.ndarray, chunk_size: int, eps: float = 1e-9) -> np.ndarray:
    """Per kept frame, the compiled horizon ``K'`` that satisfies Eq. 4; ``-1`` where it is undefined.

    ``x`` is the source episode's geometry signal ``(T, d)`` (end-effector positions when available,
    else the joint-space state). For kept frame ``t_i`` the original displacement over ``K`` frames is
    ``D = sum_{k<K} ||x_{t_i+k+1} - x_{t_i+k}||`` (steps past the episode's end count zero). A compiled
    step ``j`` moves from ``x_{t_j}`` to ``x_{t_{j+1}}`` (the last one to ``x_{T-1}``, see
    :func:`action_frames`), so the compiled displacement over ``K'`` steps is
    ``C(K') = sum_{k<K'} ||x_{t_{i+k+1}} - x_{t_{i+k}}||``. ``K'`` is the smallest value in ``[1, K]``
    minimising ``|C(K') - D|``. Where the robot does not move over the original horizon (``D <= eps``)
    every ``K'`` fits equally and ``-1`` is returned.
    """
    x = np.asarray(x, dtype=np.float64)
    kept = np.asarray(kept, dtype=np.int64)
    length, k = x.shape[0], int(chunk_size)
    if k < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
    if kept.size == 0:
        return np.zeros(0, dtype=np.int32)
    p = path_length(x)
    d = p[np.minimum(kept + k, length - 1)] - p[kept]
    # Compiled path: kept states, then the episode's last state (where the last stride ends).
    q = path_length(np.concatenate([x[kept], x[-1:]], axis=0))
    n = kept.size
    steps = np.arange(1, k + 1)
    idx = np.minimum(np.arange(n)[:, None] + steps[None, :], n)
    err = np.abs(q[idx] - q[:n, None] - d[:, None])
    out = (np.argmin(err, axis=1) + 1).astype(np.int32)
    out[d <= eps] = -1
    return out


def recommend_horizon(histogram: np.ndarray, chunk_size: int) -> int | None:
    """The median of per-frame ``K'`` (``histogram[k]`` = frames with ``K' = k``), rounded, in ``[1, K]``.

    The median rather than the mean: casual and precision frames give two clusters of ``K'``, and the
    median is the horizon that at least half the training frames' Eq. 4 solutions reach. ``None`` when no
    frame has a defined ``K'``.
    """
    histogram = np.asarray(histogram, dtype=np.int64)
    total = int(histogram.sum())
    if total == 0:
        return None
    cum = np.cumsum(histogram)
    lo = int(np.searchsorted(cum, (total + 1) // 2))  # lower median
    hi = int(np.searchsorted(cum, total // 2 + 1))  # upper median
    med = (lo + hi) / 2
    return int(np.clip(int(np.floor(med + 0.5)), 1, chunk_size))
