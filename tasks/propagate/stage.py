"""propagate stage: carry seed labels to every episode by banded DTW (paper §B), then force precision
around gripper events (paper §C).

    espada stage propagate --dataset DIR --seed-labels FILE|DIR [--relations DIR] --out DIR [--episodes 0-99] [--workers 2]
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

* ``rho: auto`` picks the band per target: starting at ``rho = auto_rho_min`` (0.05) it widens the band by x1.5
  (0.05, 0.075, 0.1125, ...) up to ``auto_rho_max`` while the mean squared local cost along the path,
  ``cost^2 / len(path)``, still falls by at least ``auto_rho_tol`` (relative) per step; it keeps the
  last width whose widening paid off. A band that clips the true alignment shows as a cost that keeps
  falling; one that already contains it as a plateau.
* several seed episodes: each target takes the labels of the seed it aligns with best, by the same
  length-normalised cost (``combine: best``), or every seed votes per frame weighted by its local
  alignment cost (``combine: vote``, :mod:`tasks.propagate.vote`);
* ``boundary_events``: mapped boundaries move to the target's signal event of the seed boundary's kind
  (:mod:`tasks.propagate.refine`; ``relation`` events are ``r_t`` threshold crossings, read from the
  optional ``relations`` input, :mod:`tasks.propagate.relations`); ``method: learned`` / ``dtw+learned``: a frame classifier trained on
  the seeds (:mod:`tasks.propagate.learned`);
* ``min_segment_s``: after gripper forcing, no target span is shorter than this; ``frame_labels``
  carries a per-frame ``confidence`` (1 on seeds and forced frames).

Targets are refined in this order: per-seed transfer (and event refinement), combination of seeds
(and the classifier), gripper forcing, minimum segment length.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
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
from tasks.propagate.learned import FrameClassifier, switch_rate, viterbi_smooth
from tasks.propagate.refine import absorb_short_runs, refine_boundary, signal_events
from tasks.propagate.relations import read_distances
from tasks.propagate.seeds import read_seed_labels
from tasks.propagate.transfer import MappedSegment, index_map, mapped_codes, transfer_segments
from tasks.propagate.vote import local_cost, quality, vote
from tasks.schemas import FRAME_LABELS_FILE, LABELS, SEGMENTS, SEGMENTS_FILE, TableWriter, conform
from tasks.segments import PRECISION, Segment, codes_to_segments, segments_to_codes

log = logging.getLogger(__name__)

AUTO_RHO_GROWTH = 1.5
DEFAULT_FPS = 30.0
"""Frame rate assumed for the settings in seconds when the caller gives none."""


@dataclass(frozen=True)
class Seed:
    episode: int
    features: np.ndarray
    segments: list[Segment]
    events: dict[str, np.ndarray] = field(default_factory=dict)
    """Signal events of the seed episode by kind (``boundary_events``; :func:`seed_events`)."""

    @property
    def codes(self) -> np.ndarray:
        return segments_to_codes(self.segments, self.features.shape[0])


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
    confidence: np.ndarray | None = None
    """Per-frame confidence in ``[0, 1]`` (:mod:`tasks.propagate.vote`); ``None``: 1 everywhere."""


def snap_frames(params: PropagateParams, fps: float) -> tuple[int, int]:
    """The boundary snap's window and pool in frames: ``snap_window_s`` / ``snap_pool_s`` converted with
    ``fps`` when set, else the frame settings."""
    window = params.snap_window if params.snap_window_s is None else round(params.snap_window_s * fps)
    pool = params.snap_pool if params.snap_pool_s is None else max(1, round(params.snap_pool_s * fps))
    return window, pool


def mean_sq_cost(res: DTWResult) -> float:
    """Length-normalised alignment cost: mean squared local cost along the path."""
    return float(res.cost) ** 2 / max(len(res.path), 1)


def align(seed: np.ndarray, target: np.ndarray, params: PropagateParams) -> tuple[DTWResult, float]:
    """DTW with the configured band; for ``rho: auto`` the widening rule of the module docstring."""
    if params.rho != "auto":
        return dtw_path(seed, target, rho=float(params.rho)), float(params.rho)
    rho = params.auto_rho_min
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


def seed_events(
    gripper: np.ndarray | None,
    state: np.ndarray | None,
    params: PropagateParams,
    forcing: GripperParams,
    fps: float | None,
    distances: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """Signal events of one episode for ``params.boundary_events`` (:func:`tasks.propagate.refine.signal_events`)."""
    if not params.boundary_events:
        return {}
    return signal_events(
        params.boundary_events,
        fps or DEFAULT_FPS,
        gripper,
        state,
        forcing.lookahead,
        forcing.threshold,
        forcing.eps,
        distances,
        params.relation_thresholds,
    )


def _refine_segments(
    segs: list[MappedSegment],
    seed: Seed,
    target_events: dict[str, np.ndarray],
    window: int,
    tk: int,
    windows: Mapping[str, int] | None = None,
) -> list[MappedSegment]:
    """Each internal mapped boundary moved to its matching target event, kept in order and non-empty."""
    moved: dict[int, int] = {}
    for s in segs:
        for sb, tb in ((s.seed_start, s.start), (s.seed_end, s.end)):
            if 0 < tb < tk and sb not in moved:
                moved[sb] = refine_boundary(sb, tb, seed.events, target_events, window, tk, windows)
    out: list[MappedSegment] = []
    cursor = 0
    for s in segs:
        start = max(moved.get(s.seed_start, s.start) if s.start > 0 else 0, cursor)
        end = moved.get(s.seed_end, s.end) if s.end < tk else tk
        if end <= start:
            continue
        snap_a = s.snap_start + (start - s.start)
        snap_b = s.snap_end + (end - s.end)
        out.append(MappedSegment(start, end, s.label, snap_a, snap_b, s.seed_start, s.seed_end))
        cursor = end
    return out


Aligner = Callable[[np.ndarray, np.ndarray, PropagateParams], tuple[DTWResult, float]]
"""What aligns a seed's features with a target's: :func:`align`, or a memo of it (a benchmark's cache)."""


def propagate_episode(
    seeds: Sequence[Seed],
    features: np.ndarray,
    episode: int,
    gripper: np.ndarray,
    params: PropagateParams,
    forcing: GripperParams,
    fps: float | None = None,
    state: np.ndarray | None = None,
    classifier: FrameClassifier | None = None,
    distances: Mapping[str, np.ndarray] | None = None,
    aligner: Aligner = align,
) -> EpisodeResult:
    """Labels of one target episode from the seeds (module docstring: transfer, combination, forcing,
    minimum length); a seed keeps its own labels untouched unless ``params.force_seeds``.

    ``state`` (joint positions) is needed for ``boundary_events: [speed]``, ``distances`` (``r_t`` by
    pair, :mod:`tasks.propagate.relations`) for ``[relation]``; ``classifier`` for ``method: learned`` /
    ``dtw+learned``; ``aligner`` computes the alignments (:func:`align`)."""
    tk = features.shape[0]
    rate = fps or DEFAULT_FPS
    own = next((s for s in seeds if s.episode == episode), None)
    p_prec: np.ndarray | None = None
    qual = np.ones(tk)
    snap_window, snap_pool = snap_frames(params, rate)
    if own is not None:  # a seed keeps its own labels
        segs = [MappedSegment(s.start, s.end, s.label, 0, 0, s.start, s.end) for s in own.segments]
        best_seed, cost, rho = own.episode, 0.0, None
    elif tk < 2 * snap_pool or tk < 2:
        log.warning("episode %d: %d frames, too short to align; labelled precision throughout", episode, tk)
        segs, best_seed, cost, rho = [], seeds[0].episode, float("nan"), None
        qual = np.zeros(tk)
    else:
        target_events = seed_events(gripper, state, params, forcing, fps, distances)
        window = max(1, round(params.vote_window_s * rate))
        ev_window = max(1, round(params.event_window_s * rate))
        ev_windows: dict[str, int] = {k: max(1, round(w * rate)) for k, w in params.event_windows_s.items()}
        per_seed = []
        for seed in seeds:
            res, used_rho = aligner(seed.features, features, params)
            m = index_map(res.path, seed.features.shape[0], tk)
            ss = transfer_segments(seed.segments, m, seed.features, features, snap_window, snap_pool)
            if target_events:
                ss = _refine_segments(ss, seed, target_events, ev_window, tk, ev_windows)
            c = local_cost(seed.features, features, res.path, window)
            per_seed.append((mean_sq_cost(res), seed, used_rho, ss, mapped_codes(ss, tk), c))
        score, seed, rho, segs, best_codes, best_c = min(per_seed, key=lambda r: r[0])
        best_seed, cost = seed.episode, score  # the cost the best seed was chosen by
        if params.combine == "vote" and len(per_seed) > 1:
            votes = ([r[4] for r in per_seed], [r[5] for r in per_seed])
            _, _, p_prec = vote(*votes, features.shape[1], params.vote_temperature)
            qual = quality(np.min([r[5] for r in per_seed], axis=0), features.shape[1])
        else:
            p_prec = (best_codes == PRECISION).astype(np.float64)
            qual = quality(best_c, features.shape[1])
        if params.method != "dtw":
            if classifier is None:
                raise ValueError(
                    f"propagate.method={params.method!r} needs a classifier trained on the seeds"
                )
            p_clf = classifier.predict_proba(features)
            w = 1.0 if params.method == "learned" else params.learned_weight
            p_prec = (1.0 - w) * p_prec + w * p_clf
            switch = switch_rate([s.codes for s in seeds])
            segs_codes = viterbi_smooth(p_prec, switch)
        else:
            segs_codes = np.where(p_prec >= 0.5, PRECISION, 1 - PRECISION).astype(np.int8)
    codes = mapped_codes(segs, tk) if p_prec is None else segs_codes
    if own is not None and not params.force_seeds:
        ones = np.ones(tk)
        return EpisodeResult(episode, tk, best_seed, cost, rho, segs, codes, np.zeros(tk, dtype=bool), ones)
    windows = gripper_forcing_windows(gripper, forcing, fps)
    codes, forced = force_precision(codes, windows)
    if own is None:
        codes = absorb_short_runs(codes, forced, round(params.min_segment_s * rate))
    if p_prec is None:
        p_prec = (codes == PRECISION).astype(np.float64)
    agreement = np.where(codes == PRECISION, p_prec, 1.0 - p_prec)
    confidence = np.where(forced, 1.0, agreement * qual)
    return EpisodeResult(episode, tk, best_seed, cost, rho, segs, codes, forced, confidence)


_LABEL_NAMES = pa.array(LABELS, pa.string())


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
    frames = pa.table(
        {
            "episode_index": pa.array(np.full(r.length, r.episode, np.int64)),
            "frame_index": pa.array(np.arange(r.length, dtype=np.int64)),
            "label": _LABEL_NAMES.take(pa.array(r.codes.astype(np.int64))),
            "forced": pa.array(r.forced),
            "confidence": pa.array(
                (np.ones(r.length) if r.confidence is None else r.confidence).astype(np.float32)
            ),
        }
    )
    return conform(seg, SEGMENTS, "propagate segments"), frames


def _features(ep: Episode, params: PropagateParams) -> np.ndarray:
    return episode_features(ep.action, ep.state, ep.velocity, groups=params.features)


def fit_stats(reader: DatasetReader, params: PropagateParams) -> FeatureStats:
    """Dataset-level z-score statistics of the features, streaming over every episode."""
    return FeatureStats.fit(_features(ep, params) for ep in reader.iter_episodes())


def _fit_classifier(seeds: list[Seed], params: PropagateParams) -> FrameClassifier:
    return FrameClassifier.fit([(s.features, s.codes) for s in seeds], params.learned_model)


@dataclass(frozen=True)
class Propagator:
    """Everything a target episode's labels depend on, built once per run: z-scoring statistics, the
    seeds (features, segments, events), the gripper normalisation and, for ``method: learned`` /
    ``dtw+learned``, the classifier trained on the seeds. ``episode(ep)`` labels one episode."""

    params: Params
    stats: FeatureStats
    seeds: list[Seed]
    dims: tuple[int, ...]
    g_range: tuple[np.ndarray, np.ndarray]
    hands: list[list[int]]
    fps: float
    classifier: FrameClassifier | None
    distances: Mapping[int, Mapping[str, np.ndarray]] | None = None
    """``r_t`` by episode and pair (``boundary_events: [relation]``; :mod:`tasks.propagate.relations`)."""
    aligner: Aligner = align
    """:func:`align`, or a memo of it (``tasks.evaluate.propagation.RunCache``: a benchmark's settings
    that differ only after the alignment share it)."""

    @classmethod
    def build(
        cls,
        reader: DatasetReader,
        seed_segments: dict[int, list[Segment]],
        params: Params,
        stats: FeatureStats | None = None,
        distances: Mapping[int, Mapping[str, np.ndarray]] | None = None,
        aligner: Aligner = align,
        classifiers: Callable[[list[Seed], PropagateParams], FrameClassifier] | None = None,
    ) -> Propagator:
        pp, forcing = params.propagate, params.gripper
        if "relation" in pp.boundary_events and distances is None:
            raise InputError(
                "propagate.boundary_events lists 'relation', which needs the relations stage's output "
                "(--relations DIR, r_t); none was given: run the relations stage or drop 'relation'"
            )
        stats = stats if stats is not None else fit_stats(reader, pp)
        dims = gripper_dims(reader.info, forcing.dims)
        g_range = gripper_range(reader, dims)
        hands = gripper_groups(reader.info, dims)
        fps = float(reader.info.fps)
        seeds = []
        for ep, segs in sorted(seed_segments.items()):
            e = reader.read_episode(ep)
            g = hand_signal(normalise_gripper(e.action[:, list(dims)], *g_range), hands)
            d = distances.get(ep) if distances is not None else None
            events = seed_events(g, e.state, pp, forcing, fps, d)
            seeds.append(Seed(ep, stats.apply(_features(e, pp)), segs, events))
        classifier = None
        if pp.method != "dtw":
            fit = classifiers or _fit_classifier
            classifier = fit(seeds, pp)
        return cls(params, stats, seeds, tuple(dims), g_range, hands, fps, classifier, distances, aligner)

    def episode(self, ep: Episode) -> EpisodeResult:
        pp = self.params.propagate
        x = self.stats.apply(_features(ep, pp))
        g = hand_signal(normalise_gripper(ep.action[:, list(self.dims)], *self.g_range), self.hands)
        d = self.distances.get(ep.index) if self.distances is not None else None
        return propagate_episode(
            self.seeds,
            x,
            ep.index,
            g,
            pp,
            self.params.gripper,
            self.fps,
            ep.state,
            self.classifier,
            d,
            self.aligner,
        )


def propagate_labels(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Propagate the seed labels to ``--episodes`` (default: all) of the dataset into ``out_dir``."""
    pp = params.propagate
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

    relations = inputs.get("relations")
    distances = None
    if relations is not None and "relation" in pp.boundary_events:
        distances = read_distances(relations, lengths)
    prop = Propagator.build(reader, seed_segments, params, distances=distances)
    dims = prop.dims
    work = prop.episode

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
            **({"relation_episodes": len(distances)} if distances is not None else {}),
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
