"""The label studio below the page: where it reads and writes, saving seeds, coverage, frames, keyframes, HTTP.

The page itself is driven in a real Chromium in ``test_studio_browser.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from flows.studio import coverage as cov
from flows.studio.bodies import LabelsBody
from flows.studio.frames import FrameCache, encode_jpeg
from flows.studio.keyframes import delete_box, read_records, save_box
from flows.studio.labels import LabelsWriteError, parse_segments
from flows.studio.model import Studio
from flows.studio.sources import StudioPaths, default_data_dir, resolve_dataset, speedup
from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.propagate.seeds import read_seed_labels
from tasks.schemas import read_table
from tasks.segments import Segment, SegmentError
from tasks.tracks.keyframes import load_keyframes
from tasks.video import sample_frames
from tests.flows.studio_support import (
    G1_ENTITIES,
    G1_EPISODE_1_SEGMENTS,
    copy_dataset,
    g1_source,
    write_project,
    write_state_dataset,
    write_synthetic_labels,
)

EP1 = G1_EPISODE_1_SEGMENTS
EP2 = [(0, 60, "casual"), (60, 100, "precision"), (100, 343, "casual")]


def segs(rows: list[tuple[int, int, str]]) -> list[dict[str, object]]:
    return [{"start": a, "end": b, "label": c} for a, b, c in rows]


def save(mode: str, rows: list[tuple[int, int, str]] | None = None) -> LabelsBody:
    """A request body as the page sends it, checked as the route checks it."""
    return LabelsBody.model_validate({"mode": mode} | ({"segments": segs(rows)} if rows is not None else {}))


@pytest.fixture(scope="module")
def g1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the G1 dataset with the videos of episodes 1 and 2."""
    return copy_dataset(g1_source(), tmp_path_factory.mktemp("g1") / "g1_pick_bottle", {1, 2})


@pytest.fixture
def studio(g1: Path, tmp_path: Path) -> Studio:
    project = write_project(tmp_path / "project", G1_ENTITIES)
    return Studio(StudioPaths.make(g1, None, None, project), score_on_start=False)


# -- where things live -------------------------------------------------------------------------------
def test_resolve_dataset(g1: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_dataset(g1) == g1.resolve()
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"no meta/info\.json"):
        resolve_dataset(tmp_path / "empty")
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hub"))
    with pytest.raises(FileNotFoundError, match=r"someone/some_dataset: not found in .*HF_LEROBOT_HOME"):
        resolve_dataset("someone/some_dataset")
    (tmp_path / "hub" / "someone").mkdir(parents=True)
    (tmp_path / "hub" / "someone" / "some_dataset").symlink_to(g1)
    assert resolve_dataset("someone/some_dataset") == g1.resolve()


def test_default_folders(g1: Path, tmp_path: Path) -> None:
    project = write_project(tmp_path / "p")
    paths = StudioPaths.make(g1, None, None, project)
    assert paths.data == project / "data" / "g1_pick_bottle"
    assert paths.labels == paths.data / "labels"
    assert paths.keyframes == paths.labels / "keyframes.yaml"
    assert default_data_dir(project, project / "data" / "01_sample") == project / "data"
    with pytest.raises(ValueError, match="pipeline's propagate folder"):
        StudioPaths.make(g1, paths.data / "05_propagate", None, project)
    with pytest.raises(ValueError, match="must not be inside the dataset"):
        StudioPaths.make(g1, g1 / "labels", None, project)


# -- saving labels -----------------------------------------------------------------------------------
def test_parse_segments_errors() -> None:
    with pytest.raises(SegmentError, match="episode 3: gap, frames \\[10, 12\\)"):
        parse_segments(segs([(0, 10, "casual"), (12, 20, "precision")]), 3, 20)
    with pytest.raises(SegmentError, match="label 'fast'"):
        parse_segments(segs([(0, 20, "fast")]), 3, 20)
    with pytest.raises(SegmentError, match="out of range"):
        parse_segments(segs([(0, 25, "casual")]), 3, 20)
    merged = parse_segments(segs([(0, 5, "casual"), (5, 10, "casual"), (10, 20, "precision")]), 3, 20)
    assert merged == [Segment(0, 10, "casual"), Segment(10, 20, "precision")]


def test_save_seed_add_seed_reviewed_remove(studio: Studio) -> None:
    p = studio.paths
    out = studio.save_labels(1, save("seed", EP1))
    assert out["seeds"] == [1]
    table = read_table(p.seed_dir / "segments.parquet", "segments")
    assert table.column("source").unique().to_pylist() == ["manual"]
    assert [tuple(r.values()) for r in table.select(["start", "end", "label"]).to_pylist()] == EP1
    man = json.loads((p.seed_dir / "labels.json").read_text())
    assert man["kind"] == "seed_labels" and man["episodes"] == [1]
    assert man["tool"] == "espada studio" and "1" in man["saved"]
    assert not (p.seed_dir / "manifest.json").exists(), "a person's labels are an input, not a stage output"
    assert read_seed_labels(p.seed_dir, studio.lengths)[1][1] == Segment(145, 192, "precision")

    studio.save_labels(2, save("add_seed", EP2))
    assert sorted(read_seed_labels(p.seed_dir, studio.lengths)) == [1, 2]
    saved = json.loads((p.seed_dir / "labels.json").read_text())["saved"]
    assert saved["1"] == man["saved"]["1"]  # the first seed keeps its time

    studio.save_labels(4, save("reviewed", [(0, 357, "casual")]))
    assert sorted(studio.tables.reviewed) == [4] and sorted(studio.seeds) == [1, 2]
    assert json.loads((p.reviewed_dir / "labels.json").read_text())["kind"] == "reviewed_labels"

    studio.save_labels(1, save("remove_seed"))
    assert sorted(read_seed_labels(p.seed_dir, studio.lengths)) == [2]
    with pytest.raises(LabelsWriteError, match="only seed"):
        studio.save_labels(2, save("remove_seed"))
    with pytest.raises(SegmentError, match="episode 5: gap"):
        studio.save_labels(5, save("seed", [(0, 100, "casual")]))
    assert sorted(read_seed_labels(p.seed_dir, studio.lengths)) == [2]  # a refused save changes nothing


def test_a_seed_saved_in_the_project_data_folder_reaches_dvc_yaml(g1: Path, tmp_path: Path) -> None:
    """`dvc repro` reads a page-saved seed as `espada run` does: a generated dvc.yaml is brought up to date
    when the seed appears or goes; one edited by hand is left alone."""
    import yaml

    from flows.dvc import render_dvc_yaml
    from tasks.params import load_params

    project = write_project(tmp_path / "project", G1_ENTITIES)
    params = load_params(project / "params.yaml")
    (project / "dvc.yaml").write_text(render_dvc_yaml(params, project=project))
    studio = Studio(StudioPaths.make(g1, None, project / "data", project), score_on_start=False)
    assert studio.save_labels(1, save("seed", EP1))["dvc_yaml"] == "updated"
    stage = yaml.safe_load((project / "dvc.yaml").read_text())["stages"]["seed_labels"]
    assert "--manual data/labels/seed" in stage["cmd"] and "data/labels/seed" in stage["deps"]
    assert (project / "dvc.yaml").read_text() == render_dvc_yaml(params, person_seed=True, project=project)
    assert studio.save_labels(2, save("add_seed", EP2))["dvc_yaml"] == "current"
    (project / "dvc.yaml").write_text((project / "dvc.yaml").read_text() + "# mine\n")
    assert studio.save_labels(2, save("remove_seed"))["dvc_yaml"] == "left alone"
    assert (project / "dvc.yaml").read_text().endswith("# mine\n")


def test_never_replaces_a_folder_it_did_not_write(studio: Studio) -> None:
    folder = studio.paths.seed_dir
    folder.mkdir(parents=True)
    (folder / "segments.parquet").write_bytes(b"a person's file")
    with pytest.raises(LabelsWriteError, match="not written by espada studio"):
        studio.save_labels(1, save("seed", EP1))
    assert (folder / "segments.parquet").read_bytes() == b"a person's file"


def test_pipeline_seed_is_the_base_of_add_seed(studio: Studio) -> None:
    """With only the pipeline's seed stage output, 'add as a seed' writes a person's seed table with both."""
    from tasks.schemas import write_table
    from tasks.segments import segments_table

    stage = studio.paths.pipeline("seed_labels")
    stage.mkdir(parents=True)
    write_table(
        segments_table(2, [Segment(0, 343, "casual")], "rules"), stage / "segments.parquet", "segments"
    )
    before = (stage / "segments.parquet").read_bytes()
    studio.reload()
    assert studio.tables.seed_folder == stage and sorted(studio.seeds) == [2]
    studio.save_labels(1, save("add_seed", EP1))
    assert sorted(read_seed_labels(studio.paths.seed_dir, studio.lengths)) == [1, 2]
    assert (stage / "segments.parquet").read_bytes() == before  # the stage output is untouched
    assert studio.tables.seed_folder == studio.paths.seed_dir


# -- coverage ------------------------------------------------------------------------------------------
@pytest.mark.slow  # seconds of DTW over real episodes: end to end, not the inner loop
def test_coverage_and_suggestion(studio: Studio) -> None:
    from tasks.propagate.features import episode_features
    from tasks.propagate.stage import align, fit_stats, mean_sq_cost

    reader, params = studio.reader, studio.params.propagate
    costs = cov.seed_coverage(reader, [1, 2], params)
    assert set(costs) == set(reader.episode_indices)
    assert costs[1].cost == 0.0 and costs[2].cost == 0.0
    stats = fit_stats(reader, params)
    x = {
        e: stats.apply(episode_features(reader.read_episode(e).action, reader.read_episode(e).state, None))
        for e in (1, 2, 7)
    }
    direct = min(mean_sq_cost(align(x[s], x[7], params)[0]) for s in (1, 2))
    assert costs[7].cost == pytest.approx(direct, rel=1e-9)
    worst = cov.suggest_seed(costs, [1, 2])
    assert worst is not None and worst.cost == max(c.cost for e, c in costs.items() if e not in (1, 2))
    among = cov.suggest_seed(costs, [1, 2], with_video={1, 2, 4, 5})
    assert among is not None and among.episode in (4, 5)
    assert among.cost == max(costs[4].cost, costs[5].cost)


# -- frames --------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_frames_are_frame_accurate(g1: Path) -> None:
    reader = DatasetReader(g1)
    frames = FrameCache(reader)
    cam = "observation.images.cam_high"
    ref = reader.video(1, cam)
    wanted = [0, 157, 158, 200, 392]
    truth = sample_frames(ref, reader.info.fps, reader.episode(1).length, wanted)
    for i in reversed(wanted):  # out of order: a later frame first, then earlier ones from memory
        jpg = frames.frame(1, cam, i)
        assert jpg == encode_jpeg(truth[i]), f"frame {i} is not the video's frame {i}"
        img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape == (480, 640, 3)
        assert np.abs(img[..., ::-1].astype(int) - truth[i].astype(int)).mean() < 3.0
    assert len({frames.frame(1, cam, i) for i in wanted}) == len(wanted)
    with pytest.raises(ValueError, match="out of range"):
        frames.frame(1, cam, 393)
    with pytest.raises(DatasetError, match="absent on disk"):
        frames.frame(4, cam, 0)  # not copied into this dataset


def test_closing_the_frame_cache_stops_its_decoders(g1: Path) -> None:
    """Decoding threads end when the cache closes (at exit too: a thread killed inside FFmpeg aborts)."""
    frames = FrameCache(DatasetReader(g1))
    cam = "observation.images.cam_high"
    assert frames.frame(1, cam, 0)
    frames.video(2, cam)
    frames.close()
    assert not any(t.is_alive() for t in frames._threads)
    v = frames.video(1, cam)
    assert v.done and (v.error is None or "closed" in v.error)


# -- keyframes -----------------------------------------------------------------------------------------
def test_keyframes_file(tmp_path: Path) -> None:
    path = tmp_path / "kf.yaml"
    path.write_text("- {episode: 2, frame: 10, entity: bottle, points: [[3, 4]]}\n")
    names = [e["name"] for e in G1_ENTITIES]
    save_box(path, names, 1, 5, "bottle", "observation.images.cam_high", [10, 20, 110, 220.04])
    save_box(path, names, 1, 5, "bottle", "observation.images.cam_high", [12, 20, 110, 220])  # replaces
    kfs = load_keyframes(path, names)
    assert len(kfs) == 2
    assert kfs.at(1, "observation.images.cam_high")[5][0].box == (12.0, 20.0, 110.0, 220.0)
    assert kfs.at(2, "observation.images.cam_high")[10][0].points == ((3.0, 4.0),)  # a person's record kept
    with pytest.raises(ValueError, match=r"not one of tracks\.entities"):
        save_box(path, names, 1, 6, "cube", None, [0, 0, 5, 5])
    with pytest.raises(ValueError, match="x1 > x0"):
        save_box(path, names, 1, 6, "bottle", None, [5, 0, 5, 5])
    delete_box(path, names, 1, 5, "bottle", "observation.images.cam_high")
    assert [r["episode"] for r in read_records(path)] == [2]


# -- overview at scale and the HTTP layer ----------------------------------------------------------------
def test_overview_of_1000_synthetic_episodes(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    lengths = rng.integers(150, 400, size=1000).tolist()
    ds = write_state_dataset(tmp_path / "synthetic", lengths)
    project = write_project(tmp_path / "project")
    paths = StudioPaths.make(ds, None, None, project)
    write_synthetic_labels(ds, paths.labels, dict(enumerate(lengths)))
    studio = Studio(paths, score_on_start=False)
    ov = studio.overview()
    assert len(ov["episodes"]) == 1000 and ov["seeds"] == [0]
    row = ov["episodes"][17]
    codes = studio.tables.propagated.codes[17]  # type: ignore[union-attr]
    assert row["speedup"] == pytest.approx(speedup(codes, {"casual": 4, "precision": 2}), abs=1e-3)
    assert 1.9 < row["speedup"] < 4.0
    assert row["precision"] == pytest.approx(float(codes.mean()), abs=1e-4)
    assert row["forced"][:2] == [row["prop"][3], row["prop"][3] + 5]


def test_cli(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    runner = CliRunner()
    out = runner.invoke(app, ["studio", "--help"])
    assert out.exit_code == 0
    for opt in ("--dataset", "--labels", "--port", "--truth", "--data"):
        assert opt in out.output
    bad = runner.invoke(app, ["studio", "--dataset", str(tmp_path / "nothing"), "--project", str(tmp_path)])
    assert bad.exit_code == 2 and "no such dataset folder" in bad.output.replace("\n", "")
