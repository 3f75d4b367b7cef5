from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.gripper import (
    force_precision,
    gripper_event_frames,
    gripper_event_windows,
    gripper_forcing_windows,
    gripper_range,
    gripper_signal,
    normalise_gripper,
)
from tasks.params import GripperParams
from tasks.segments import (
    PRECISION,
    UNCOVERED,
    Segment,
    SegmentError,
    check_cover,
    codes_to_segments,
    merge_adjacent,
    segments_table,
    segments_to_codes,
    table_segments,
    validate_segments,
)
from tests.tasks.sim_fixtures import write_v3_dataset

C, P = "casual", "precision"


def test_codes_round_trip_and_uncovered() -> None:
    segs = [Segment(0, 3, C), Segment(3, 5, P), Segment(7, 9, C)]
    codes = segments_to_codes(segs, 10)
    assert codes.tolist() == [0, 0, 0, 1, 1, UNCOVERED, UNCOVERED, 0, 0, UNCOVERED]
    assert codes_to_segments(codes) == segs


def test_merge_adjacent_joins_only_touching_same_label() -> None:
    segs = [Segment(0, 4, P), Segment(4, 6, P), Segment(6, 8, C), Segment(9, 12, C)]
    assert merge_adjacent(segs) == [Segment(0, 6, P), Segment(6, 8, C), Segment(9, 12, C)]


@pytest.mark.parametrize(
    ("segs", "message"),
    [
        (
            [Segment(0, 5, C), Segment(4, 10, P)],
            r"episode 3: segments \[0, 5\) and \[4, 10\) overlap on frames \[4, 5\)",
        ),
        ([Segment(0, 4, C), Segment(6, 10, P)], r"episode 3: gap, frames \[4, 6\) are not covered"),
        ([Segment(2, 10, C)], r"episode 3: gap, frames \[0, 2\) are not covered"),
        ([Segment(0, 8, C)], r"episode 3: gap, frames \[8, 10\) are not covered"),
        (
            [Segment(0, 12, C)],
            r"episode 3: segment \[0, 12\) is out of range; the episode has frames \[0, 10\)",
        ),
        (
            [Segment(0, 5, C), Segment(5, 5, P), Segment(5, 10, C)],
            r"episode 3: empty or reversed segment \[5, 5\)",
        ),
        ([], r"episode 3 has no segments"),
    ],
)
def test_check_cover_names_episode_and_frames(segs: list[Segment], message: str) -> None:
    with pytest.raises(SegmentError, match=message):
        check_cover(segs, 10, 3, "pred.parquet")


def test_validate_segments_table() -> None:
    table = segments_table(0, [Segment(0, 4, C), Segment(4, 9, P)], "rules")
    validate_segments(table, {0: 9})
    with pytest.raises(SegmentError, match=r"episode 1 has no segments; expected a cover of \[0, 5\)"):
        validate_segments(table, {0: 9, 1: 5})
    with pytest.raises(SegmentError, match=r"episode\(s\) \[0\] have segments but are not in the dataset"):
        validate_segments(table, {1: 5})
    with pytest.raises(SegmentError, match=r"x.parquet: episode 0: gap, frames \[9, 10\)"):
        validate_segments(table, {0: 10}, "x.parquet")
    assert table_segments(table) == {0: [Segment(0, 4, C), Segment(4, 9, P)]}
    assert table.column("source").to_pylist() == ["rules", "rules"]


@settings(max_examples=60, deadline=None)
@given(st.lists(st.sampled_from([0, 1, UNCOVERED]), min_size=1, max_size=60))
def test_codes_to_segments_is_the_inverse(codes: list[int]) -> None:
    arr = np.array(codes, np.int8)
    segs = codes_to_segments(arr)
    assert np.array_equal(segments_to_codes(segs, arr.size), arr)
    if UNCOVERED not in codes:
        check_cover(segs, arr.size)


# -- gripper normalisation -----------------------------------------------------------------------------
def test_normalise_gripper_keeps_unit_range_and_scales_others() -> None:
    values = np.array([[0.2, 10.0, 3.0], [0.9, 30.0, 3.0]])
    lo, hi = np.array([0.07, 10.0, 3.0]), np.array([0.97, 50.0, 3.0])
    out = normalise_gripper(values, lo, hi)
    np.testing.assert_allclose(out[:, 0], [0.2, 0.9])  # ALOHA-like: already in [0, 1]
    np.testing.assert_allclose(out[:, 1], [0.0, 0.5])  # min-max by the dataset range
    np.testing.assert_allclose(out[:, 2], [0.0, 0.0])  # constant: never an event


def test_gripper_range_from_v3_stats_and_by_scan(tmp_path: Path) -> None:
    root = write_v3_dataset(tmp_path / "ds", lengths=[20, 25], dim=4)
    reader = DatasetReader(root)
    lo, hi = gripper_range(reader, (3,))
    acts = np.concatenate([e.action[:, 3] for e in reader.iter_episodes()])
    np.testing.assert_allclose([lo[0], hi[0]], [acts.min(), acts.max()], rtol=1e-5)
    (root / "meta" / "stats.json").write_text(json.dumps({}))  # no statistics: scan the episodes
    lo2, hi2 = gripper_range(reader, (3,))
    np.testing.assert_allclose([lo2[0], hi2[0]], [acts.min(), acts.max()], rtol=1e-5)
    g = gripper_signal(reader, 1, GripperParams())
    assert g.shape == (25, 1) and g.min() >= -1e-6 and g.max() <= 1 + 1e-6


def test_gripper_dims_out_of_range(tmp_path: Path) -> None:
    reader = DatasetReader(write_v3_dataset(tmp_path / "ds", lengths=[10], dim=4))
    with pytest.raises(
        DatasetError, match=r"gripper dimension\(s\) \[7\] out of range; column 'action' has 4"
    ):
        gripper_signal(reader, 0, GripperParams(dims=(7,)))


def test_g1_hand_command_is_min_max_normalised(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    g = gripper_signal(reader, 0, GripperParams())
    assert g.shape[1] == 12
    assert g.min() >= -1e-6 and g.max() <= 1 + 1e-6 and g.max() - g.min() > 0.5


# -- gripper-event precision forcing (paper §C) ------------------------------------------------------
def test_event_frames_use_the_lookahead_difference() -> None:
    g = np.zeros(20)
    g[10:] = 0.05  # a step at frame 10: t in 6..9 see |g[t+4] - g[t]| = 0.05
    assert gripper_event_frames(g, 4, 0.03).tolist() == [6, 7, 8, 9]
    assert gripper_event_frames(g, 4, 0.06).tolist() == []
    two = np.zeros((20, 2))
    two[15:, 1] = -0.04  # any dimension; the sign does not matter
    assert gripper_event_frames(two, 4, 0.03).tolist() == [11, 12, 13, 14]
    assert gripper_event_frames(np.zeros(3), 4, 0.03).size == 0


def test_dbscan_clusters_in_time_and_pads() -> None:
    frames = np.array([10, 11, 12, 14, 40, 41, 97])
    assert gripper_event_windows(frames, 100, eps=3, min_samples=1, pad=2) == [(8, 17), (38, 44), (95, 100)]
    # eps 1: 12 and 14 are no longer neighbours
    assert gripper_event_windows(frames, 100, eps=1, min_samples=1, pad=0) == [
        (10, 13),
        (14, 15),
        (40, 42),
        (97, 98),
    ]
    # min_samples 2: the lone frames are noise and force nothing
    assert gripper_event_windows(frames, 100, eps=3, min_samples=2, pad=0) == [(10, 15), (40, 42)]
    assert gripper_event_windows(np.array([], int), 100) == []


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.integers(0, 60), max_size=40),
    st.sampled_from([0.5, 1.0, 2.0, 3.0, 3.5, 7.0]),
    st.integers(1, 5),
)
def test_the_1d_clustering_is_sklearns_dbscan_label_for_label(
    frames: list[int], eps: float, min_samples: int
) -> None:
    """_dbscan_1d replaces sklearn's DBSCAN on sorted frames (duplicates included): the same labels,
    the same noise, the same cluster for a border point between two clusters, and so the same windows."""
    from sklearn.cluster import DBSCAN

    from tasks.gripper import _dbscan_1d

    x = np.sort(np.asarray(frames, dtype=np.int64))
    want = (
        DBSCAN(eps=eps, min_samples=min_samples).fit(x.reshape(-1, 1).astype(float)).labels_
        if x.size
        else np.zeros(0, np.int64)
    )
    assert _dbscan_1d(x.astype(float), eps, min_samples).tolist() == want.tolist()
    windows = []
    for c in sorted(set(want.tolist()) - {-1}):
        members = x[want == c]
        a, b = max(0, int(members.min()) - 2), min(50, int(members.max()) + 3)
        if b > a:
            windows.append((a, b))
    assert gripper_event_windows(x, 50, eps, min_samples, 2) == sorted(windows)


def test_a_border_frame_between_two_clusters_joins_the_left_one() -> None:
    """min_samples 4, eps 2: frames 2 and 6 are the only cores (4 apart: two clusters); frame 4 is
    within 2 of both, and sklearn's DBSCAN gives it to the cluster it reaches first, the left one."""
    from sklearn.cluster import DBSCAN

    from tasks.gripper import _dbscan_1d

    x = np.array([0, 1, 2, 4, 6, 7, 8], dtype=float)
    want = [0, 0, 0, 0, 1, 1, 1]
    assert DBSCAN(eps=2.0, min_samples=4).fit(x.reshape(-1, 1)).labels_.tolist() == want
    assert _dbscan_1d(x, 2.0, 4).tolist() == want
    assert gripper_event_windows(x.astype(int), 20, 2.0, 4, 0) == [(0, 5), (6, 9)]


def test_force_precision_overrides_windows() -> None:
    codes = np.zeros(12, np.int8)
    codes[6:8] = PRECISION
    out, forced = force_precision(codes, [(2, 4), (7, 10)])
    assert out.tolist() == [0, 0, 1, 1, 0, 0, 1, 1, 1, 1, 0, 0]
    assert forced.tolist() == [False, False, True, True, False, False, False, True, True, True, False, False]
    assert codes[2] == 0  # the input is not modified


def test_forcing_windows_from_a_gripper_closing() -> None:
    g = np.ones(100)
    g[50:60] = np.linspace(1, 0, 10)
    g[60:] = 0.0
    windows = gripper_forcing_windows(g, GripperParams())
    # g[50] = 1 and g[59] = 0 (the ramp's ends), so |g[t+4] - g[t]| >= 0.03 for t = 47..58: one
    # cluster, padded by 2 on both sides -> frames 45..60
    assert windows == [(45, 61)]
