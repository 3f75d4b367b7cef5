"""How well the current seeds cover every episode, and which episode to label next.

The cost of an episode is the one propagate uses to pick its seed: the length-normalised alignment
cost ``cost^2 / len(path)`` (mean squared local cost along the banded-DTW path,
:func:`tasks.propagate.stage.mean_sq_cost`), on the same z-scored Eq. 3 features, with the same band
rule (``propagate.rho``), taken at the best seed. A seed covers itself at cost 0. The next seed to
label is the episode the current seeds cover worst (highest cost), optionally among the episodes
whose videos are on disk, so the person can watch it.

When the propagated labels of the current seeds carry a per-frame ``confidence`` (the propagate
stage's ``frame_labels.parquet``, :mod:`tasks.propagate.vote`), the next seed is instead the episode
whose labels are least sure: the lowest mean confidence (:func:`suggest_by_confidence`); the cost rule
is the fallback when there is no confidence column.

    costs = seed_coverage(reader, seeds, params.propagate, progress=lambda done, total: ...)
    suggest_seed(costs, seeds, with_video={1, 2, 4, 5})
    suggest_by_confidence({ep: mean_confidence(c) for ep, c in conf.items()}, seeds, with_video)
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Collection, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tasks.dataset.reader import DatasetReader, Episode
from tasks.params import PropagateParams
from tasks.propagate.features import episode_features
from tasks.propagate.stage import align, fit_stats, mean_sq_cost
from tasks.segments import Segment


@dataclass(frozen=True)
class Coverage:
    episode: int
    seed: int
    cost: float
    """Length-normalised alignment cost to ``seed`` (0 for a seed itself)."""


def coverage_key(dataset: Path, seeds: Mapping[int, Sequence[Segment]], params: PropagateParams) -> str:
    """A key that changes with the seed episodes, the features and the band rule (not the labels)."""
    doc = {
        "dataset": str(Path(dataset).resolve()),
        "info": (Path(dataset) / "meta" / "info.json").read_text(),
        "seeds": sorted(int(s) for s in seeds),
        "params": params.model_dump(
            mode="json", include={"rho", "features", "auto_rho_tol", "auto_rho_max", "auto_rho_min"}
        ),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def seed_coverage(
    reader: DatasetReader,
    seeds: Collection[int],
    params: PropagateParams,
    progress: Callable[[int, int], None] | None = None,
    workers: int = 2,
) -> dict[int, Coverage]:
    """Best seed and its length-normalised cost for every episode of the dataset."""
    if not seeds:
        return {}
    stats = fit_stats(reader, params)

    def feats(ep: Episode) -> Any:
        return stats.apply(episode_features(ep.action, ep.state, ep.velocity, groups=params.features))

    seed_x = {s: feats(reader.read_episode(s)) for s in sorted(seeds)}
    episodes = reader.episode_indices
    out: dict[int, Coverage] = {}

    def work(ep: Episode) -> Coverage:
        if ep.index in seed_x:
            return Coverage(ep.index, ep.index, 0.0)
        x = feats(ep)
        if x.shape[0] < 2:
            return Coverage(ep.index, min(seed_x), float("inf"))
        best: Coverage | None = None
        for s, sx in seed_x.items():
            res, _ = align(sx, x, params)
            c = Coverage(ep.index, s, mean_sq_cost(res))
            if best is None or c.cost < best.cost:
                best = c
        assert best is not None
        return best

    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="coverage") as pool:
        for i, c in enumerate(pool.map(work, reader.iter_episodes(episodes)), start=1):
            out[c.episode] = c
            if progress is not None:
                progress(i, len(episodes))
    return out


def suggest_seed(
    costs: Mapping[int, Coverage], seeds: Collection[int], with_video: Collection[int] | None = None
) -> Coverage | None:
    """The episode covered worst by the seeds (highest cost), among ``with_video`` when given."""
    pool = [c for ep, c in costs.items() if ep not in seeds and (with_video is None or ep in with_video)]
    return max(pool, key=lambda c: (c.cost, -c.episode), default=None)


def mean_confidence(confidence: np.ndarray) -> float | None:
    """An episode's mean per-frame confidence (nulls left out); ``None`` when it has none."""
    c = np.asarray(confidence, dtype=np.float64)
    c = c[np.isfinite(c)]
    return float(c.mean()) if c.size else None


def suggest_by_confidence(
    means: Mapping[int, float | None], seeds: Collection[int], with_video: Collection[int] | None = None
) -> tuple[int, float] | None:
    """The episode (not a seed, among ``with_video`` when given) with the lowest mean confidence, and
    that mean; ties: the lower episode index. ``None`` when no candidate has a confidence."""
    pool = [
        (m, ep)
        for ep, m in means.items()
        if m is not None and ep not in seeds and (with_video is None or ep in with_video)
    ]
    if not pool:
        return None
    m, ep = min(pool)
    return ep, m


def save_costs(path: Path, key: str, costs: Mapping[int, Coverage]) -> None:
    from tasks.schemas import atomic_path

    doc = {"key": key, "costs": {str(c.episode): [c.seed, c.cost] for c in costs.values()}}
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(doc))


def load_costs(path: Path, key: str) -> dict[int, Coverage] | None:
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if doc.get("key") != key:
        return None
    return {int(ep): Coverage(int(ep), int(s), float(c)) for ep, (s, c) in doc["costs"].items()}
