from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tasks.dataset.reader import DatasetError
from tasks.manifest import read_manifest
from tasks.params import GripperParams, RelationsParams, RulesParams, SeedLabelsParams
from tasks.schemas import read_frame, read_table, write_table
from tasks.seed_labels import EpisodeEvidence, segment_episode
from tasks.seed_labels.rules import (
    NEUTRAL,
    UNKNOWN,
    absorb_short_runs,
    apply_hysteresis,
    enforce_parsimony,
    fill_gaps,
    merge_short_gaps,
    relation_evidence,
    segment_codes,
)
from tasks.segments import Segment, check_cover, codes_to_segments, table_segments
from tests.factories import relations_stage, seed_stage
from tests.tasks.sim_fixtures import scripted_world, write_oracle, write_v3_dataset

C, P, N, U = 0, 1, NEUTRAL, UNKNOWN


def seq(*parts: tuple[int, int]) -> np.ndarray:
    """``seq((C, 5), (P, 2))`` -> five casual frames then two precision frames."""
    return np.concatenate([np.full(n, code, np.int8) for code, n in parts])


# -- each stability rule -----------------------------------------------------------------------------------
def test_hysteresis_needs_k_consecutive_frames_to_switch() -> None:
    assert np.array_equal(apply_hysteresis(seq((C, 10), (P, 2), (C, 10)), 3), seq((C, 22)))
    assert np.array_equal(apply_hysteresis(seq((C, 10), (P, 3), (C, 10)), 3), seq((C, 10), (P, 3), (C, 10)))
    # a neutral frame interrupts the run: 2 + 2 precision frames are not 3 consecutive ones
    got = apply_hysteresis(seq((C, 5), (P, 2), (N, 1), (P, 2), (C, 5)), 3)
    assert np.array_equal(got, seq((C, 7), (N, 1), (C, 7)))
    # the initial label is the first run long enough
    assert np.array_equal(apply_hysteresis(seq((P, 2), (C, 6)), 3), seq((C, 8)))


def test_same_label_segments_merge_across_short_gaps_only() -> None:
    assert np.array_equal(merge_short_gaps(seq((C, 6), (N, 4), (C, 6)), 5), seq((C, 16)))
    assert np.array_equal(merge_short_gaps(seq((C, 6), (U, 5), (C, 6)), 5), seq((C, 6), (U, 5), (C, 6)))
    assert np.array_equal(merge_short_gaps(seq((C, 6), (N, 2), (P, 6)), 5), seq((C, 6), (N, 2), (P, 6)))
    assert np.array_equal(merge_short_gaps(seq((P, 3), (N, 2), (U, 2), (P, 3)), 5), seq((P, 10)))


def test_gap_filling_continues_plateaus_and_follows_the_trend() -> None:
    # a neutral (static) gap continues the preceding intent
    assert np.array_equal(fill_gaps(seq((P, 5), (N, 10), (C, 5))), seq((P, 15), (C, 5)))
    # unknown frames vote by the interpolated trend: here the last 4 gap frames look casual
    codes = seq((P, 5), (U, 10), (C, 5))
    votes = seq((P, 5), (P, 6), (C, 4), (C, 5))
    assert np.array_equal(fill_gaps(codes, votes), seq((P, 11), (C, 9)))
    # gaps at the ends extend their only neighbour (neutral and unknown frames are one gap);
    # nothing labelled at all is precision
    assert np.array_equal(fill_gaps(seq((N, 3), (C, 4), (U, 2))), seq((C, 9)))
    assert np.array_equal(fill_gaps(seq((N, 1), (U, 1), (C, 1))), seq((C, 3)))
    assert np.array_equal(fill_gaps(seq((U, 4))), seq((P, 4)))


def test_micro_oscillations_and_minimum_length() -> None:
    codes = seq((C, 20), (P, 5), (C, 20), (P, 7), (C, 20))
    assert np.array_equal(absorb_short_runs(codes, 6), seq((C, 45), (P, 7), (C, 20)))  # l_micro = 6
    assert np.array_equal(absorb_short_runs(codes, 8), seq((C, 72)))  # l_min = 8
    # an edge run joins its only neighbour; a lone run is kept whatever its length
    assert np.array_equal(absorb_short_runs(seq((P, 3), (C, 20)), 8), seq((C, 23)))
    assert np.array_equal(absorb_short_runs(seq((P, 3)), 8), seq((P, 3)))


def test_parsimony_merges_weak_segments_but_keeps_strong_evidence() -> None:
    codes = seq((C, 30), (P, 30), (C, 10), (P, 30), (C, 30), (P, 10), (C, 30))  # 7 segments
    evidence = codes.copy()
    evidence[60:70] = N  # the short casual segment has no evidence of its own
    out = enforce_parsimony(codes, evidence, max_segments=4, strong=15)
    # weakest first: [60, 70) (0 frames of support), then [130, 140) (10 frames); then 3 <= 4 segments
    assert codes_to_segments(out) == [
        Segment(0, 30, "casual"),
        Segment(30, 100, "precision"),
        Segment(100, 170, "casual"),
    ]
    # strong evidence wins over parsimony: six well-supported segments stay six
    strong = seq((C, 30), (P, 30), (C, 30), (P, 30), (C, 30), (P, 30))
    assert np.array_equal(enforce_parsimony(strong, strong, max_segments=4, strong=15), strong)
    # with every segment weak, merging the weakest (earliest on ties) joins it with both neighbours
    assert codes_to_segments(enforce_parsimony(strong, strong, max_segments=4, strong=31)) == [
        Segment(0, 120, "precision"),
        Segment(120, 150, "casual"),
        Segment(150, 180, "precision"),
    ]


def test_relation_evidence_reads_intent_from_r_t() -> None:
    rules = RulesParams()
    T, fps = 200, 50.0
    t = np.arange(T)
    g = np.zeros((T, 3))
    obj = np.zeros((T, 3))
    g[:60, 0] = 0.6 - 0.5 * t[:60] / 60  # fast, far approach: 0.5 m/s -> casual
    g[60:100, 0] = 0.1 - 0.09 * (t[60:100] - 60) / 40  # fine approach within the zone: 0.11 m/s -> precision
    g[100:140, 0] = 0.01  # static grasp -> neutral
    g[140:200, 0] = 0.01 + 0.3 * (t[140:200] - 140) / 60  # retreat at 0.25 m/s -> casual
    d = np.linalg.norm(g - obj, axis=1)[:, None]
    ev = EpisodeEvidence(T, fps, (("g", "o"),), d, ("g", "o"), np.stack([g, obj], axis=1))
    codes = relation_evidence(ev, rules)
    assert (codes[5:50] == C).all()
    assert (codes[65:95] == P).all()
    assert (codes[105:135] == N).all()
    assert (codes[150:195] == C).all()
    d_missing = d.copy()
    d_missing[20:30] = np.nan
    ev2 = EpisodeEvidence(T, fps, (("g", "o"),), d_missing, ("g", "o"), np.stack([g, obj], axis=1))
    assert (relation_evidence(ev2, rules)[20:30] == U).all()
    seg = segment_episode(ev, rules)
    assert [s.label for s in seg.segments] == ["casual", "precision", "casual"]
    assert abs(seg.segments[1].start - 60) <= 4 and abs(seg.segments[1].end - 140) <= 4


# -- property: every output covers [0, T) exactly ---------------------------------------------------------
@settings(max_examples=80, deadline=None)
@given(
    st.lists(st.sampled_from([C, P, N, U]), min_size=1, max_size=150),
    st.integers(1, 6),
    st.integers(0, 8),
    st.integers(0, 10),
    st.integers(1, 12),
    st.integers(1, 6),
    st.integers(0, 40),
)
def test_segment_codes_always_cover_the_episode(
    codes: list[int], k: int, g_min: int, l_micro: int, l_min: int, max_segments: int, strong: int
) -> None:
    rules = RulesParams(
        hysteresis=k,
        g_min=g_min,
        l_micro=l_micro,
        l_min=l_min,
        max_segments=max_segments,
        strong_evidence=strong,
    )
    out, _ = segment_codes(np.array(codes, np.int8), rules)
    assert out.shape == (len(codes),) and (out >= 0).all()
    check_cover(codes_to_segments(out), len(codes))


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 120), st.integers(0, 2**32 - 1), st.floats(0.0, 0.5))
def test_segment_episode_covers_random_relations(length: int, seed: int, missing: float) -> None:
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(scale=0.01, size=(length, 3, 3)), axis=0)
    d = np.stack(
        [np.linalg.norm(pos[:, 0] - pos[:, 2], axis=1), np.linalg.norm(pos[:, 1] - pos[:, 2], axis=1)], 1
    )
    d[rng.random(d.shape) < missing] = np.nan
    d[0, 0] = 0.1  # at least one valid distance
    ev = EpisodeEvidence(length, 50.0, (("a", "o"), ("b", "o")), d, ("a", "b", "o"), pos)
    seg = segment_episode(ev, RulesParams())
    check_cover(seg.segments, length)


def test_episode_shorter_than_l_min_is_one_precision_segment() -> None:
    ev = EpisodeEvidence(5, 50.0, (("g", "o"),), np.full((5, 1), 0.3))
    seg = segment_episode(ev, RulesParams(l_min=8))
    assert seg.segments == [Segment(0, 5, "precision")] and "shorter than l_min=8" in seg.note


# -- the stage ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-episode LeRobot dataset of 150 frames with a scripted oracle (world and camera rows)."""
    root = write_v3_dataset(tmp_path_factory.mktemp("seed") / "ds", lengths=[150, 150], dim=4)
    write_oracle(root, episodes=2, length=150)
    relations_stage(root, None, root.parent / "rel", RelationsParams(source="world"))
    return root


def test_segment_seed_from_world_relations(synthetic: Path, tmp_path: Path) -> None:
    rel = synthetic.parent / "rel"
    man = seed_stage(synthetic, rel, tmp_path / "seed", SeedLabelsParams(), GripperParams())
    table = read_table(tmp_path / "seed" / "segments.parquet", "segments")
    segs = table_segments(table)
    assert list(segs) == [0]
    check_cover(segs[0], 150, 0)
    assert [s.label for s in segs[0]] == ["casual", "precision", "casual"]
    # the scripted slow descent is frames [52, 82)
    assert abs(segs[0][1].start - 52) <= 4 and abs(segs[0][1].end - 82) <= 4
    assert set(table.column("source").to_pylist()) == {"rules"}
    assert set(table.column("seed_episode").to_pylist()) == {0}
    assert "relations" in table.column("note")[0].as_py()
    assert man.backend["input"] == "relations" and not man.backend["proprioception_only"]
    assert read_manifest(tmp_path / "seed").inputs[1].name == "relations"
    # several episodes, each on its own
    seed_stage(synthetic, rel, tmp_path / "both", SeedLabelsParams(), GripperParams(), episodes=[0, 1])
    both = table_segments(read_table(tmp_path / "both" / "segments.parquet", "segments"))
    assert both[0] == segs[0] and both[1] == segs[0]  # identical scripted episodes


def test_proprioception_fallback_is_recorded(synthetic: Path, tmp_path: Path) -> None:
    man = seed_stage(synthetic, None, tmp_path / "seed", SeedLabelsParams(), GripperParams())
    table = read_table(tmp_path / "seed" / "segments.parquet", "segments")
    check_cover(table_segments(table)[0], 150, 0)
    assert "proprioception only" in table.column("note")[0].as_py()
    assert man.backend["input"] == "proprioception" and man.backend["proprioception_only"]


def test_g1_without_perception_segments_from_proprioception(g1_root: Path, tmp_path: Path) -> None:
    man = seed_stage(g1_root, None, tmp_path / "seed", SeedLabelsParams(seed_episode=1), GripperParams())
    table = read_table(tmp_path / "seed" / "segments.parquet", "segments")
    length = 0
    import json

    for line in (g1_root / "meta" / "episodes.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec["episode_index"] == 1:
            length = rec["length"]
    segs = table_segments(table)[1]
    check_cover(segs, length, 1)
    assert {s.label for s in segs} == {"casual", "precision"}  # grasping the bottle is precision
    assert man.backend["gripper_dims"] == list(range(14, 26))


# -- bad input -----------------------------------------------------------------------------------------
def test_bad_seed_inputs(synthetic: Path, tmp_path: Path) -> None:
    rel = synthetic.parent / "rel"
    with pytest.raises(DatasetError, match=r"episode 7 does not exist; the dataset has episodes 0-1"):
        seed_stage(synthetic, rel, tmp_path / "s", SeedLabelsParams(seed_episode=7), GripperParams())
    with pytest.raises(DatasetError, match=r"gripper dimension\(s\) \[9\] out of range"):
        seed_stage(synthetic, rel, tmp_path / "s", SeedLabelsParams(), GripperParams(dims=(9,)))
    # the llm backend without an endpoint is a configuration error (tests/tasks/test_llm.py has the rest)
    with pytest.raises(ValueError, match=r"seed_labels\.llm: no endpoint"):
        seed_stage(
            synthetic,
            rel,
            tmp_path / "s",
            SeedLabelsParams(backend="llm", llm_fallback="fail"),
            GripperParams(),
        )
    # relations whose distances are all null for the seed episode
    bad = tmp_path / "badrel"
    shutil.copytree(rel, bad)
    df = read_frame(bad / "relations.parquet", "relations").with_columns(
        pl.when(pl.col("episode_index") == 0).then(None).otherwise(pl.col("distance")).alias("distance")
    )
    write_table(df, bad / "relations.parquet", "relations")
    with pytest.raises(
        ValueError, match=r"relations.parquet: episode 0 has no valid gripper–object distance"
    ):
        seed_stage(synthetic, bad, tmp_path / "s2", SeedLabelsParams(), GripperParams())
    assert not (tmp_path / "s2" / "segments.parquet").exists()
    with pytest.raises(FileNotFoundError, match=r"--relations .*nothing: no such file or folder"):
        seed_stage(synthetic, tmp_path / "nothing", tmp_path / "s3", SeedLabelsParams(), GripperParams())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"relations\.parquet: expected a relations table"):
        seed_stage(synthetic, tmp_path / "empty", tmp_path / "s3", SeedLabelsParams(), GripperParams())


def test_world_fixture_is_what_the_tests_assume() -> None:
    w = scripted_world(150)
    r = np.linalg.norm(w["right_gripper"] - w["cube"], axis=1)
    assert r[0] > 0.3 and r[51] == pytest.approx(0.10, abs=0.01) and r[85] < 0.02


def test_cli_stages_tracks_relations_seed_labels(synthetic: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    params = tmp_path / "params.yaml"
    params.write_text(
        "tracks:\n  backend: oracle\n  entities:\n"
        "    - {name: right_gripper, prompt: gripper, role: gripper}\n"
        "    - {name: cube, prompt: red cube, role: object}\n"
        "relations:\n  source: camera\n"
    )
    runner = CliRunner()
    steps = [
        [
            "stage",
            "tracks",
            "--dataset",
            str(synthetic),
            "--out",
            str(tmp_path / "tracks"),
            "--params",
            str(params),
        ],
        [
            "stage",
            "relations",
            "--dataset",
            str(synthetic),
            "--tracks",
            str(tmp_path / "tracks"),
            "--out",
            str(tmp_path / "rel"),
            "--params",
            str(params),
        ],
        [
            "stage",
            "seed_labels",
            "--dataset",
            str(synthetic),
            "--relations",
            str(tmp_path / "rel"),
            "--out",
            str(tmp_path / "seed"),
            "--params",
            str(params),
            "--episodes",
            "0-1",
        ],
    ]
    for args in steps:
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
    segs = table_segments(read_table(tmp_path / "seed" / "segments.parquet", "segments"))
    assert sorted(segs) == [0, 1] and [s.label for s in segs[0]] == ["casual", "precision", "casual"]
    res = runner.invoke(
        app,
        [
            "stage",
            "seed_labels",
            "--dataset",
            str(synthetic),
            "--out",
            str(tmp_path / "x"),
            "--episodes",
            "9",
        ],
    )
    assert res.exit_code == 2 and "episode 9 does not exist" in " ".join(res.output.split())
    res = runner.invoke(
        app,
        [
            "stage",
            "relations",
            "--dataset",
            str(synthetic),
            "--out",
            str(tmp_path / "y"),
            "--params",
            str(params),
        ],
    )
    assert res.exit_code == 2 and "no tracks were given" in " ".join(res.output.split())


def test_g1_proprioception_fallback_against_hand_labels(g1_root: Path, tmp_path: Path) -> None:
    """The no-perception fallback on the real G1 episodes that have hand labels (benchmarks/data)."""
    from tasks.evaluate.segments import evaluate_segments

    labels = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"
    if not labels.is_file():
        pytest.skip(f"{labels}: hand labels not in this checkout")
    truth = pl.read_csv(labels).with_columns(pl.lit("manual").alias("source"))
    write_table(truth, tmp_path / "truth.parquet", "segments")
    seed_stage(g1_root, None, tmp_path / "seed", SeedLabelsParams(), GripperParams(), episodes=[1, 2, 4, 5])
    overall = evaluate_segments(tmp_path / "seed", tmp_path / "truth.parquet")["overall"]
    assert overall["frame_accuracy"] >= 0.70  # measured 0.79 when written
