"""Issue 30: relation-crossing boundary events (``boundary_events: [relation]``) and the relations input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest

from tasks.errors import InputError
from tasks.params import GripperParams, PropagateParams
from tasks.propagate.refine import relation_crossings, signal_events
from tasks.propagate.relations import read_distances
from tasks.propagate.stage import Seed, propagate_episode, seed_events
from tasks.schemas import write_table
from tasks.segments import Segment, codes_to_segments
from tests.factories import params_with, run
from tests.tasks.test_propagate import HAND_LABELS, _trajectory, _warp


def _approach(n: int, close_at: int, open_at: int) -> np.ndarray:
    """``r_t`` falling from 0.4 to 0.02 around ``close_at`` and rising again around ``open_at``."""
    t = np.arange(n, dtype=float)
    down = 1 / (1 + np.exp((t - close_at) / 3.0))
    up = 1 / (1 + np.exp(-(t - open_at) / 3.0))
    return 0.02 + 0.38 * np.clip(down + up, 0, 1)


def test_crossings_have_a_kind_per_pair_threshold_and_direction() -> None:
    r = _approach(300, 100, 200)
    r[150:160] = np.nan  # a gap in the detections: no crossing invented there
    ev = relation_crossings({"left|cube": r, "right|cube": np.full(300, np.nan)}, (0.14, 0.05), 50.0)
    assert sorted(ev) == [
        "relation left|cube <0.05",
        "relation left|cube <0.14",
        "relation left|cube >0.05",
        "relation left|cube >0.14",
    ], "a pair without any valid distance has no events"
    (closer,) = ev["relation left|cube <0.14"]
    (away,) = ev["relation left|cube >0.14"]
    truth_in = int(np.flatnonzero(r < 0.14)[0])
    truth_out = int(np.flatnonzero(np.arange(300) > 150)[np.flatnonzero(r[151:] >= 0.14)[0]])
    assert abs(closer - truth_in) <= 2 and abs(away - truth_out) <= 2, (closer, away, truth_in, truth_out)
    assert ev["relation left|cube <0.05"][0] > closer  # the tighter threshold is crossed later
    assert signal_events(["relation"], 50.0) == {}, "no distances: no relation events"
    with pytest.raises(ValueError, match="unknown boundary event kind"):
        signal_events(["contact"], 50.0)


def test_a_boundary_snaps_to_the_same_directions_crossing_in_the_target() -> None:
    """The seed's precision starts 4 frames after r_t comes within 0.14; in a target warped so that the
    mapping lands the boundary off, it moves to 4 frames after the target's own crossing, and not to
    the nearby crossing of the other direction."""
    n = 300
    x0 = _trajectory(n, 6)
    r0 = _approach(n, 100, 160)
    cross0 = int(relation_crossings({"g|o": r0}, (0.14,), 30.0)["relation g|o <0.14"][0])
    segs = [
        Segment(0, cross0 + 4, "casual"),
        Segment(cross0 + 4, 180, "precision"),
        Segment(180, n, "casual"),
    ]
    xk, _ = _warp(x0, [(80, 1 / 1.3), (220, 1.2)])
    tk = xk.shape[0]
    rk = _approach(tk, 112, 170)
    crossk = int(relation_crossings({"g|o": rk}, (0.14,), 30.0)["relation g|o <0.14"][0])
    pp = PropagateParams(rho=0.2, boundary_events=("relation",), event_window_s=0.5, snap_window=0)
    off = PropagateParams(rho=0.2, snap_window=0)
    seed = Seed(0, x0, segs, seed_events(None, None, pp, GripperParams(), 30.0, {"g|o": r0}))
    g = np.zeros((tk, 1))
    with_ev = propagate_episode([seed], xk, 7, g, pp, GripperParams(), 30.0, None, None, {"g|o": rk})
    without = propagate_episode([Seed(0, x0, segs)], xk, 7, g, off, GripperParams(), 30.0)
    start = next(s.start for s in codes_to_segments(with_ev.codes) if s.label == "precision")
    start_off = next(s.start for s in codes_to_segments(without.codes) if s.label == "precision")
    assert start == crossk + 4, (start, crossk, start_off)
    assert start_off != start, "the mapping alone lands elsewhere (the test would not show the snap)"


def _relations_table(rows: list[tuple[int, int, float | None]]) -> pa.Table:
    n = len(rows)
    return pa.table(
        {
            "episode_index": pa.array([r[0] for r in rows], pa.int64()),
            "frame_index": pa.array([r[1] for r in rows], pa.int64()),
            "camera": pa.array(["world"] * n),
            "gripper": pa.array(["left_hand"] * n),
            "object": pa.array(["bottle"] * n),
            "distance": pa.array([r[2] for r in rows], pa.float64()),
            "selected": pa.array([True] * n),
        }
    )


def test_read_distances_nulls_and_clear_errors(tmp_path: Path) -> None:
    path = tmp_path / "relations.parquet"
    write_table(_relations_table([(0, 0, 0.3), (0, 2, None), (1, 1, 0.1)]), path, "relations")
    d = read_distances(tmp_path, {0: 3, 1: 2, 2: 5})
    assert sorted(d) == [0, 1], "an episode without relations has no entry"
    assert np.allclose(d[0]["left_hand|bottle"], [0.3, np.nan, np.nan], equal_nan=True)
    write_table(_relations_table([(0, 5, 0.3)]), path, "relations")
    with pytest.raises(InputError, match=r"relations.parquet: episode 0 has frame_index 5 outside \[0, 3\)"):
        read_distances(path, {0: 3})
    write_table(_relations_table([(9, 0, 0.3)]), path, "relations")
    with pytest.raises(InputError, match="episode 9 is not in the dataset"):
        read_distances(path, {0: 3})


@pytest.mark.slow  # DTW over real episodes
def test_stage_reads_the_optional_relations_input(tmp_path: Path, g1_root: Path) -> None:
    """The G1 has no relations (they need perception); a synthetic r_t per episode, from the hand's
    joint speed, stands in: the stage reads it, records it, keeps the seed, and refuses
    ``boundary_events: [relation]`` without it."""
    from tasks.dataset.reader import DatasetReader

    reader = DatasetReader(g1_root)
    rows: list[tuple[int, int, float | None]] = []
    for ep in reader.episode_indices:
        q = reader.read_episode(ep).state
        r = np.linalg.norm(q[:, :7] - q[-1, :7], axis=1)
        rows += [(ep, f, float(v)) for f, v in enumerate(r / max(float(r.max()), 1e-9))]
    rel = tmp_path / "relations"
    rel.mkdir()
    write_table(_relations_table(rows), rel / "relations.parquet", "relations")
    seed = tmp_path / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 1).write_csv(seed)
    params = params_with(propagate=PropagateParams(boundary_events=("relation",), relation_thresholds=(0.3,)))
    man = run("propagate", tmp_path / "out", params, dataset=g1_root, seed_labels=seed, relations=rel)
    assert man.backend["relation_episodes"] == len(reader.episode_indices)
    assert any(i.name == "relations" for i in man.inputs)
    segs = pl.read_parquet(tmp_path / "out" / "segments.parquet").filter(pl.col("episode_index") == 1)
    hand = pl.read_csv(seed)
    assert segs.select("start", "end", "label").rows() == hand.select("start", "end", "label").rows()
    with pytest.raises(InputError, match="needs the relations stage's output"):
        run("propagate", tmp_path / "out2", params, dataset=g1_root, seed_labels=seed)
