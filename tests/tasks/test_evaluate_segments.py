from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.evaluate.segments import (
    boundary_mae,
    episode_metrics,
    evaluate_segments,
    segment_f1,
    segment_iou,
)
from tasks.schemas import write_table
from tasks.segments import Segment, SegmentError, segments_table

C, P = "casual", "precision"
TRUTH = [Segment(0, 10, C), Segment(10, 20, P), Segment(20, 30, C)]


def test_metrics_on_a_shifted_boundary() -> None:
    pred = [Segment(0, 12, C), Segment(12, 20, P), Segment(20, 30, C)]
    m = episode_metrics(pred, TRUTH, 30)
    assert m["frame_accuracy"] == pytest.approx(28 / 30)
    # casual: both sides (10/12 + 1)/2 -> F = 11/12; precision: 8/10 -> F = 0.8; macro = (11/12 + 0.8)/2
    assert m["segment_iou"] == pytest.approx((11 / 12 + 0.8) / 2)
    assert m["segment_f1"] == 1.0
    assert m["boundary_mae"] == pytest.approx(1.0)  # |10 - 12| and |20 - 20|
    assert (m["n_pred"], m["n_true"], m["count_match"]) == (3, 3, True)


def test_metrics_on_one_label_everywhere() -> None:
    m = episode_metrics([Segment(0, 30, C)], TRUTH, 30)
    assert m["frame_accuracy"] == pytest.approx(20 / 30)
    # casual: every IoU is 10/30 -> F = 1/3; precision exists only in the truth -> 0
    assert m["segment_iou"] == pytest.approx(1 / 6)
    assert m["segment_f1"] == 0.0
    assert m["boundary_mae"] == pytest.approx(10.0)  # nearest predicted boundaries are the ends 0 and 30
    assert (m["n_pred"], m["count_match"]) == (1, False)


def test_adjacent_same_label_segments_count_as_one() -> None:
    pred = [Segment(0, 10, C), Segment(10, 15, P), Segment(15, 20, P), Segment(20, 30, C)]
    m = episode_metrics(pred, TRUTH, 30)
    assert (m["frame_accuracy"], m["segment_iou"], m["segment_f1"], m["boundary_mae"]) == (1.0, 1.0, 1.0, 0.0)
    assert m["n_pred"] == 3


def test_segment_f1_matches_one_to_one_at_half_iou() -> None:
    truth = [Segment(0, 10, P)]
    # IoU exactly 0.5 counts; one match for one truth segment: P = 1/2, R = 1
    assert segment_f1([Segment(0, 5, P), Segment(5, 10, C)], truth) == pytest.approx(2 / 3)
    assert segment_f1([Segment(0, 4, P), Segment(4, 10, C)], truth) == 0.0
    # two halves of one truth segment: only one may match
    assert segment_f1([Segment(0, 5, P), Segment(5, 10, P)], truth) == pytest.approx(2 / 3)
    assert segment_iou([Segment(0, 10, P)], truth) == 1.0
    assert boundary_mae([Segment(0, 10, P)], truth, 10) is None


def _write(path: Path, by_ep: dict[int, list[Segment]], source: str) -> Path:
    import pyarrow as pa

    write_table(pa.concat_tables([segments_table(e, s, source) for e, s in by_ep.items()]), path, "segments")
    return path


def test_evaluate_tables_and_pooling(tmp_path: Path) -> None:
    truth = _write(
        tmp_path / "truth.parquet", {0: TRUTH, 1: [Segment(0, 10, C), Segment(10, 70, P)]}, "truth"
    )
    pred = _write(
        tmp_path / "pred.parquet",
        {0: [Segment(0, 30, C)], 1: [Segment(0, 10, C), Segment(10, 70, P)]},
        "rules",
    )
    r = evaluate_segments(pred, truth)
    assert r["episodes"]["1"]["frame_accuracy"] == 1.0
    assert r["overall"]["frame_accuracy"] == pytest.approx((20 + 70) / 100)  # pooled over frames
    assert r["overall"]["mean_frame_accuracy"] == pytest.approx((20 / 30 + 1) / 2)
    assert r["overall"]["count_match"] == 0.5
    assert r["overall"]["boundary_mae"] == pytest.approx((10 + 0) / 2)


def test_bad_segment_tables(tmp_path: Path) -> None:
    truth = _write(tmp_path / "truth.parquet", {0: TRUTH}, "truth")
    overlap = _write(tmp_path / "o.parquet", {0: [Segment(0, 15, C), Segment(12, 30, P)]}, "rules")
    with pytest.raises(
        SegmentError, match=r"o.parquet: episode 0: segments \[0, 15\) and \[12, 30\) overlap"
    ):
        evaluate_segments(overlap, truth)
    gap = _write(tmp_path / "g.parquet", {0: [Segment(0, 15, C), Segment(18, 30, P)]}, "rules")
    with pytest.raises(SegmentError, match=r"g.parquet: episode 0: gap, frames \[15, 18\)"):
        evaluate_segments(gap, truth)
    other = _write(tmp_path / "e.parquet", {4: [Segment(0, 30, C)]}, "rules")
    with pytest.raises(ValueError, match=r"no truth for predicted episode\(s\) \[4\]"):
        evaluate_segments(other, truth)
    with pytest.raises(FileNotFoundError, match="segments not found"):
        evaluate_segments(tmp_path / "missing", truth)


def test_cli_evaluate_and_plot(tmp_path: Path) -> None:
    truth = _write(tmp_path / "truth.parquet", {0: TRUTH}, "truth")
    (tmp_path / "seed").mkdir()
    _write(
        tmp_path / "seed" / "segments.parquet",
        {0: [Segment(0, 12, C), Segment(12, 20, P), Segment(20, 30, C)]},
        "rules",
    )
    runner = CliRunner()
    res = runner.invoke(
        app, ["evaluate", "segments", "--pred", str(tmp_path / "seed"), "--truth", str(truth), "--json"]
    )
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert report["overall"]["frame_accuracy"] == pytest.approx(28 / 30)
    res = runner.invoke(
        app, ["evaluate", "segments", "--pred", str(tmp_path / "nope"), "--truth", str(truth)]
    )
    assert res.exit_code == 2 and "segments not found" in " ".join(res.output.split())
    png = tmp_path / "seg.png"
    res = runner.invoke(
        app,
        [
            "plot",
            "segments",
            "--segments",
            str(tmp_path / "seed"),
            "--truth",
            str(truth),
            "--out",
            str(png),
            "--episodes",
            "0",
        ],
    )
    assert res.exit_code == 0, res.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(
        app, ["plot", "segments", "--segments", str(tmp_path / "seed"), "--out", str(png), "--episodes", "3"]
    )
    assert res.exit_code == 2 and "no segments for episode(s) [3]" in " ".join(res.output.split())


@pytest.mark.slow
def test_end_to_end_generated_sample_to_seed_label_metrics(tmp_path: Path) -> None:
    """Simulated transfer-cube demonstration -> world relations -> rules seed labels -> metrics vs truth."""
    from tasks.params import SampleParams
    from tests.factories import sample_stage

    data = tmp_path / "raw"
    sample_stage(data, SampleParams(task="transfer_cube", episodes=1, seed=0, jitter=0.3))
    runner = CliRunner()
    for args in (
        ["stage", "relations", "--dataset", str(data), "--out", str(tmp_path / "rel")],
        [
            "stage",
            "seed_labels",
            "--dataset",
            str(data),
            "--relations",
            str(tmp_path / "rel"),
            "--out",
            str(tmp_path / "seed"),
        ],
    ):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
    report = evaluate_segments(tmp_path / "seed", data)
    ep0 = report["episodes"]["0"]
    assert ep0["frame_accuracy"] >= 0.90
    assert ep0["count_match"] and ep0["n_true"] == 5
