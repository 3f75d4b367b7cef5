"""Segmentation metrics: predicted casual/precision segments against ground truth, per episode and overall.

    report = evaluate_segments(Path("out/seed_labels"), Path("data/sample/raw"))   # or the .parquet files
    report["overall"]["frame_accuracy"]

CLI: ``espada evaluate segments --pred PRED --truth TRUTH [--json]``. ``PRED``/``TRUTH`` are a
``segments`` table, a stage folder holding ``segments.parquet``, or a sample dataset root (its
``sim/phases.parquet``). Episodes evaluated are those of ``PRED``; each must exist in ``TRUTH``, and both
must cover the episode ``[0, T)`` exactly (``T`` from the truth), or the evaluation stops naming the
episode and frames.

Before any segment-level metric, touching segments with the same label are joined on both sides
(the truth's ``descend`` + ``grasp`` phases are one precision segment). For one episode of ``T``
frames with truth segments ``S*`` and predicted segments ``S``:

* ``frame_accuracy`` = ``(1/T) * #{t : label_pred(t) == label_true(t)}``.
* ``segment_iou`` (the paper's "macro segment F1 IoU"): for each label ``c``, recall-IoU ``R_c`` is the
  mean over truth segments of label ``c`` of their best IoU (frames, intersection over union) with a
  predicted segment of label ``c``, and precision-IoU ``P_c`` the mean over predicted segments of
  label ``c`` of their best IoU with a truth segment of label ``c``; ``F_c = 2 P_c R_c / (P_c + R_c)``
  (0 when both are 0, or when ``c`` is on one side only); ``segment_iou`` is the mean of ``F_c`` over the
  labels present on either side.
* ``segment_f1`` (at IoU >= 0.5): predicted and truth segments are matched one to one, same label and
  IoU >= 0.5, greedily by decreasing IoU (earlier segments first on ties); with ``TP`` matches,
  ``P = TP/|S|``, ``R = TP/|S*|``, ``F1 = 2PR/(P+R)`` (0 when ``TP = 0``).
* ``boundary_mae`` (frames): for each internal truth boundary (a start of a truth segment other than
  0), the distance to the nearest predicted boundary, the episode's ends 0 and ``T`` counting as
  boundaries (a missed boundary costs its distance to the nearer end); the mean over truth
  boundaries. ``None`` when the truth has one segment.
* ``n_pred`` / ``n_true``: segment counts after joining; ``count_match`` is ``n_pred == n_true``.

``overall``: ``frame_accuracy`` pooled over all frames of all episodes, ``mean_frame_accuracy`` the
mean of the per-episode values, the other metrics averaged over episodes (``boundary_mae`` over
episodes where it is defined), and ``count_match`` the fraction of episodes whose counts agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import InputError
from tasks.schemas import LABELS
from tasks.segments import (
    Segment,
    check_cover,
    merge_adjacent,
    read_segments,
    segments_path,
    segments_to_codes,
    table_segments,
)


def resolve_segments(path: Path) -> Path:
    """The ``segments`` table behind ``path`` (see :func:`tasks.segments.segments_path`)."""
    return segments_path(path)


def _iou(a: Segment, b: Segment) -> float:
    inter = max(0, min(a.end, b.end) - max(a.start, b.start))
    union = (a.end - a.start) + (b.end - b.start) - inter
    return inter / union if union else 0.0


def segment_iou(pred: list[Segment], truth: list[Segment]) -> float:
    """Macro segment F1-IoU (module docstring)."""
    scores = []
    for c in LABELS:
        p = [s for s in pred if s.label == c]
        t = [s for s in truth if s.label == c]
        if not p and not t:
            continue
        if not p or not t:
            scores.append(0.0)
            continue
        rec = float(np.mean([max(_iou(x, y) for y in p) for x in t]))
        prec = float(np.mean([max(_iou(x, y) for y in t) for x in p]))
        scores.append(2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0)
    return float(np.mean(scores)) if scores else 0.0


def segment_f1(pred: list[Segment], truth: list[Segment], threshold: float = 0.5) -> float:
    """F1 of one-to-one same-label matches with IoU >= ``threshold`` (module docstring)."""
    if not pred or not truth:
        return 0.0
    cands = sorted(
        ((_iou(p, t), i, j) for i, p in enumerate(pred) for j, t in enumerate(truth) if p.label == t.label),
        key=lambda x: (-x[0], x[1], x[2]),
    )
    used_p: set[int] = set()
    used_t: set[int] = set()
    tp = 0
    for iou, i, j in cands:
        if iou < threshold:
            break
        if i in used_p or j in used_t:
            continue
        used_p.add(i)
        used_t.add(j)
        tp += 1
    if tp == 0:
        return 0.0
    p, r = tp / len(pred), tp / len(truth)
    return 2 * p * r / (p + r)


def boundary_mae(pred: list[Segment], truth: list[Segment], length: int) -> float | None:
    """Mean distance (frames) from each internal truth boundary to the nearest predicted boundary or end."""
    tb = [s.start for s in truth if s.start > 0]
    if not tb:
        return None
    pb = np.array(sorted({s.start for s in pred if s.start > 0} | {0, length}))
    return float(np.mean([np.abs(pb - b).min() for b in tb]))


def episode_metrics(pred: list[Segment], truth: list[Segment], length: int) -> dict[str, Any]:
    """All metrics of one episode; both lists must cover ``[0, length)``."""
    p, t = merge_adjacent(pred), merge_adjacent(truth)
    yp, yt = segments_to_codes(p, length), segments_to_codes(t, length)
    correct = int((yp == yt).sum())
    return {
        "frames": length,
        "correct_frames": correct,
        "frame_accuracy": correct / length,
        "segment_iou": segment_iou(p, t),
        "segment_f1": segment_f1(p, t),
        "boundary_mae": boundary_mae(p, t, length),
        "n_pred": len(p),
        "n_true": len(t),
        "count_match": len(p) == len(t),
    }


def evaluate_segments(pred: Path, truth: Path, episodes: Sequence[int] | None = None) -> dict[str, Any]:
    """Per-episode and overall metrics of ``pred`` against ``truth`` (see the module docstring), on
    ``episodes`` (each must be in both) or every predicted episode. Either table may be a stage folder,
    a sample dataset (its ``sim/phases.parquet``) or a Parquet/CSV/JSON file a person wrote."""
    pred_path, truth_path = segments_path(pred), segments_path(truth)
    p_by = table_segments(read_segments(pred_path))
    t_by = table_segments(read_segments(truth_path))
    if not p_by:
        raise InputError(f"{pred_path}: the predicted segments table is empty")
    if episodes is not None:
        absent = sorted(set(episodes) - set(p_by))
        if absent:
            raise InputError(
                f"{pred_path}: --episodes {absent} have no predicted segments (predicted: {sorted(p_by)})"
            )
        p_by = {e: p_by[e] for e in episodes}
    missing = sorted(set(p_by) - set(t_by))
    if missing:
        raise InputError(
            f"{truth_path}: no truth for predicted episode(s) {missing}; truth has {sorted(t_by)}"
        )
    scores: dict[str, dict[str, Any]] = {}
    for ep in sorted(p_by):
        truth_segs = t_by[ep]
        length = max(s.end for s in truth_segs)
        check_cover(truth_segs, length, ep, str(truth_path))
        check_cover(p_by[ep], length, ep, str(pred_path))
        scores[str(ep)] = episode_metrics(p_by[ep], truth_segs, length)
    vals = list(scores.values())
    maes = [v["boundary_mae"] for v in vals if v["boundary_mae"] is not None]
    overall = {
        "episodes": len(vals),
        "frames": sum(v["frames"] for v in vals),
        "frame_accuracy": sum(v["correct_frames"] for v in vals) / sum(v["frames"] for v in vals),
        "mean_frame_accuracy": float(np.mean([v["frame_accuracy"] for v in vals])),
        "segment_iou": float(np.mean([v["segment_iou"] for v in vals])),
        "segment_f1": float(np.mean([v["segment_f1"] for v in vals])),
        "boundary_mae": float(np.mean(maes)) if maes else None,
        "n_pred": float(np.mean([v["n_pred"] for v in vals])),
        "n_true": float(np.mean([v["n_true"] for v in vals])),
        "count_match": float(np.mean([v["count_match"] for v in vals])),
    }
    return {"pred": str(pred_path), "truth": str(truth_path), "episodes": scores, "overall": overall}
