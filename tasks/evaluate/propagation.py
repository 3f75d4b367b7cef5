"""One protocol for scoring label propagation settings against ground truth (issue 30's benchmarks).

    labels = propagate_targets(reader, seeds, params, targets, stats)     # {episode: EpisodeResult}
    rows = score_targets(labels, truth, fps)                              # per-episode metrics
    summary = summarise(rows)                                             # the benchmark table's row

``benchmarks/g1_propagation.py`` and ``benchmarks/sim_propagation.py`` run every setting through
:class:`tasks.propagate.stage.Propagator`, the code the ``propagate`` stage runs, in memory (no tables
written), so a setting's figures are the stage's. Metrics per target episode are
:func:`tasks.evaluate.segments.episode_metrics` plus:

* ``slivers``: predicted segments shorter than :data:`SLIVER_S` seconds (the issue's 1-3 frame spans);
* ``shortest``: the shortest predicted segment, frames;
* ``confidence``: the mean per-frame confidence, and ``confidence_accuracy`` the frame accuracy in
  confidence bins (how far the confidence can be trusted as a ranking).
"""

from __future__ import annotations

import csv
import itertools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.dataset.reader import DatasetReader
from tasks.evaluate.segments import episode_metrics
from tasks.params import Params, PropagateParams
from tasks.propagate.features import FeatureStats
from tasks.propagate.stage import EpisodeResult, Propagator
from tasks.segments import Segment, codes_to_segments, merge_adjacent, segments_to_codes

SLIVER_S = 0.2
"""A predicted segment shorter than this (seconds; 6 frames at 30 fps, 10 at 50) counts as a sliver; the
simulator's shortest true segment is 10 frames at 50 fps, the G1 hand labels' 40 frames at 30 fps."""
CONFIDENCE_BINS = (0.0, 0.5, 0.7, 0.85, 1.01)

TODAY: dict[str, Any] = {"min_segment_s": 0.0, "combine": "best", "boundary_events": (), "method": "dtw"}
"""The defaults before issue 30, spelled out so the row stays today's whatever the defaults become."""
SETTINGS: dict[str, dict[str, Any]] = {
    "today (best seed)": {},
    "1 min_segment 0.2s": {"min_segment_s": 0.2},
    "1 min_segment 0.5s": {"min_segment_s": 0.5},
    "1 min_segment 1.0s": {"min_segment_s": 1.0},
    "2 vote": {"combine": "vote"},
    "3 events gripper 0.3s": {"boundary_events": ("gripper",), "event_window_s": 0.3},
    "3 events speed 0.3s": {"boundary_events": ("speed",), "event_window_s": 0.3},
    "3 events gripper+speed 0.3s": {"boundary_events": ("gripper", "speed"), "event_window_s": 0.3},
    "3 events gripper+speed 0.5s": {"boundary_events": ("gripper", "speed"), "event_window_s": 0.5},
    "3 events relation 0.3s": {"boundary_events": ("relation",), "event_window_s": 0.3},
    "3 events relation 0.05+0.14 0.3s": {
        "boundary_events": ("relation",),
        "event_window_s": 0.3,
        "relation_thresholds": (0.05, 0.14),
    },
    "snap in seconds 0.24s/0.1s": {"snap_window_s": 0.24, "snap_pool_s": 0.1},
    "snap in seconds 0.4s/0.17s": {"snap_window_s": 0.4, "snap_pool_s": 0.17},
    "no snap": {"snap_window": 0},
    "rho 0.15 (fixed band)": {"rho": 0.15},
    "auto_rho_min 0.1": {"auto_rho_min": 0.1},
    "4 learned gbt": {"method": "learned", "learned_model": "gbt"},
    "4 learned logreg": {"method": "learned", "learned_model": "logreg"},
    "4 dtw+learned gbt": {"method": "dtw+learned", "learned_model": "gbt"},
    "4 dtw+learned logreg": {"method": "dtw+learned", "learned_model": "logreg"},
    "2+1 vote, min_segment 0.5s": {"combine": "vote", "min_segment_s": 0.5},
}
SIM_SETTINGS = (
    "today (best seed)",
    "1 min_segment 0.2s",
    "2 vote",
    "3 events gripper 0.3s",
    "3 events gripper+speed 0.3s",
    "3 events relation 0.3s",
    "snap in seconds 0.24s/0.1s",
    "no snap",
    "rho 0.15 (fixed band)",
    "auto_rho_min 0.1",
)
"""The settings the simulator benchmark runs (50-episode datasets at 50 fps: the whole list would take
most of an hour on two cores; the learned baselines alone take about 4 minutes per dataset there, so
they run with ``--settings "4 learned gbt,4 dtw+learned gbt"``); the G1 benchmark runs all of
:data:`SETTINGS`."""
NEW_DEFAULT = "new default"


def params_of(setting: dict[str, Any] | None) -> Params:
    """``None``: the current defaults; else today's defaults with the setting's overrides."""
    if setting is None:
        return Params()
    return Params(propagate=PropagateParams(**{**TODAY, **setting}))


def propagate_targets(
    reader: DatasetReader,
    seeds: Mapping[int, list[Segment]],
    params: Params,
    targets: Sequence[int],
    stats: FeatureStats | None = None,
    distances: Mapping[int, Mapping[str, np.ndarray]] | None = None,
) -> dict[int, EpisodeResult]:
    """Labels of ``targets`` from ``seeds`` exactly as the propagate stage computes them (``distances``:
    the relations' ``r_t``, :func:`tasks.propagate.relations.read_distances`)."""
    prop = Propagator.build(reader, dict(seeds), params, stats, distances)
    return {t: prop.episode(reader.read_episode(t)) for t in targets}


def score_targets(
    labels: Mapping[int, EpisodeResult], truth: Mapping[int, list[Segment]], fps: float
) -> list[dict[str, Any]]:
    """Per-episode metrics of ``labels`` against ``truth`` (module docstring)."""
    rows = []
    for ep, r in sorted(labels.items()):
        pred = codes_to_segments(r.codes)
        m = episode_metrics(pred, truth[ep], r.length)
        lengths = [s.length for s in merge_adjacent(pred)]
        m["episode"] = ep
        m["slivers"] = int(sum(n < SLIVER_S * fps for n in lengths))
        m["shortest"] = int(min(lengths))
        conf = np.ones(r.length) if r.confidence is None else r.confidence
        correct = segments_to_codes(truth[ep], r.length) == r.codes
        m["confidence"] = float(conf.mean())
        m["_conf"], m["_correct"] = conf, correct
        rows.append(m)
    return rows


def summarise(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean metrics over target episodes (boundary MAE over those where it is defined), sliver total."""
    mae = [m["boundary_mae"] for m in rows if m["boundary_mae"] is not None]
    conf = np.concatenate([m["_conf"] for m in rows]) if rows else np.zeros(0)
    correct = np.concatenate([m["_correct"] for m in rows]) if rows else np.zeros(0, bool)
    bins = []
    for lo, hi in itertools.pairwise(CONFIDENCE_BINS):
        inside = (conf >= lo) & (conf < hi)
        bins.append(
            {
                "bin": f"[{lo:.2f}, {min(hi, 1.0):.2f}]",
                "frames": int(inside.sum()),
                "accuracy": float(correct[inside].mean()) if inside.any() else None,
            }
        )
    return {
        "frame_accuracy": float(np.mean([m["frame_accuracy"] for m in rows])),
        "segment_iou": float(np.mean([m["segment_iou"] for m in rows])),
        "boundary_mae": float(np.mean(mae)) if mae else float("nan"),
        "slivers": int(sum(m["slivers"] for m in rows)),
        "shortest": int(min(m["shortest"] for m in rows)),
        "pairs": len(rows),
        "confidence_bins": bins,
    }


def write_results(
    table: Mapping[str, Mapping[str, Any]],
    results: Path,
    stem: str,
    title: str,
    protocols: Sequence[str],
    name_cols: Sequence[str] = ("setting",),
) -> None:
    """``STEM.csv``, ``STEM.md`` and ``STEM.json`` under ``results``; a table key holding ``" | "`` fills
    the ``name_cols`` columns (``dataset | setting``)."""
    results.mkdir(parents=True, exist_ok=True)
    cols = ["frame_accuracy", "segment_iou", "boundary_mae", "slivers", "shortest", "pairs"]
    with (results / f"{stem}.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*name_cols, "protocol", *cols])
        for name, res in table.items():
            for proto in protocols:
                if proto in res:
                    w.writerow([*name.split(" | "), proto, *(res[proto][c] for c in cols)])
    lines = [
        f"# {title}",
        "",
        "| "
        + " | ".join(name_cols)
        + " | protocol | frame acc | seg IoU | bnd MAE | slivers | shortest | pairs |",
        "|---" * (len(name_cols) + 7) + "|",
    ]
    for name, res in table.items():
        for proto in protocols:
            if proto in res:
                r = res[proto]
                lines.append(
                    f"| {name} | {proto} | {r['frame_accuracy']:.3f} | {r['segment_iou']:.3f} | "
                    f"{r['boundary_mae']:.1f} | {r['slivers']} | {r['shortest']} | {r['pairs']} |"
                )
    (results / f"{stem}.md").write_text("\n".join(lines) + "\n")
    (results / f"{stem}.json").write_text(json.dumps(table, indent=2, default=str))
