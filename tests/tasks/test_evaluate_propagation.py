"""The benchmarks' protocol (tasks.evaluate.propagation): the run cache changes no figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest

from tasks.dataset.reader import DatasetReader
from tasks.evaluate.propagation import (
    SETTINGS,
    RunCache,
    params_of,
    propagate_targets,
    score_targets,
    summarise,
)
from tasks.params import PropagateParams
from tasks.propagate.features import FeatureStats
from tasks.propagate.stage import _features
from tasks.segments import Segment
from tests.tasks.test_propagate import HAND_LABELS


def _truth() -> dict[int, list[Segment]]:
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in pl.read_csv(HAND_LABELS).iter_rows():
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    return out


@pytest.mark.slow  # DTW over real episodes
def test_the_run_cache_gives_exactly_the_uncached_labels_and_shares_the_alignments(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    truth = _truth()
    seeds = {1: truth[1], 2: truth[2]}
    stats = FeatureStats.fit(_features(reader.read_episode(e), PropagateParams()) for e in (1, 2, 4, 5))
    cache = RunCache(reader)
    names = ["today (best seed)", "2 vote T0.1", "3 kind windows g0.5s/s0.15s", "4 dtw+learned logreg"]
    for k, name in enumerate(names):
        params = params_of(SETTINGS[name])
        cached = propagate_targets(reader, seeds, params, [4, 5], stats, cache=cache)
        plain = propagate_targets(reader, seeds, params, [4, 5], stats)
        for t in (4, 5):
            assert np.array_equal(cached[t].codes, plain[t].codes), (name, t)
            a, b = cached[t].confidence, plain[t].confidence
            assert a is not None and b is not None and np.array_equal(a, b), (name, t)
            assert cached[t].cost == plain[t].cost and cached[t].rho == plain[t].rho
        assert summarise(score_targets(cached, truth, 30.0)) == summarise(score_targets(plain, truth, 30.0))
        # 2 seeds x 2 targets aligned once; every later setting (same band) reuses them
        assert cache.misses["align"] == 4 and cache.hits["align"] == 4 * k
    assert cache.misses["episode"] == 4 and cache.hits["episode"] > 0
    assert cache.misses["classifier"] == 1
    # a setting that changes the band misses and computes its own
    propagate_targets(reader, seeds, params_of({"rho": 0.15}), [4], stats, cache=cache)
    assert cache.misses["align"] == 6
