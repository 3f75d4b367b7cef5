"""Gripper events and precision forcing (paper §C, "Gripper Event Precision Forcing").

Both the seed segmenter and the DTW propagation stage force precision around grasps and releases on
top of their base labels: a frame is a candidate when ``|g_{t+4} - g_t| >= 0.03`` for the normalised
gripper command ``g``; candidates are clustered in time with DBSCAN and each cluster's span, padded by
two frames, becomes precision.

Normalising the gripper command
    :func:`gripper_signal` returns the action's gripper dimensions
    (:func:`tasks.dataset.reader.gripper_dims`) as follows: when every value of a dimension over the
    whole dataset already lies in ``[0, 1]`` (ALOHA records its gripper command normalised that way) it
    is used unchanged; otherwise it is min-max scaled by that dimension's dataset-level range
    ``(a - min) / (max - min)`` (e.g. the G1's Inspire hand joints). The range comes from the dataset's
    statistics (``meta/stats.json`` for v3.0, ``meta/episodes_stats.jsonl`` for v2.1) and, when those are
    absent, from a scan of every episode. A dimension whose range is zero is constant and never produces
    an event. A dexterous hand's finger joints are averaged per hand first (:func:`gripper_groups`).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from tasks.dataset.reader import ACTION, DatasetError, DatasetInfo, DatasetReader, gripper_dims
from tasks.params import GripperParams
from tasks.segments import PRECISION


def _stats_range(root: Path, dims: Sequence[int]) -> tuple[np.ndarray, np.ndarray] | None:
    """Dataset-level action min/max of ``dims`` from the dataset's own statistics, if it has them."""
    stats = root / "meta" / "stats.json"
    if stats.is_file():
        try:
            a = json.loads(stats.read_text()).get(ACTION, {})
            lo, hi = np.asarray(a["min"], float).ravel(), np.asarray(a["max"], float).ravel()
            return lo[list(dims)], hi[list(dims)]
        except (KeyError, IndexError, ValueError, TypeError, json.JSONDecodeError):
            pass
    per_ep = root / "meta" / "episodes_stats.jsonl"
    if per_ep.is_file():
        los, his = [], []
        try:
            for line in per_ep.read_text().splitlines():
                if line.strip():
                    a = json.loads(line)["stats"][ACTION]
                    los.append(np.asarray(a["min"], float).ravel()[list(dims)])
                    his.append(np.asarray(a["max"], float).ravel()[list(dims)])
        except (KeyError, IndexError, ValueError, TypeError, json.JSONDecodeError):
            return None
        if los:
            return np.min(los, axis=0), np.max(his, axis=0)
    return None


def gripper_range(reader: DatasetReader, dims: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Dataset-level ``(min, max)`` of the action's gripper dimensions (statistics, else a scan)."""
    found = _stats_range(reader.root, dims)
    if found is not None:
        return found
    lo = np.full(len(dims), np.inf)
    hi = np.full(len(dims), -np.inf)
    for ep in reader.iter_episodes():
        g = ep.action[:, list(dims)]
        lo, hi = np.minimum(lo, g.min(axis=0)), np.maximum(hi, g.max(axis=0))
    return lo, hi


def normalise_gripper(values: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Gripper command in ``[0, 1]``: unchanged per dimension already inside ``[0, 1]``, else min-max scaled.

    A constant dimension (``hi == lo``) maps to zeros.
    """
    values = np.asarray(values, dtype=np.float64)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    inside = (lo >= 0.0) & (hi <= 1.0)
    span = np.where(hi > lo, hi - lo, 1.0)
    scaled = np.where(hi > lo, (values - lo) / span, 0.0)
    return np.where(inside, values, scaled)


def gripper_signal(
    reader: DatasetReader,
    episode: int,
    params: GripperParams,
    value_range: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The normalised gripper command ``g_t`` of one episode, shape ``(T, len(dims))`` (see module doc)."""
    dims = gripper_dims(reader.info, params.dims)
    lo, hi = value_range if value_range is not None else gripper_range(reader, dims)
    action = reader.read_episode(episode).action
    return normalise_gripper(action[:, list(dims)], lo, hi)


def check_gripper_dims(info: DatasetInfo, dims: Sequence[int] | None) -> tuple[int, ...]:
    """:func:`gripper_dims` with the ``params.yaml`` key named in the error."""
    try:
        return gripper_dims(info, dims)
    except DatasetError as exc:
        raise DatasetError(
            f"{exc} (params.yaml: gripper.dims = {list(dims) if dims is not None else None})"
        ) from None


def gripper_event_frames(g: np.ndarray, lookahead: int = 4, threshold: float = 0.03) -> np.ndarray:
    """Candidate event frames ``t`` with ``|g[t + lookahead] - g[t]| >= threshold`` on any gripper dimension.

    ``g`` is the normalised gripper command, ``(T,)`` or ``(T, k)``. Frames in the last ``lookahead``
    have no partner and are never candidates.
    """
    g = np.asarray(g, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    if g.shape[0] <= lookahead:
        return np.zeros(0, dtype=np.int64)
    jump = np.abs(g[lookahead:] - g[:-lookahead])
    return np.flatnonzero(np.nanmax(jump, axis=1) >= threshold).astype(np.int64)


def _dbscan_1d(x: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    """``sklearn.cluster.DBSCAN(eps, min_samples).fit(x[:, None]).labels_`` for sorted 1-D points ``x``,
    label for label, without sklearn (a fit costs ~7 ms per episode, and its import ~3 s).

    A point is core when at least ``min_samples`` points (itself included) lie within ``eps`` (``<=``);
    cores closer than ``eps`` chain into one cluster, numbered in order of their first core (sklearn
    starts a cluster at each unlabelled core in input order, and the input is sorted); a non-core point
    within ``eps`` of a core joins the first such cluster in that order, which is the cluster of its
    nearest core on the left when there is one within ``eps`` (sklearn's expansion reaches it from
    there first), else of its nearest core on the right; others are noise (-1).
    """
    n = x.size
    within_lo = np.searchsorted(x, x - eps, side="left")  # first point >= x - eps
    within_hi = np.searchsorted(x, x + eps, side="right")  # past the last point <= x + eps
    core = (within_hi - within_lo) >= min_samples
    labels = np.full(n, -1, dtype=np.int64)
    cores = np.flatnonzero(core)
    if cores.size == 0:
        return labels
    xc = x[cores]
    cluster = np.concatenate([[0], np.cumsum(np.diff(xc) > eps)])
    labels[cores] = cluster
    border = np.flatnonzero(~core)
    if border.size:
        xb = x[border]
        right = np.searchsorted(xc, xb, side="left")  # first core at or right of the point
        left = right - 1
        has_left = left >= 0
        left_ok = has_left & (xb - xc[np.maximum(left, 0)] <= eps)
        has_right = right < xc.size
        right_ok = has_right & (xc[np.minimum(right, xc.size - 1)] - xb <= eps)
        labels[border] = np.where(
            left_ok,
            cluster[np.maximum(left, 0)],
            np.where(right_ok, cluster[np.minimum(right, xc.size - 1)], -1),
        )
    return labels


def gripper_event_windows(
    frames: np.ndarray, length: int, eps: float = 3.0, min_samples: int = 1, pad: int = 2
) -> list[tuple[int, int]]:
    """Cluster candidate frames in time with DBSCAN; each cluster's ``[min - pad, max + pad]`` as ``[a, b)``.

    Windows are clipped to ``[0, length)``; overlapping windows are returned as they are (forcing is
    idempotent). DBSCAN noise points (only possible with ``min_samples > 1``) are dropped. The
    clustering is :func:`_dbscan_1d`, sklearn's DBSCAN label for label
    (``tests/tasks/test_segments.py`` compares them).
    """
    frames = np.sort(np.asarray(frames, dtype=np.int64))
    if frames.size == 0:
        return []
    labels = _dbscan_1d(frames.astype(np.float64), float(eps), int(min_samples))
    out = []
    kept = labels >= 0
    if kept.any():
        members, lab = frames[kept], labels[kept]
        first = np.flatnonzero(np.r_[True, lab[1:] != lab[:-1]])  # a cluster's members are contiguous
        last = np.r_[first[1:], lab.size] - 1
        for lo, hi in zip(members[first].tolist(), members[last].tolist(), strict=True):
            a = max(0, int(lo) - pad)
            b = min(length, int(hi) + pad + 1)
            if b > a:
                out.append((a, b))
    return sorted(out)


def force_precision(codes: np.ndarray, windows: Iterable[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """Override ``codes`` to precision inside every window; return ``(codes, forced)`` (new arrays).

    ``forced`` is true where the window changed or confirmed the label (every frame inside a window).
    """
    out = np.array(codes, dtype=np.int8, copy=True)
    forced = np.zeros(out.shape[0], dtype=bool)
    for a, b in windows:
        out[a:b] = PRECISION
        forced[a:b] = True
    return out, forced


def gripper_forcing_windows(
    g: np.ndarray, params: GripperParams, fps: float | None = None
) -> list[tuple[int, int]]:
    """Event windows of one episode's normalised gripper command under ``params`` (paper §C).

    With ``fps`` and ``params.max_event_s`` set, windows whose cluster (before padding) lasts longer
    than ``max_event_s`` are dropped: see :class:`tasks.params.GripperParams`.
    """
    g = np.asarray(g)
    frames = gripper_event_frames(g, params.lookahead, params.threshold)
    windows = gripper_event_windows(frames, g.shape[0], params.eps, params.min_samples, params.pad)
    if fps is not None and params.max_event_s is not None:
        limit = params.max_event_s * fps
        windows = [(a, b) for a, b in windows if (b - a) - 2 * params.pad <= limit]
    return windows


def gripper_groups(info: DatasetInfo, dims: Sequence[int]) -> list[list[int]]:
    """Positions in ``dims`` grouped by hand: one group per side (``left`` / ``right`` in the names).

    A parallel gripper (ALOHA) is one dimension per side, so each group has one member. A dexterous
    hand (the G1's Inspire hands: six finger joints per side) is one group per side, and its gripper
    command is the mean of its normalised finger commands: a grasp closes all fingers together, while
    single-finger jitter in teleoperation would otherwise trigger spurious events. Dimensions without a
    side in their name stay alone.
    """
    names = info.names(ACTION) or ()
    groups: dict[str, list[int]] = {}
    for pos, d in enumerate(dims):
        name = names[d].lower() if d < len(names) else ""
        side = "left" if "left" in name else "right" if "right" in name else f"dim{d}"
        groups.setdefault(side, []).append(pos)
    return list(groups.values())


def hand_signal(g: np.ndarray, groups: Sequence[Sequence[int]]) -> np.ndarray:
    """Per-hand gripper command ``(T, len(groups))``: the mean of each group's normalised columns."""
    g = np.asarray(g, dtype=np.float64)
    return np.stack([g[:, list(grp)].mean(axis=1) for grp in groups], axis=1)
