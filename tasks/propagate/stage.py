"""propagate stage: carry seed labels to every episode by banded DTW (paper §B), then force precision
around gripper events (paper §C).

    espada stage propagate --dataset DIR --seed-labels FILE|DIR --out DIR [--episodes 0-99] [--workers 2]
    propagate_labels(inputs, params, out_dir) -> StageResult   (tasks.contract; reads propagate + gripper)

Writes ``OUT/segments.parquet`` (every episode; provenance: seed episode, DTW cost, band, snap offsets)
and ``OUT/frame_labels.parquet`` (one row per frame, ``forced`` where gripper forcing set precision), one
row group per episode, streamed: episodes are read, aligned and written one at a time, ``--workers``
threads in flight, so memory does not grow with the dataset. A seed episode keeps the labels it was
given exactly (a person's labels are the truth); ``propagate.force_seeds: true`` applies gripper
forcing to the seeds too. The manifest's metrics are computed from the written tables
(:func:`summarise`), so a run fanned out over shards and merged (:func:`merge_parts`) is byte-identical
to an unsharded one.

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
from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tasks.contract import StageInputs, StageResult
from tasks.dataset.reader import DatasetReader, Episode, gripper_dims
from tasks.errors import InputError
from tasks.execution import current
from tasks.gripper import (
    force_precision,
    gripper_forcing_windows,
    gripper_groups,
    gripper_range,
    hand_signal,
    normalise_gripper,
)
from tasks.params import GripperParams, Params, PropagateParams
from tasks.progress import progress_bar
from tasks.propagate.dtw import DTWResult, dtw_path
from tasks.propagate.features import FeatureStats, episode_features
from tasks.propagate.seeds import read_seed_labels
from tasks.propagate.transfer import MappedSegment, index_map, mapped_codes, transfer_segments
from tasks.schemas import FRAME_LABELS_FILE, LABELS, SEGMENTS, SEGMENTS_FILE, TableWriter, conform
from tasks.segments import Segment, codes_to_segments

log = logging.getLogger(__name__)

AUTO_RHO_START = 0.05
AUTO_RHO_GROWTH = 1.5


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
    """Length-normalised alignment cost to ``seed`` (:func:`mean_sq_cost`; 0 for a seed itself)."""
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
    forcing: GripperParams,
    fps: float | None = None,
) -> EpisodeResult:
    """Labels of one target episode from the best-aligned seed, then gripper-event forcing (a seed keeps
    its own labels untouched unless ``params.force_seeds``)."""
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
        best_seed, cost = seed.episode, mean_sq_cost(res)  # the cost the seed was chosen by
    codes = mapped_codes(segs, tk)
    if own is not None and not params.force_seeds:
        return EpisodeResult(episode, tk, best_seed, cost, rho, segs, codes, np.zeros(tk, dtype=bool))
    windows = gripper_forcing_windows(gripper, forcing, fps)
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
        elif r.seed == r.episode and r.rho is None:
            note = "seed"
        else:
            note = None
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
            "rho": pa.array([r.rho] * n, pa.float64()),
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


def propagate_labels(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Propagate the seed labels to ``--episodes`` (default: all) of the dataset into ``out_dir``."""
    pp, forcing = params.propagate, params.gripper
    dataset, seed_labels = inputs["dataset"], inputs["seed_labels"]
    reader = DatasetReader(dataset)
    lengths = {i: m.length for i, m in reader.episodes.items()}
    seed_segments = read_seed_labels(seed_labels, lengths)
    if pp.seed_episodes is not None:
        missing = sorted(set(pp.seed_episodes) - set(seed_segments))
        if missing:
            raise InputError(
                f"{seed_labels}: propagate.seed_episodes lists {missing}, which have no labels there "
                f"(labelled episodes: {sorted(seed_segments)})"
            )
        seed_segments = {k: v for k, v in seed_segments.items() if k in pp.seed_episodes}
    targets = list(inputs.episodes) if inputs.episodes is not None else reader.episode_indices
    for ep in targets:
        reader.episode(ep)  # existence check with a clear message

    stats = fit_stats(reader, pp)
    seeds = [
        Seed(ep, stats.apply(_features(reader.read_episode(ep), pp)), segs)
        for ep, segs in sorted(seed_segments.items())
    ]
    dims = gripper_dims(reader.info, forcing.dims)
    g_range = gripper_range(reader, dims)
    hands = gripper_groups(reader.info, dims)

    def work(ep: Episode) -> EpisodeResult:
        x = stats.apply(_features(ep, pp))
        g = hand_signal(normalise_gripper(ep.action[:, list(dims)], *g_range), hands)
        return propagate_episode(seeds, x, ep.index, g, pp, forcing, reader.info.fps)

    seg_w = TableWriter(out_dir / SEGMENTS_FILE, "segments")
    lab_w = TableWriter(out_dir / FRAME_LABELS_FILE, "frame_labels")
    with seg_w, lab_w:
        for r in _run_ordered(work, reader.iter_episodes(targets), current().workers, len(targets)):
            seg, lab = _episode_tables(r)
            seg_w.write(seg)
            lab_w.write(lab)
    return StageResult(
        outputs=[SEGMENTS_FILE, FRAME_LABELS_FILE],
        backend={
            "aligner": "banded_dtw",
            "seed_episodes": sorted(seed_segments),
            "gripper_dims": list(dims),
        },
        metrics=summarise(out_dir, pp),
    )


def summarise(folder: Path, params: PropagateParams) -> dict[str, Any]:
    """The stage's metrics, computed from its tables (so merged shards give exactly an unsharded run's)."""
    frames = pq.read_table(folder / FRAME_LABELS_FILE, columns=["label", "forced"])
    segs = pq.read_table(folder / SEGMENTS_FILE, columns=["episode_index", "seed_episode", "dtw_cost", "rho"])
    n = frames.num_rows
    precision = pc.sum(pc.equal(frames.column("label"), "precision")).as_py() or 0
    forced = pc.sum(frames.column("forced")).as_py() or 0
    # One cost and band per episode (repeated on its segments): first row of each episode.
    eps = segs.column("episode_index").to_numpy()
    first = np.flatnonzero(np.r_[True, eps[1:] != eps[:-1]]) if eps.size else np.zeros(0, int)
    per_ep = segs.take(pa.array(first))
    target = pc.not_equal(per_ep.column("episode_index"), per_ep.column("seed_episode"))
    costs = per_ep.filter(pc.and_(target, pc.is_valid(per_ep.column("dtw_cost")))).column("dtw_cost")
    rhos = per_ep.column("rho").drop_null().to_numpy()
    metrics: dict[str, Any] = {
        "episodes": int(first.size),
        "frames": int(n),
        "precision_fraction": precision / max(n, 1),
        "forced_fraction": forced / max(n, 1),
        "dtw_cost_mean": float(np.mean(costs.to_numpy())) if len(costs) else None,
    }
    if params.rho == "auto" and rhos.size:
        metrics["auto_rho"] = {"mean": float(np.mean(rhos)), "max": float(np.max(rhos))}
    return metrics


def merge_parts(parts: Sequence[Path], params: Params, out_dir: Path, backend: dict[str, Any]) -> StageResult:
    """The union of shard folders (disjoint, increasing episode ranges, in order) as one stage output:
    tables concatenated row group by row group, which is exactly what an unsharded run writes."""
    if not parts:
        raise InputError("propagate: nothing to merge (no shards)")
    for name, schema in ((SEGMENTS_FILE, "segments"), (FRAME_LABELS_FILE, "frame_labels")):
        with TableWriter(out_dir / name, schema) as w:
            for part in parts:
                pf = pq.ParquetFile(Path(part) / name)
                for rg in range(pf.num_row_groups):
                    w.write(pf.read_row_group(rg))
    return StageResult(
        outputs=[SEGMENTS_FILE, FRAME_LABELS_FILE],
        backend=backend,
        metrics=summarise(out_dir, params.propagate),
    )


def _run_ordered(fn: Any, items: Iterator[Episode], workers: int, total: int) -> Iterator[EpisodeResult]:
    """``fn`` over ``items`` on ``workers`` threads, results in input order, at most ``2 * workers`` in flight."""
    with progress_bar("propagate", total) as bar:
        if workers <= 1:
            for it in items:
                yield fn(it)
                bar.advance()
            return
        window: deque[Future[EpisodeResult]] = deque()
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="propagate") as pool:
            for it in items:
                window.append(pool.submit(fn, it))
                if len(window) >= 2 * workers:
                    yield window.popleft().result()
                    bar.advance()
            while window:
                yield window.popleft().result()
                bar.advance()
