"""Issue 30: minimum segment length, seeds that vote (confidence), event-aware boundaries, learned baseline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.compile.rbd import chunk_horizons, plan_replicas
from tasks.params import GripperParams, PropagateParams
from tasks.propagate.learned import FrameClassifier, switch_rate, viterbi_smooth
from tasks.propagate.refine import absorb_short_runs, event_kind, refine_boundary, speed_minima
from tasks.propagate.stage import Seed, propagate_episode
from tasks.propagate.vote import local_cost, vote
from tasks.segments import CASUAL, PRECISION, Segment, check_cover, codes_to_segments, segments_to_codes
from tests.factories import params_with, run
from tests.tasks.test_propagate import HAND_LABELS, _trajectory, _warp


def _runs(codes: np.ndarray) -> list[Segment]:
    return codes_to_segments(np.asarray(codes, dtype=np.int8))


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.integers(1, 30), st.booleans()), min_size=1, max_size=25),
    st.integers(0, 2**31 - 1),
    st.integers(1, 20),
)
def test_absorb_covers_without_overlap_and_respects_the_minimum(
    spans: list[tuple[int, bool]], seed: int, min_len: int
) -> None:
    rng = np.random.default_rng(seed)
    codes = np.concatenate([np.full(n, int(p), np.int8) for n, p in spans])
    # some precision frames are gripper-forced
    forced = (codes == PRECISION) & (rng.random(codes.size) < 0.3)
    out = absorb_short_runs(codes, forced, min_len)
    segs = _runs(out)
    check_cover(segs, codes.size)  # coverage, no overlap
    if codes.size > min_len:
        assert min(s.length for s in segs) >= min_len
    else:
        assert (out == codes).all()
    assert (out[forced] == PRECISION).all()  # forced precision wins
    assert (absorb_short_runs(codes, forced, 1) == codes).all()


def test_casual_slivers_between_forced_precision_become_precision() -> None:
    # The SO-101 pattern: 2-, 3- and 1-frame casual slivers between forced precision spans.
    codes = np.zeros(400, np.int8)
    forced = np.zeros(400, bool)
    for a, b in ((130, 152), (154, 240), (243, 326), (327, 360)):
        codes[a:b], forced[a:b] = PRECISION, True
    out = absorb_short_runs(codes, forced, 9)
    assert [(s.start, s.end, s.label) for s in _runs(out)] == [
        (0, 130, "casual"),
        (130, 360, "precision"),
        (360, 400, "casual"),
    ]


def test_short_forced_precision_grows_into_casual_instead_of_vanishing() -> None:
    codes = np.zeros(100, np.int8)
    forced = np.zeros(100, bool)
    codes[50:53], forced[50:53] = PRECISION, True
    out = absorb_short_runs(codes, forced, 9)
    segs = _runs(out)
    assert [s.label for s in segs] == ["casual", "precision", "casual"]
    assert segs[1].length == 9 and segs[1].start <= 50 and segs[1].end >= 53


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.integers(1, 40), st.booleans()), min_size=2, max_size=12),
    st.sampled_from([2, 4, 6]),
)
def test_rbd_and_chunk_horizons_are_well_defined_after_the_minimum(
    spans: list[tuple[int, bool]], n: int
) -> None:
    """With ``min_len >= factor`` every RBD replica keeps a frame of every segment, the replicas cover
    every frame, and Eq. 4's K' is defined wherever the robot moves."""
    codes = np.concatenate([np.full(k, int(p), np.int8) for k, p in spans])
    out = absorb_short_runs(codes, np.zeros(codes.size, bool), n)
    factors = {CASUAL: n, PRECISION: 2}
    reps = plan_replicas(out, factors)
    assert np.array_equal(np.unique(np.concatenate([r.frames for r in reps])), np.arange(out.size))
    for r in reps:
        for s in _runs(out):
            assert ((r.frames >= s.start) & (r.frames < s.end)).any(), (s, r.m)
    x = np.cumsum(np.ones((out.size, 2)), axis=0)  # always moving
    for r in reps:
        k = chunk_horizons(x, r.frames, 10)[r.frames < out.size - 1]  # the last frame does not move
        assert (k >= 1).all() and (k <= 10).all()


def test_vote_follows_the_locally_better_seed() -> None:
    a = np.array([0] * 50 + [1] * 50, np.int8)
    b = np.array([0] * 60 + [1] * 40, np.int8)
    cost_a = np.r_[np.full(55, 1.0), np.full(45, 10.0)]  # a aligns well early, badly late
    cost_b = np.r_[np.full(55, 10.0), np.full(45, 1.0)]
    codes, conf, p = vote([a, b], [cost_a, cost_b], dim=4)
    assert (codes[:50] == 0).all() and (codes[60:] == 1).all()
    assert (codes[50:55] == 1).all()  # a decides where it aligns better
    assert ((conf >= 0) & (conf <= 1)).all() and ((p >= 0) & (p <= 1)).all()
    # agreement: seeds that agree are more confident than seeds that disagree at equal cost
    same, conf_same, _ = vote([a, a], [cost_a, cost_a], dim=4)
    assert (same == a).all() and conf_same[52] > conf[52]


def test_vote_temperature_goes_from_the_locally_best_seed_to_an_equal_vote() -> None:
    a = np.array([0] * 50 + [1] * 50, np.int8)
    b = np.array([0] * 60 + [1] * 40, np.int8)
    c = np.array([0] * 60 + [1] * 40, np.int8)
    cost_a, cost_bc = np.full(100, 4.0), np.full(100, 8.0)  # a is better everywhere, by 1 per dimension
    # cold: the best seed alone decides, even against two others
    cold, _, p_cold = vote([a, b, c], [cost_a, cost_bc, cost_bc], dim=4, temperature=0.01)
    assert (cold == a).all() and p_cold[55] > 0.99
    # hot: every seed has the same say, so b and c outvote a on frames 50-59
    hot, _, p_hot = vote([a, b, c], [cost_a, cost_bc, cost_bc], dim=4, temperature=1000.0)
    assert (hot == b).all() and abs(p_hot[55] - 1 / 3) < 1e-3
    # in between: the weight ratio is exp(-(8 - 4) / (T * 4)), i.e. e^-1 at T = 1
    _, _, p_mid = vote([a, b, c], [cost_a, cost_bc, cost_bc], dim=4, temperature=1.0)
    assert p_mid[55] == pytest.approx(1 / (1 + 2 * np.exp(-1.0)))
    default = vote([a, b, c], [cost_a, cost_bc, cost_bc], dim=4)
    assert not np.array_equal(default[2], p_mid)  # None keeps the median-scaled weights
    with pytest.raises(ValueError, match="temperature must be > 0"):
        vote([a], [cost_a], dim=4, temperature=0.0)


def test_local_cost_is_low_where_the_alignment_is_good() -> None:
    x = _trajectory(120, 3)
    y = x.copy()
    y[80:] += 5.0  # the tail no longer matches
    path = np.stack([np.arange(120), np.arange(120)], axis=1)
    c = local_cost(x, y, path, 5)
    assert c[:70].max() < 1e-9 and c[90:].min() > 10


def test_refine_moves_the_boundary_to_the_matching_event_keeping_the_offset() -> None:
    seed_events = {"gripper": np.array([100]), "speed": np.array([40])}
    target_events = {"gripper": np.array([131]), "speed": np.array([60, 140])}
    # seed boundary 3 frames before its gripper onset; mapped to 125; target onset at 131
    assert refine_boundary(97, 125, seed_events, target_events, window=10, tk=300) == 128
    # no target event near the predicted place: stays
    assert refine_boundary(97, 60, seed_events, target_events, window=10, tk=300) == 60
    # no seed event near the seed boundary: stays
    assert refine_boundary(200, 210, seed_events, target_events, window=10, tk=300) == 210


def test_each_event_kind_has_its_own_window() -> None:
    seed_events = {"gripper": np.array([100]), "speed": np.array([40])}
    target_events = {"gripper": np.array([131]), "speed": np.array([60, 140])}
    # the seed's onset is 3 frames from its boundary: inside a 10-frame window, outside a 2-frame one
    assert refine_boundary(97, 125, seed_events, target_events, 10, 300, {"gripper": 2}) == 125
    assert refine_boundary(97, 125, seed_events, target_events, 2, 300) == 125
    assert refine_boundary(97, 125, seed_events, target_events, 2, 300, {"gripper": 10}) == 128
    # a kind the windows do not name keeps the common window
    assert refine_boundary(97, 125, seed_events, target_events, 10, 300, {"speed": 1}) == 128
    # a narrow window for one kind lets another kind's event decide
    seed2 = {"gripper": np.array([105]), "speed": np.array([98])}
    tgt2 = {"gripper": np.array([140]), "speed": np.array([121])}
    assert refine_boundary(97, 125, seed2, tgt2, 10, 300) == 120  # speed 1 frame away wins
    assert refine_boundary(97, 125, seed2, tgt2, 10, 300, {"speed": 0}) == 132  # gripper, offset -8
    relation = {"relation left|cube <0.14": np.array([95])}
    tgt3 = {"relation left|cube <0.14": np.array([119])}
    assert event_kind("relation left|cube <0.14") == "relation"
    assert refine_boundary(97, 125, relation, tgt3, 10, 300, {"relation": 3}) == 125
    assert refine_boundary(97, 125, relation, tgt3, 3, 300, {"relation": 10}) == 121


@pytest.mark.parametrize(
    ("values", "message"),
    [
        ({"event_windows_s": {"gripper": -0.1}}, "event_windows_s must be in"),
        ({"event_windows_s": {"wrist": 0.3}}, "gripper"),
        ({"vote_temperature": 0.0}, "greater than 0"),
    ],
)
def test_bad_vote_temperature_or_event_window_is_a_clear_error(values: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        PropagateParams(**values)


def test_speed_minima_find_the_rests() -> None:
    t = np.arange(300)
    q = np.cumsum(np.abs(np.sin(np.pi * t / 100))[:, None] * np.ones((1, 3)), axis=0)  # rests at 0, 100, 200
    mins = speed_minima(q, fps=30)
    assert any(abs(m - 100) <= 2 for m in mins) and any(abs(m - 200) <= 2 for m in mins)


def test_classifier_and_hmm_recover_a_segmentation() -> None:
    rng = np.random.default_rng(0)
    codes = np.array([0] * 60 + [1] * 40 + [0] * 60, np.int8)
    x = rng.normal(size=(160, 4)) + 2.0 * codes[:, None]
    clf = FrameClassifier.fit([(x, codes)], "logreg")
    y = rng.normal(size=(160, 4)) + 2.0 * codes[:, None]
    p = clf.predict_proba(y)
    smooth = viterbi_smooth(p, switch_rate([codes]))
    assert (smooth == codes).mean() > 0.95
    assert len(codes_to_segments(smooth)) <= len(codes_to_segments((p >= 0.5).astype(np.int8)))
    assert FrameClassifier.fit([(x, np.zeros(160, np.int8))]).predict_proba(y).max() == 0.0


def _seed_and_target() -> tuple[Seed, np.ndarray, list[Segment]]:
    x0 = _trajectory(300, 6)
    segs = [Segment(0, 80, "casual"), Segment(80, 150, "precision"), Segment(150, 300, "casual")]
    xk, _ = _warp(x0, [(80, 1 / 1.3), (220, 1.2)])
    return Seed(0, x0, segs), xk, segs


@pytest.mark.parametrize(
    "options",
    [
        {"min_segment_s": 0.5},
        {"combine": "vote"},
        {"method": "learned", "learned_model": "logreg"},
        {"method": "dtw+learned", "learned_model": "logreg"},
        {"boundary_events": ("speed",)},
        {"combine": "vote", "vote_temperature": 0.1},
        {"boundary_events": ("speed",), "event_windows_s": {"speed": 0.5}},
    ],
)
def test_every_option_labels_a_warped_target_and_keeps_the_seed(options: dict) -> None:
    seed, xk, segs = _seed_and_target()
    pp = PropagateParams(rho=0.2, **options)
    clf = FrameClassifier.fit([(seed.features, seed.codes)], "logreg") if "method" in options else None
    g = np.zeros((xk.shape[0], 1))
    other = Seed(1, seed.features[::-1].copy(), segs)
    r = propagate_episode([seed, other], xk, 7, g, pp, GripperParams(), 30.0, xk, clf)
    check_cover(codes_to_segments(r.codes), xk.shape[0])
    assert r.confidence is not None and ((r.confidence >= 0) & (r.confidence <= 1)).all()
    assert [s.label for s in codes_to_segments(r.codes)] == ["casual", "precision", "casual"]
    mine = propagate_episode([seed, other], seed.features, 0, np.zeros((300, 1)), pp, GripperParams(), 30.0)
    assert codes_to_segments(mine.codes) == segs
    assert mine.confidence is not None and bool(np.all(mine.confidence == 1))


def test_learned_method_without_a_classifier_is_a_clear_error() -> None:
    seed, xk, _ = _seed_and_target()
    with pytest.raises(ValueError, match="needs a classifier"):
        propagate_episode(
            [seed], xk, 7, np.zeros((xk.shape[0], 1)), PropagateParams(method="learned"), GripperParams()
        )


@pytest.mark.slow  # DTW over real episodes
def test_stage_writes_confidence_keeps_the_seed_and_the_minimum(tmp_path: Path, g1_root: Path) -> None:
    from tasks.schemas import read_frame

    seed = tmp_path / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index").is_in([1, 2])).write_csv(seed)
    out = tmp_path / "labels"
    pp = PropagateParams(min_segment_s=0.5, combine="vote", boundary_events=("gripper", "speed"))
    run("propagate", out, params_with(propagate=pp), dataset=g1_root, seed_labels=seed)
    labels = read_frame(out / "frame_labels.parquet", "frame_labels")
    segs = read_frame(out / "segments.parquet", "segments")
    conf = labels["confidence"].to_numpy()
    assert ((conf >= 0) & (conf <= 1)).all()
    assert (labels.filter(pl.col("forced"))["confidence"] == 1).all()
    hand = pl.read_csv(seed)
    for ep in (1, 2):
        mine = segs.filter(pl.col("episode_index") == ep).select("start", "end", "label").rows()
        assert mine == hand.filter(pl.col("episode_index") == ep).select("start", "end", "label").rows()
        assert (labels.filter(pl.col("episode_index") == ep)["confidence"] == 1).all()
    targets = labels.filter(~pl.col("episode_index").is_in([1, 2]))
    assert float(targets["confidence"].mean()) < 1  # type: ignore[arg-type]
    for key, frame in targets.group_by("episode_index"):
        ep = int(key[0])
        codes = segments_to_codes(
            [
                Segment(a, b, lab)
                for a, b, lab in segs.filter(pl.col("episode_index") == ep)
                .select("start", "end", "label")
                .rows()
            ],
            frame.height,
        )
        assert min(s.length for s in codes_to_segments(codes)) >= 15, ep
