"""Segment utilities shared by every stage that reads or writes ``segments`` tables.

A segmentation of an episode of ``T`` frames is an ordered list of half-open spans
``[start, end)`` labelled ``casual`` or ``precision`` that together cover ``[0, T)`` exactly. Three
views of it are used across the pipeline, and this module converts between them:

* ``list[Segment]`` — what segmenters produce and what metrics compare;
* a per-frame ``int8`` code array (``0`` casual, ``1`` precision, ``-1`` not covered);
* rows of the ``segments`` table (:data:`tasks.schemas.SEGMENTS`), one per segment.

It also holds gripper-event precision forcing (paper §C, "Gripper Event Precision Forcing"), which
both the seed segmenter and the DTW propagation stage apply on top of their base labels.

Normalising the gripper command
    The paper thresholds the change of the *normalised* gripper command ``g_t``. :func:`gripper_signal`
    returns the action's gripper dimensions (:func:`tasks.dataset.reader.gripper_dims`) as follows:
    when every value of a dimension over the whole dataset already lies in ``[0, 1]`` (ALOHA records
    its gripper command normalised that way) it is used unchanged; otherwise it is min-max scaled by
    that dimension's dataset-level range ``(a - min) / (max - min)`` (e.g. the G1's Inspire hand
    joints). The range comes from the dataset's statistics (``meta/stats.json`` for v3.0,
    ``meta/episodes_stats.jsonl`` for v2.1) and, when those are absent, from a scan of every episode.
    A dimension whose range is zero is constant and never produces an event.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from tasks.dataset.reader import ACTION, DatasetError, DatasetInfo, DatasetReader, gripper_dims
from tasks.errors import EspadaError
from tasks.params import GripperParams
from tasks.schemas import LABELS, SEGMENTS, conform

CASUAL, PRECISION, UNCOVERED = 0, 1, -1
"""Per-frame label codes (``LABELS[code]`` for the covered ones)."""


class SegmentError(EspadaError, ValueError):
    """A segmentation does not cover its episode exactly; the message names the episode and frames."""


class Segment(NamedTuple):
    """One labelled span ``[start, end)`` of an episode."""

    start: int
    end: int
    label: str

    @property
    def length(self) -> int:
        return self.end - self.start


# -- conversions --------------------------------------------------------------------------------------
def label_code(label: str) -> int:
    try:
        return LABELS.index(label)
    except ValueError:
        raise SegmentError(f"label {label!r} is not one of {LABELS}") from None


def segments_to_codes(segments: Iterable[Segment], length: int) -> np.ndarray:
    """Per-frame codes for ``segments`` over ``[0, length)``; frames no segment covers are ``-1``.

    Segments are clipped to ``[0, length)``; where segments overlap the later one wins (use
    :func:`check_cover` first when overlaps must be errors).
    """
    codes = np.full(length, UNCOVERED, dtype=np.int8)
    for s in segments:
        a, b = max(0, int(s.start)), min(length, int(s.end))
        if b > a:
            codes[a:b] = label_code(s.label)
    return codes


def codes_to_segments(codes: np.ndarray) -> list[Segment]:
    """Maximal runs of equal codes as segments; runs of ``-1`` (uncovered) are left out."""
    codes = np.asarray(codes)
    if codes.size == 0:
        return []
    change = np.flatnonzero(np.diff(codes)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [codes.size]])
    return [
        Segment(int(a), int(b), LABELS[int(codes[a])])
        for a, b in zip(starts, ends, strict=True)
        if codes[a] >= 0
    ]


def merge_adjacent(segments: Sequence[Segment]) -> list[Segment]:
    """Join touching segments that carry the same label (what 'one segment' means in the metrics)."""
    out: list[Segment] = []
    for s in sorted(segments, key=lambda s: s.start):
        if out and out[-1].label == s.label and out[-1].end == s.start:
            out[-1] = Segment(out[-1].start, s.end, s.label)
        else:
            out.append(Segment(int(s.start), int(s.end), s.label))
    return out


def check_cover(
    segments: Sequence[Segment], length: int, episode: int | str = "?", where: str = "segments"
) -> None:
    """Raise :class:`SegmentError` unless ``segments`` cover ``[0, length)`` exactly, without overlap."""
    if length <= 0:
        raise SegmentError(f"{where}: episode {episode} has length {length}; expected at least one frame")
    if not segments:
        raise SegmentError(
            f"{where}: episode {episode} has no segments; expected a cover of frames [0, {length})"
        )
    segs = sorted(segments, key=lambda s: (s.start, s.end))
    for s in segs:
        if s.end <= s.start:
            raise SegmentError(f"{where}: episode {episode}: empty or reversed segment [{s.start}, {s.end})")
        if s.start < 0 or s.end > length:
            raise SegmentError(
                f"{where}: episode {episode}: segment [{s.start}, {s.end}) is out of range; "
                f"the episode has frames [0, {length})"
            )
    if segs[0].start != 0:
        raise SegmentError(f"{where}: episode {episode}: gap, frames [0, {segs[0].start}) are not covered")
    for prev, cur in itertools.pairwise(segs):
        if cur.start < prev.end:
            raise SegmentError(
                f"{where}: episode {episode}: segments [{prev.start}, {prev.end}) and [{cur.start}, {cur.end}) "
                f"overlap on frames [{cur.start}, {min(prev.end, cur.end)})"
            )
        if cur.start > prev.end:
            raise SegmentError(
                f"{where}: episode {episode}: gap, frames [{prev.end}, {cur.start}) are not covered"
            )
    if segs[-1].end != length:
        raise SegmentError(
            f"{where}: episode {episode}: gap, frames [{segs[-1].end}, {length}) are not covered"
        )


# -- tables ---------------------------------------------------------------------------------------------
def segments_table(
    episode_index: int,
    segments: Sequence[Segment],
    source: str,
    seed_episode: int | None = None,
    note: str | Sequence[str | None] | None = None,
) -> pa.Table:
    """Rows of the ``segments`` schema for one episode (``note`` per segment or one for all)."""
    n = len(segments)
    notes = list(note) if isinstance(note, list | tuple) else [note] * n
    if len(notes) != n:
        raise ValueError(f"segments_table: {len(notes)} note(s) for {n} segment(s)")
    data = {
        "episode_index": pa.array([episode_index] * n, pa.int64()),
        "start": pa.array([s.start for s in segments], pa.int64()),
        "end": pa.array([s.end for s in segments], pa.int64()),
        "label": pa.array([s.label for s in segments], pa.string()),
        "source": pa.array([source] * n, pa.string()),
        "seed_episode": pa.array([seed_episode] * n, pa.int64()),
        "note": pa.array(notes, pa.string()),
    }
    return conform(pa.table(data), SEGMENTS, "segments_table")


def table_segments(table: pa.Table) -> dict[int, list[Segment]]:
    """Segments of every episode in a ``segments`` table, sorted by start."""
    cols = table.select(["episode_index", "start", "end", "label"]).to_pydict()
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in zip(cols["episode_index"], cols["start"], cols["end"], cols["label"], strict=True):
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    for segs in out.values():
        segs.sort(key=lambda s: (s.start, s.end))
    return out


def validate_segments(table: pa.Table, lengths: Mapping[int, int], where: str = "segments") -> None:
    """Check that ``table`` covers every episode of ``lengths`` exactly, and no other episode.

    Raises :class:`SegmentError` naming ``where``, the episode and the frames of the first overlap,
    gap, out-of-range segment, missing episode or unexpected episode.
    """
    by_ep = table_segments(table)
    extra = sorted(set(by_ep) - set(lengths))
    if extra:
        raise SegmentError(f"{where}: episode(s) {extra} have segments but are not in the dataset")
    for ep in sorted(lengths):
        if ep not in by_ep:
            raise SegmentError(
                f"{where}: episode {ep} has no segments; expected a cover of [0, {lengths[ep]})"
            )
        check_cover(by_ep[ep], int(lengths[ep]), ep, where)


# -- gripper-event precision forcing (paper §C) -------------------------------------------------------------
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


def gripper_event_windows(
    frames: np.ndarray, length: int, eps: float = 3.0, min_samples: int = 1, pad: int = 2
) -> list[tuple[int, int]]:
    """Cluster candidate frames in time with DBSCAN; each cluster's ``[min - pad, max + pad]`` as ``[a, b)``.

    Windows are clipped to ``[0, length)``; overlapping windows are returned as they are (forcing is
    idempotent). DBSCAN noise points (only possible with ``min_samples > 1``) are dropped.
    """
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size == 0:
        return []
    from sklearn.cluster import DBSCAN

    labels = DBSCAN(eps=eps, min_samples=min_samples).fit(frames.reshape(-1, 1).astype(float)).labels_
    out = []
    for c in sorted(set(labels.tolist()) - {-1}):
        members = frames[labels == c]
        a = max(0, int(members.min()) - pad)
        b = min(length, int(members.max()) + pad + 1)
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
