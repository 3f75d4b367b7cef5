"""propagate stage: carry seed labels to every episode by banded DTW (paper §B), then force precision
around gripper events (paper §C).

    espada stage propagate --dataset DIR --seed-labels FILE|DIR --out DIR [--params params.yaml]

Writes ``OUT/segments.parquet`` (every episode; provenance: seed episode, DTW cost, snap offsets) and
``OUT/frame_labels.parquet`` (one row per frame, ``forced`` where gripper forcing set precision), one
row group per episode, streamed: episodes are read, aligned and written one at a time, ``workers``
in flight, so memory does not grow with the dataset.

Beyond the paper, for real teleoperation whose phases differ in timing:

* ``rho: auto`` picks the band per target: starting at ``rho = 0.05`` it widens the band by x1.5
  (0.05, 0.075, 0.1125, ...) up to ``auto_rho_max`` while the mean squared local cost along the path,
  ``cost^2 / len(path)``, still falls by at least ``auto_rho_tol`` (relative) per step; it keeps the
  last width whose widening paid off. A band that clips the true alignment shows as a cost that keeps
  falling; one that already contains it as a plateau.
* several seed episodes: each target takes the labels of the seed it aligns with best, by the same
  length-normalised cost.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tasks.dataset.reader import DatasetReader, Episode, gripper_dims
from tasks.manifest import StageManifest, code_sha256, input_ref, write_manifest
from tasks.params import PropagateParams
from tasks.propagate import dtw as dtw_mod
from tasks.propagate import features as feat_mod
from tasks.propagate import seeds as seeds_mod
from tasks.propagate import transfer as transfer_mod
from tasks.propagate.dtw import DTWResult, dtw_path
from tasks.propagate.features import FeatureStats, episode_features
from tasks.propagate.seeds import read_seed_labels
from tasks.propagate.transfer import MappedSegment, index_map, mapped_codes, transfer_segments
from tasks.schemas import LABELS, SEGMENTS, TableWriter, atomic_dir, conform
from tasks.segments import (
    Segment,
    codes_to_segments,
    force_precision,
    gripper_forcing_windows,
    gripper_groups,
    gripper_range,
    hand_signal,
    normalise_gripper,
)

log = logging.getLogger(__name__)

AUTO_RHO_START = 0.05
AUTO_RHO_GROWTH = 1.5


def code_version() -> str:
    import tasks.segments as segments_mod

    return code_sha256(dtw_mod, feat_mod, seeds_mod, transfer_mod, segments_mod, Path(__file__))


@dataclass(frozen=True)
class Seed:
    episode: int
    features: np.ndarray
    segments: list[Segment]


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    length: int
    seed: int
    cost: float
    rho: float | None
    segments: list[MappedSegment]
    codes: np.ndarray
    forced: np.ndarray


def mean_sq_cost(res: DTWResult) -> float:
    """Length-normalised alignment cost: mean squared local cost along the path."""
    return float(res.cost) ** 2 / max(len(res.path), 1)


def align(seed: np.ndarray, target: np.ndarray, params: PropagateParams) -> tuple[DTWResult, float]:
    """DTW with the configured band; for ``rho: auto`` the widening rule of the module docstring."""
    if params.rho != "auto":
        return dtw_path(seed, target, rho=float(params.rho)), float(params.rho)
    rho = AUTO_RHO_START
    best = dtw_path(seed, target, rho=rho)
    best_rho = rho
    while rho * AUTO_RHO_GROWTH <= params.auto_rho_max + 1e-12:
        rho *= AUTO_RHO_GROWTH
        res = dtw_path(seed, target, rho=rho)
        before, after = mean_sq_cost(best), mean_sq_cost(res)
        if before <= 0 or (before - after) / before < params.auto_rho_tol:
            break
        best, best_rho = res, rho
    return best, best_rho


def propagate_episode(
    seeds: Sequence[Seed],
    features: np.ndarray,
    episode: int,
    gripper: np.ndarray,
    params: PropagateParams,
    fps: float | None = None,
) -> EpisodeResult:
    """Labels of one target episode from the best-aligned seed, then gripper-event forcing."""
    tk = features.shape[0]
    own = next((s for s in seeds if s.episode == episode), None)
    if own is not None:  # a seed keeps its own labels
        segs = [MappedSegment(s.start, s.end, s.label, 0, 0, s.start, s.end) for s in own.segments]
        best_seed, cost, rho = own.episode, 0.0, None
    elif tk < 2 * params.snap_pool or tk < 2:
        log.warning("episode %d: %d frames, too short to align; labelled precision throughout", episode, tk)
        segs, best_seed, cost, rho = [], seeds[0].episode, float("nan"), None
    else:
        best: tuple[float, Seed, DTWResult, float] | None = None
        for seed in seeds:
            res, used_rho = align(seed.features, features, params)
            score = mean_sq_cost(res)
            if best is None or score < best[0]:
                best = (score, seed, res, used_rho)
        assert best is not None
        _, seed, res, rho = best
        m = index_map(res.path, seed.features.shape[0], tk)
        segs = transfer_segments(
            seed.segments, m, seed.features, features, params.snap_window, params.snap_pool
        )
        best_seed, cost = seed.episode, float(res.cost)
    codes = mapped_codes(segs, tk)
    windows = gripper_forcing_windows(gripper, params.gripper, fps)
    codes, forced = force_precision(codes, windows)
    return EpisodeResult(episode, tk, best_seed, cost, rho, segs, codes, forced)


def _episode_tables(r: EpisodeResult) -> tuple[pa.Table, pa.Table]:
    """Rows of segments (runs of the final labels, with provenance) and frame_labels for one episode."""
    runs = codes_to_segments(r.codes)
    by_start = {s.start: s for s in r.segments}
    by_end = {s.end: s for s in r.segments}
    notes, snap_a, snap_b = [], [], []
    for run in runs:
        inside = r.forced[run.start : run.end]
        src = by_start.get(run.start)
        dst = by_end.get(run.end)
        if inside.all():
            note = "gripper_forced"
        elif not any(s.start < run.end and s.end > run.start for s in r.segments):
            note = "uncovered"
        else:
            note = None
        if r.rho is not None and note is None:
            note = f"rho={r.rho:.4g}"
        notes.append(note)
        snap_a.append(src.snap_start if src is not None else None)
        snap_b.append(dst.snap_end if dst is not None else None)
    n = len(runs)
    seg = pa.table(
        {
            "episode_index": pa.array([r.episode] * n, pa.int64()),
            "start": pa.array([s.start for s in runs], pa.int64()),
            "end": pa.array([s.end for s in runs], pa.int64()),
            "label": pa.array([s.label for s in runs], pa.string()),
            "source": pa.array(["propagate"] * n, pa.string()),
            "seed_episode": pa.array([r.seed] * n, pa.int64()),
            "dtw_cost": pa.array([None if np.isnan(r.cost) else r.cost] * n, pa.float64()),
            "snap_start": pa.array(snap_a, pa.int32()),
            "snap_end": pa.array(snap_b, pa.int32()),
            "note": pa.array(notes, pa.string()),
        }
    )
    labels = np.asarray(LABELS, dtype=object)[r.codes.astype(np.int64)]
    frames = pa.table(
        {
            "episode_index": pa.array(np.full(r.length, r.episode, np.int64)),
            "frame_index": pa.array(np.arange(r.length, dtype=np.int64)),
            "label": pa.array(labels.tolist(), pa.string()),
            "forced": pa.array(r.forced),
        }
    )
    return conform(seg, SEGMENTS, "propagate segments"), frames


def _features(ep: Episode, params: PropagateParams) -> np.ndarray:
    return episode_features(ep.action, ep.state, ep.velocity, groups=params.features)


def fit_stats(reader: DatasetReader, params: PropagateParams) -> FeatureStats:
    """Dataset-level z-score statistics of the features, streaming over every episode."""
    return FeatureStats.fit(_features(ep, params) for ep in reader.iter_episodes())


def propagate_labels(
    dataset: Path,
    seed_labels: Path,
    out_dir: Path,
    params: PropagateParams,
    episodes: Sequence[int] | None = None,
    progress: bool = True,
) -> StageManifest:
    """Propagate the seed labels to ``episodes`` (default: all) of ``dataset``; publish ``out_dir`` atomically."""
    started = time.time()
    reader = DatasetReader(dataset)
    lengths = {i: m.length for i, m in reader.episodes.items()}
    seed_segments = read_seed_labels(seed_labels, lengths)
    if params.seed_episodes is not None:
        missing = sorted(set(params.seed_episodes) - set(seed_segments))
        if missing:
            raise ValueError(
                f"{seed_labels}: propagate.seed_episodes lists {missing}, which have no labels there "
                f"(labelled episodes: {sorted(seed_segments)})"
            )
        seed_segments = {k: v for k, v in seed_segments.items() if k in params.seed_episodes}
    targets = sorted(episodes) if episodes is not None else reader.episode_indices
    for ep in targets:
        reader.episode(ep)  # existence check with a clear message

    stats = fit_stats(reader, params)
    seeds = [
        Seed(ep, stats.apply(_features(reader.read_episode(ep), params)), segs)
        for ep, segs in sorted(seed_segments.items())
    ]
    dims = gripper_dims(reader.info, params.gripper.dims)
    g_range = gripper_range(reader, dims)
    hands = gripper_groups(reader.info, dims)

    def work(ep: Episode) -> EpisodeResult:
        x = stats.apply(_features(ep, params))
        g = hand_signal(normalise_gripper(ep.action[:, list(dims)], *g_range), hands)
        return propagate_episode(seeds, x, ep.index, g, params, reader.info.fps)

    costs: list[float] = []
    precision_frames = frames = forced_frames = 0
    rhos: list[float] = []
    with atomic_dir(out_dir) as tmp:
        seg_w = TableWriter(tmp / "segments.parquet", "segments")
        lab_w = TableWriter(tmp / "frame_labels.parquet", "frame_labels")
        with seg_w, lab_w:
            for r in _run_ordered(
                work, reader.iter_episodes(targets), params.workers, len(targets), progress
            ):
                seg, lab = _episode_tables(r)
                seg_w.write(seg)
                lab_w.write(lab)
                if r.episode not in seed_segments and not np.isnan(r.cost):
                    costs.append(r.cost)
                if r.rho is not None:
                    rhos.append(r.rho)
                frames += r.length
                precision_frames += int((r.codes == 1).sum())
                forced_frames += int(r.forced.sum())
        metrics: dict[str, Any] = {
            "episodes": len(targets),
            "frames": frames,
            "precision_fraction": precision_frames / max(frames, 1),
            "forced_fraction": forced_frames / max(frames, 1),
            "dtw_cost_mean": float(np.mean(costs)) if costs else None,
            "seconds": time.time() - started,
        }
        if params.rho == "auto" and rhos:
            metrics["auto_rho"] = {"mean": float(np.mean(rhos)), "max": float(np.max(rhos))}
        write_manifest(
            tmp,
            "propagate",
            [tmp / "segments.parquet", tmp / "frame_labels.parquet"],
            params,
            code_version(),
            inputs=[
                input_ref("dataset", Path(dataset) / "meta" / "info.json"),
                input_ref("seed_labels", Path(seed_labels)),
            ],
            backend={
                "aligner": "banded_dtw",
                "seed_episodes": sorted(seed_segments),
                "gripper_dims": list(dims),
            },
            metrics=metrics,
            started=started,
            publish_as=Path(out_dir),
        )
    from tasks.manifest import read_manifest

    return read_manifest(out_dir)


def _run_ordered(
    fn: Any, items: Iterator[Episode], workers: int, total: int, progress: bool
) -> Iterator[EpisodeResult]:
    """``fn`` over ``items`` on ``workers`` threads, results in input order, at most ``2 * workers`` in flight."""
    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("propagate", total=total)
        if workers <= 1:
            for it in items:
                yield fn(it)
                bar.advance(task)
            return
        window: deque[Future[EpisodeResult]] = deque()
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="propagate") as pool:
            for it in items:
                window.append(pool.submit(fn, it))
                if len(window) >= 2 * workers:
                    yield window.popleft().result()
                    bar.advance(task)
            while window:
                yield window.popleft().result()
                bar.advance(task)
