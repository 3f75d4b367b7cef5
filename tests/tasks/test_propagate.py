from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.params import GripperParams, PropagateParams
from tasks.propagate.dtw import dtw_path
from tasks.propagate.seeds import read_seed_labels
from tasks.propagate.stage import Seed, propagate_episode
from tasks.propagate.transfer import index_map, mapped_codes, transfer_segments
from tasks.segments import Segment, SegmentError, check_cover, codes_to_segments, segments_to_codes
from tests.factories import espada_stage, params_with, run


def _warp(x: np.ndarray, rates: list[tuple[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Resample x with piecewise tempo: each (n_src_frames, speed) block plays at 1/speed."""
    times: list[float] = []
    pos = 0.0
    for n, speed in rates:
        end = pos + n
        while pos < end:
            times.append(pos)
            pos += speed
    t = np.clip(np.asarray(times), 0, len(x) - 1)
    idx = np.arange(len(x))
    return np.stack([np.interp(t, idx, x[:, d]) for d in range(x.shape[1])], 1), t


def _trajectory(n: int = 300, d: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # Smooth, non-repeating signal: cumulative random walk, lightly smoothed.
    x = np.cumsum(rng.normal(size=(n, d)), 0)
    k = np.ones(9) / 9
    return np.stack([np.convolve(x[:, j], k, mode="same") for j in range(d)], 1)


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 60), st.integers(2, 60), st.integers(0, 2**31 - 1))
def test_index_map_is_monotone_and_in_range(t0: int, tk: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    res = dtw_path(rng.normal(size=(t0, 3)), rng.normal(size=(tk, 3)), rho=0.3)
    m = index_map(res.path, t0, tk)
    assert m.shape == (t0,)
    assert (np.diff(m) >= 0).all()
    assert m.min() >= 0 and m.max() <= tk - 1
    # each seed frame maps inside the span of target frames the path matches it with
    for i in range(t0):
        js = res.path[res.path[:, 0] == i, 1]
        assert js.min() <= m[i] <= max(js.max(), m[: i + 1].max())


def test_transfer_follows_a_known_time_warp() -> None:
    x0 = _trajectory()
    seed_segs = [Segment(0, 80, "casual"), Segment(80, 150, "precision"), Segment(150, 300, "casual")]
    # target: first 80 seed frames played 1.5x slower, the rest 1.25x faster
    xk, t = _warp(x0, [(80, 1 / 1.5), (220, 1.25)])
    res = dtw_path(x0, xk, rho=0.1)
    m = index_map(res.path, len(x0), len(xk))
    segs = transfer_segments(seed_segs, m, x0, xk, window=12, pool=5)
    true_b1 = int(np.searchsorted(t, 80))
    true_b2 = int(np.searchsorted(t, 150))
    assert [s.label for s in segs] == ["casual", "precision", "casual"]
    assert abs(segs[0].end - true_b1) <= 2 and abs(segs[1].end - true_b2) <= 2
    codes = mapped_codes(segs, len(xk))
    check_cover(codes_to_segments(codes), len(xk))


def test_collapsed_segment_is_dropped_and_gap_is_precision() -> None:
    x = _trajectory(60, 3)
    m = np.array([0] * 30 + list(range(1, 31)))  # seed frames 0..29 all map to target frame 0
    segs = transfer_segments(
        [Segment(0, 20, "casual"), Segment(20, 40, "casual"), Segment(40, 60, "casual")],
        m,
        x,
        x[:31],
        window=0,
    )
    assert [(s.start, s.end) for s in segs] == [(0, 11), (11, 31)]
    segs2 = [s for s in segs if s.start > 0]
    codes = mapped_codes(segs2, 31)
    assert (codes[:11] == 1).all() and (codes[11:] == 0).all()


def test_seed_keeps_its_labels_and_forcing_overrides() -> None:
    x = _trajectory(100, 4)
    segs = [Segment(0, 50, "casual"), Segment(50, 100, "casual")]
    g = np.zeros(100)
    g[70:] = 1.0  # a gripper closing at frame ~70
    # A seed keeps exactly the labels it was given (often a person's) ...
    r = propagate_episode([Seed(3, x, segs)], x, 3, g, PropagateParams(), GripperParams())
    assert r.seed == 3 and r.cost == 0.0
    assert not r.forced.any() and (r.codes == 0).all()
    # ... unless forcing the seeds is asked for explicitly; a target is always forced.
    r = propagate_episode([Seed(3, x, segs)], x, 3, g, PropagateParams(force_seeds=True), GripperParams())
    assert r.forced[64:72].all() and not r.forced[:60].any()
    assert (r.codes[r.forced] == 1).all() and (r.codes[~r.forced] == 0).all()
    t = propagate_episode([Seed(3, x, segs)], x, 4, g, PropagateParams(), GripperParams())
    assert t.forced[64:72].all() and (t.codes[t.forced] == 1).all()


def test_target_takes_the_best_aligned_seed() -> None:
    a, b = _trajectory(200, 4, seed=1), _trajectory(200, 4, seed=2)
    target, _ = _warp(b, [(200, 0.9)])
    seeds = [Seed(0, a, [Segment(0, 200, "casual")]), Seed(1, b, [Segment(0, 200, "precision")])]
    r = propagate_episode(seeds, target, 7, np.zeros(len(target)), PropagateParams(), GripperParams())
    assert r.seed == 1 and (r.codes == 1).all()


def test_auto_rho_widens_when_the_band_clips_the_alignment() -> None:
    x0 = _trajectory(400, 4)
    # a phase played 2.5x slower: the true path leaves a 5 % band
    xk, _ = _warp(x0, [(60, 1 / 2.5), (340, 1.0)])
    fixed = propagate_episode(
        [Seed(0, x0, [Segment(0, 400, "casual")])],
        xk,
        1,
        np.zeros(len(xk)),
        PropagateParams(rho=0.05),
        GripperParams(),
    )
    auto = propagate_episode(
        [Seed(0, x0, [Segment(0, 400, "casual")])],
        xk,
        1,
        np.zeros(len(xk)),
        PropagateParams(rho="auto"),
        GripperParams(),
    )
    assert auto.rho is not None and auto.rho > 0.05
    assert auto.cost < fixed.cost


# -- seed label files -----------------------------------------------------------------------------------
SEGS = [
    {"episode_index": 2, "start": 0, "end": 40, "label": "casual"},
    {"episode_index": 2, "start": 40, "end": 100, "label": "precision"},
]


@pytest.mark.parametrize("fmt", ["parquet", "csv", "json", "json-wrapped", "dir"])
def test_seed_labels_in_every_format(tmp_path: Path, fmt: str) -> None:
    df = pl.DataFrame(SEGS)
    if fmt == "parquet":
        path = tmp_path / "s.parquet"
        df.write_parquet(path)
    elif fmt == "csv":
        path = tmp_path / "s.csv"
        df.write_csv(path)
    elif fmt == "json":
        path = tmp_path / "s.json"
        path.write_text(json.dumps(SEGS))
    elif fmt == "json-wrapped":
        path = tmp_path / "s.json"
        path.write_text(json.dumps({"segments": SEGS}))
    else:
        path = tmp_path / "seed"
        path.mkdir()
        df.write_parquet(path / "segments.parquet")
    out = read_seed_labels(path, {0: 80, 2: 100})
    assert out == {2: [Segment(0, 40, "casual"), Segment(40, 100, "precision")]}


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (SEGS[:1], r"episode 2: gap, frames \[40, 100\) are not covered"),
        ([*SEGS, {"episode_index": 2, "start": 90, "end": 100, "label": "casual"}], "overlap"),
        ([{**SEGS[0], "label": "fast"}, SEGS[1]], r"'label' has value\(s\) \['fast'\]"),
        ([{**r, "episode_index": 9} for r in SEGS], "seed episode 9 is not in the dataset"),
    ],
)
def test_bad_seed_labels(tmp_path: Path, rows: list[dict[str, object]], message: str) -> None:
    path = tmp_path / "s.json"
    path.write_text(json.dumps(rows))
    with pytest.raises(SegmentError, match=message):
        read_seed_labels(path, {0: 80, 2: 100})


def test_seed_labels_missing_column(tmp_path: Path) -> None:
    path = tmp_path / "s.csv"
    pl.DataFrame(SEGS).drop("label").write_csv(path)
    with pytest.raises(SegmentError, match=r"missing column\(s\) \['label'\]"):
        read_seed_labels(path, {2: 100})


def test_codes_roundtrip() -> None:
    segs = [Segment(0, 5, "casual"), Segment(5, 9, "precision")]
    assert codes_to_segments(segments_to_codes(segs, 9)) == segs


# -- the stage, end to end --------------------------------------------------------------------------------
HAND_LABELS = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"


@pytest.mark.slow  # seconds of DTW over real episodes: end to end, not the inner loop
def test_stage_on_real_g1_from_one_hand_labelled_episode(tmp_path: Path, g1_root: Path) -> None:
    from tasks.manifest import read_manifest
    from tasks.schemas import read_frame

    seed = tmp_path / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 1).write_csv(seed)
    out = tmp_path / "labels"
    man = run("propagate", out, dataset=g1_root, seed_labels=seed)
    labels = read_frame(out / "frame_labels.parquet", "frame_labels")
    segs = read_frame(out / "segments.parquet", "segments")
    assert labels.height == 4_236
    per_ep = labels.group_by("episode_index").agg(pl.len(), pl.col("frame_index").max()).sort("episode_index")
    assert per_ep.height == 10 and (per_ep["len"] == per_ep["frame_index"] + 1).all()
    # segments and frame labels agree, and every episode is covered exactly
    from tasks.dataset.reader import DatasetReader
    from tasks.segments import validate_segments

    lengths = {i: m.length for i, m in DatasetReader(g1_root).episodes.items()}
    validate_segments(segs.to_arrow(), lengths)
    ep1 = segs.filter(pl.col("episode_index") == 1)
    assert ep1["seed_episode"].unique().to_list() == [1]
    # the seed comes back exactly as the person labelled it: no frame forced, every label equal
    hand = pl.read_csv(seed)
    lab1 = labels.filter(pl.col("episode_index") == 1)
    expected = np.concatenate([[r[3]] * (r[2] - r[1]) for r in hand.iter_rows()])
    assert not lab1["forced"].to_numpy().any()
    assert (lab1["label"].to_numpy() == expected).all()
    assert ep1.select("start", "end", "label").rows() == hand.select("start", "end", "label").rows()
    assert man.stage == "propagate" and read_manifest(out).outputs[0].rows == segs.height
    assert 0.2 < man.metrics["precision_fraction"] < 0.8
    assert {o.path for o in man.outputs} == {"segments.parquet", "frame_labels.parquet"}


@pytest.mark.slow
def test_the_recorded_cost_is_the_one_the_seed_was_chosen_by_and_the_studio_shows(
    tmp_path: Path, g1_root: Path
) -> None:
    """``dtw_cost`` in segments.parquet is the length-normalised cost (``cost^2 / len(path)``), equal to
    the studio's coverage cost episode by episode."""
    from flows.studio.coverage import seed_coverage
    from tasks.dataset.reader import DatasetReader
    from tasks.params import Params
    from tasks.schemas import read_frame

    seed = tmp_path / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 1).write_csv(seed)
    run("propagate", tmp_path / "labels", dataset=g1_root, seed_labels=seed)
    segs = read_frame(tmp_path / "labels" / "segments.parquet", "segments")
    recorded = dict(segs.group_by("episode_index").agg(pl.col("dtw_cost").first()).rows())
    studio = seed_coverage(DatasetReader(g1_root), [1], Params().propagate)
    assert recorded[1] == 0.0 and studio[1].cost == 0.0
    for ep, cov in studio.items():
        assert recorded[ep] == pytest.approx(cov.cost, rel=1e-9), ep


def test_stage_fails_cleanly_and_publishes_nothing(tmp_path: Path, g1_root: Path) -> None:
    seed = tmp_path / "seed.csv"
    pl.DataFrame(SEGS[:1]).write_csv(seed)  # does not cover episode 2
    out = tmp_path / "labels"
    with pytest.raises(SegmentError, match="episode 2: gap"):
        run("propagate", out, dataset=g1_root, seed_labels=seed)
    assert not out.exists() and not list(tmp_path.glob(".labels.*")), sorted(
        p.name for p in tmp_path.iterdir()
    )


def test_stage_rejects_unknown_seed_episode_choice(tmp_path: Path, g1_root: Path) -> None:
    seed = tmp_path / "seed.csv"
    pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 1).write_csv(seed)
    with pytest.raises(ValueError, match=r"propagate\.seed_episodes lists \[4\], which have no labels"):
        run(
            "propagate",
            tmp_path / "o",
            params_with(propagate=PropagateParams(seed_episodes=(4,))),
            dataset=g1_root,
            seed_labels=seed,
        )


def test_short_target_is_precision_throughout() -> None:
    x = _trajectory(100, 4)
    r = propagate_episode(
        [Seed(0, x, [Segment(0, 100, "casual")])], x[:6], 5, np.zeros(6), PropagateParams(), GripperParams()
    )
    assert (r.codes == 1).all() and np.isnan(r.cost)


def test_cli_propagate_on_a_subset(tmp_path: Path, g1_root: Path) -> None:

    seed = tmp_path / "seed.json"
    seed.write_text(
        json.dumps({"segments": pl.read_csv(HAND_LABELS).filter(pl.col("episode_index") == 2).to_dicts()})
    )
    res = espada_stage(
        "propagate", dataset=str(g1_root), seed_labels=str(seed), out=str(tmp_path / "o"), episodes="0,3,7"
    )
    assert res.exit_code == 0, res.output
    import polars as pl2

    assert sorted(
        pl2.read_parquet(tmp_path / "o" / "segments.parquet")["episode_index"].unique().to_list()
    ) == [0, 3, 7]
    bad = espada_stage(
        "propagate", dataset=str(g1_root), seed_labels=str(tmp_path / "nope.csv"), out=str(tmp_path / "p")
    )
    assert bad.exit_code == 2 and "nope.csv" in bad.output
