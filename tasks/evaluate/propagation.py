"""One protocol for scoring label propagation settings against ground truth (issue 30's benchmarks).

    labels = propagate_targets(reader, seeds, params, targets, stats)     # {episode: EpisodeResult}
    rows = score_targets(labels, truth, fps)                              # per-episode metrics
    summary = summarise(rows)                                             # the benchmark table's row
    cache = RunCache(reader)              # one per dataset and run: propagate_targets(..., cache=cache)

``benchmarks/g1_propagation.py`` and ``benchmarks/sim_propagation.py`` run every setting through
:class:`tasks.propagate.stage.Propagator`, the code the ``propagate`` stage runs, in memory (no tables
written), so a setting's figures are the stage's. Metrics per target episode are
:func:`tasks.evaluate.segments.episode_metrics` plus:

* ``slivers``: predicted segments shorter than :data:`SLIVER_S` seconds (the issue's 1-3 frame spans);
* ``shortest``: the shortest predicted segment, frames;
* ``confidence``: the mean per-frame confidence, and ``confidence_accuracy`` the frame accuracy in
  confidence bins (how far the confidence can be trusted as a ranking).

A run's settings share most of their work: the same episodes are read, the same seed/target pairs
aligned under the same band, the same classifier trained on the same seeds. :class:`RunCache` keeps
them for one run: episodes by index, alignments by the *content* of the two feature arrays and the band
settings, classifiers by the seeds' features and labels and the model. A hit returns exactly what the
computation would return, so it cannot change a figure; a setting that changes the features or the
band misses and computes its own.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.dataset.reader import DatasetReader, Episode
from tasks.evaluate.segments import episode_metrics
from tasks.params import Params, PropagateParams
from tasks.propagate.dtw import DTWResult
from tasks.propagate.features import FeatureStats
from tasks.propagate.learned import FrameClassifier
from tasks.propagate.stage import EpisodeResult, Propagator, Seed, align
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
    "2 vote T0.02": {"combine": "vote", "vote_temperature": 0.02},
    "2 vote T0.1": {"combine": "vote", "vote_temperature": 0.1},
    "2 vote T0.5": {"combine": "vote", "vote_temperature": 0.5},
    "3 kind windows g0.5s/s0.15s": {
        "boundary_events": ("gripper", "speed"),
        "event_windows_s": {"gripper": 0.5, "speed": 0.15},
    },
    "3 kind windows g0.15s/s0.5s": {
        "boundary_events": ("gripper", "speed"),
        "event_windows_s": {"gripper": 0.15, "speed": 0.5},
    },
    "3 kind windows g0.3s/s0.1s": {
        "boundary_events": ("gripper", "speed"),
        "event_windows_s": {"gripper": 0.3, "speed": 0.1},
    },
    "3 kind windows g0.15s/s0.1s/r0.5s": {
        "boundary_events": ("gripper", "speed", "relation"),
        "event_windows_s": {"gripper": 0.15, "speed": 0.1, "relation": 0.5},
    },
}
VOTE_SETTINGS = ("2 vote", "2 vote T0.02", "2 vote T0.1", "2 vote T0.5")
"""The settings whose seeds vote: the benchmarks run them with two seeds too."""
SIM_SETTINGS = (
    "today (best seed)",
    "1 min_segment 0.2s",
    "1 min_segment 0.5s",
    *VOTE_SETTINGS,
    "3 events gripper 0.3s",
    "3 events gripper+speed 0.3s",
    "3 events relation 0.3s",
    "3 kind windows g0.5s/s0.15s",
    "3 kind windows g0.15s/s0.5s",
    "3 kind windows g0.3s/s0.1s",
    "3 kind windows g0.15s/s0.1s/r0.5s",
    "snap in seconds 0.24s/0.1s",
    "no snap",
    "rho 0.15 (fixed band)",
    "auto_rho_min 0.1",
    "4 learned gbt",
    "4 dtw+learned gbt",
)
"""The settings the simulator benchmark runs: one or more of each of items 1-4 and the other options
(the G1 benchmark runs all of :data:`SETTINGS`); with :class:`RunCache` a setting that differs from
another only after the alignment costs no DTW."""
NEW_DEFAULT = "new default"


def _digest(x: np.ndarray) -> tuple[tuple[int, ...], str, bytes]:
    a = np.ascontiguousarray(x)
    return a.shape, a.dtype.str, hashlib.blake2b(a.tobytes(), digest_size=16).digest()


class RunCache:
    """Episodes, alignments and classifiers of one benchmark run, shared by its settings (module docstring)."""

    def __init__(self, reader: DatasetReader) -> None:
        self.reader = reader
        self._episodes: dict[int, Episode] = {}
        self._alignments: dict[tuple[Any, ...], tuple[DTWResult, float]] = {}
        self._classifiers: dict[tuple[Any, ...], FrameClassifier] = {}
        self.hits = {"episode": 0, "align": 0, "classifier": 0}
        self.misses = {"episode": 0, "align": 0, "classifier": 0}

    def episode(self, index: int) -> Episode:
        if index in self._episodes:
            self.hits["episode"] += 1
        else:
            self.misses["episode"] += 1
            self._episodes[index] = self.reader.read_episode(index)
        return self._episodes[index]

    def align(self, seed: np.ndarray, target: np.ndarray, params: PropagateParams) -> tuple[DTWResult, float]:
        """:func:`tasks.propagate.stage.align`, memoised by content and band settings."""
        band = (params.rho, params.auto_rho_min, params.auto_rho_max, params.auto_rho_tol)
        key = (_digest(seed), _digest(target), band)
        if key in self._alignments:
            self.hits["align"] += 1
        else:
            self.misses["align"] += 1
            self._alignments[key] = align(seed, target, params)
        return self._alignments[key]

    def classifier(self, seeds: list[Seed], params: PropagateParams) -> FrameClassifier:
        """The seeds' frame classifier (:class:`FrameClassifier`), memoised by seeds and model."""
        key = (params.learned_model, *((_digest(s.features), _digest(s.codes)) for s in seeds))
        if key in self._classifiers:
            self.hits["classifier"] += 1
        else:
            self.misses["classifier"] += 1
            self._classifiers[key] = FrameClassifier.fit(
                [(s.features, s.codes) for s in seeds], params.learned_model
            )
        return self._classifiers[key]

    def summary(self) -> str:
        return ", ".join(f"{k} {self.hits[k]} hits / {self.misses[k]} computed" for k in self.hits)


class _CachedReader(DatasetReader):
    """The run's dataset with :meth:`read_episode` served from its :class:`RunCache`."""

    def __init__(self, cache: RunCache) -> None:
        super().__init__(cache.reader.root)
        self._cache = cache

    def read_episode(self, episode_index: int) -> Episode:
        return self._cache.episode(episode_index)


class RunLog:
    """Progress and the record of one benchmark run: ``[k/N] step: s (elapsed, about m left)`` lines,
    then the command, wall time and load averages (``os.getloadavg``, sampled at every step) for the
    results folder."""

    def __init__(self, total: int) -> None:
        self.total, self.done = total, 0
        self.t0 = time.perf_counter()
        self.started = time.strftime("%Y-%m-%d %H:%M:%S")
        self.loads = [os.getloadavg()]

    def step(self, name: str, seconds: float) -> None:
        self.done += 1
        self.loads.append(os.getloadavg())
        elapsed = time.perf_counter() - self.t0
        left = elapsed / self.done * (self.total - self.done)
        print(
            f"[{self.done}/{self.total}] {name}: {seconds:.1f} s (elapsed {elapsed / 60:.1f} min, "
            f"about {left / 60:.1f} min left, load {self.loads[-1][0]:.1f})",
            flush=True,
        )

    def record(self, argv: Sequence[str], **extra: Any) -> dict[str, Any]:
        one = [la[0] for la in self.loads]
        return {
            "command": "nice -n 10 .venv/bin/python " + " ".join(argv),
            "started": self.started,
            "seconds": round(time.perf_counter() - self.t0, 1),
            "steps": self.done,
            "load_average_1min": {"start": one[0], "mean": float(np.mean(one)), "max": max(one)},
            "load_average_at_end": list(os.getloadavg()),
            "cpu_cores": os.cpu_count(),
            **extra,
        }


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
    cache: RunCache | None = None,
) -> dict[int, EpisodeResult]:
    """Labels of ``targets`` from ``seeds`` exactly as the propagate stage computes them (``distances``:
    the relations' ``r_t``, :func:`tasks.propagate.relations.read_distances`; ``cache``: the run's
    :class:`RunCache`, which shares what the run's settings have in common)."""
    if cache is None:
        prop = Propagator.build(reader, dict(seeds), params, stats, distances)
        return {t: prop.episode(reader.read_episode(t)) for t in targets}
    prop = Propagator.build(
        _CachedReader(cache), dict(seeds), params, stats, distances, cache.align, cache.classifier
    )
    return {t: prop.episode(cache.episode(t)) for t in targets}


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
