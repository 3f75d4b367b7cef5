"""compile.contact_source: the contact refinement's tool points from the relations stage's gripper centers."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from tasks.compile.contact import (
    CONTACT,
    ContactError,
    NoCentersWarning,
    contact_codes,
    fill_gaps,
    relations_tool_points,
)
from tasks.compile.rbd import plan_replicas
from tasks.compile.stage import COMPILE_JSON, REPLICAS_FILE
from tasks.errors import MissingInputError
from tasks.params import CompileParams
from tasks.schemas import CENTERS_FILE, RELATIONS_FILE, WORLD_CAMERA, read_table, write_table
from tests.factories import frame_labels, make_v3_dataset, params_with, run

LENGTHS = [60, 75]
GRIPPERS = ("left_gripper", "right_gripper")


def _world(e: int, n: int) -> np.ndarray:
    """(T, 2, 3) tool points: each gripper moves 1-2 cm a frame along a bent path until frame 35, then stops."""
    t = np.minimum(np.arange(n), 35)[:, None]
    out = np.zeros((n, 2, 3))
    for g in range(2):
        out[:, g] = np.hstack([0.01 * (g + 1) * t, 0.004 * np.sin(t / 5.0), 0.002 * (e + 1) * t]) + g
    return out


# a camera's rigid transform (world to camera): path lengths are the same in both frames
_R = np.array([[0.0, -1.0, 0.0], [0.6, 0.0, -0.8], [0.8, 0.0, 0.6]])
_T = np.array([0.1, -0.2, 1.3])


def _write_relations(
    folder: Path,
    episodes: list[int],
    hidden: dict[str, list[tuple[int, int, int]]] | None = None,
    entities: tuple[str, ...] = (*GRIPPERS, "peg"),
) -> None:
    """centers.parquet and relations.parquet of two cameras: ``top`` sees the world through (R, t), ``side``
    is the same camera offset by 5 cm but misses the grippers on every third frame. ``hidden`` maps a camera
    to ``(episode, start, end)`` frame ranges where its gripper centers are null."""
    cen: dict[str, list] = {
        k: [] for k in ("episode_index", "frame_index", "camera", "entity", "x", "y", "z")
    }
    rel: dict[str, list] = {
        k: [] for k in ("episode_index", "frame_index", "camera", "gripper", "object", "distance", "selected")
    }
    for e in episodes:
        n = LENGTHS[e]
        w = _world(e, n)
        for cam, offset in (("top", 0.0), ("side", 0.05)):
            for f in range(n):
                for name in entities:
                    p = (_R @ w[f, GRIPPERS.index(name)] + _T + offset) if name in GRIPPERS else np.ones(3)
                    gone = name in GRIPPERS and (
                        (cam == "side" and f % 3 == 0)
                        or any(ep == e and a <= f < b for ep, a, b in (hidden or {}).get(cam, []))
                    )
                    cen["episode_index"].append(e)
                    cen["frame_index"].append(f)
                    cen["camera"].append(cam)
                    cen["entity"].append(name)
                    for k, v in zip("xyz", p, strict=True):
                        cen[k].append(None if gone else float(v))
                for g in (x for x in GRIPPERS if x in entities):
                    rel["episode_index"].append(e)
                    rel["frame_index"].append(f)
                    rel["camera"].append(cam)
                    rel["gripper"].append(g)
                    rel["object"].append("peg")
                    rel["distance"].append(0.1)
                    rel["selected"].append(cam == "top")
    folder.mkdir(parents=True, exist_ok=True)
    write_table(cen, folder / CENTERS_FILE, "centers")
    write_table(rel, folder / RELATIONS_FILE, "relations")


def _write_oracle(ds: Path) -> None:
    rows: dict[str, list] = {
        k: [] for k in ("episode_index", "frame_index", "camera", "entity", "x", "y", "z")
    }
    for e, n in enumerate(LENGTHS):
        w = _world(e, n)
        for f in range(n):
            for g, name in enumerate(GRIPPERS):
                rows["episode_index"].append(e)
                rows["frame_index"].append(f)
                rows["camera"].append(WORLD_CAMERA)
                rows["entity"].append(name)
                for k, v in zip("xyz", w[f, g], strict=True):
                    rows[k].append(float(v))
    write_table(rows, ds / "sim" / "oracle.parquet", "oracle")


# -- the rules -------------------------------------------------------------------------------------------
def test_fill_gaps_fills_short_interior_gaps_only() -> None:
    x = np.arange(20, dtype=float)[:, None] * np.array([[1.0, 2.0, 0.0]])
    x[[0, 1]] = np.nan  # leading: unknown
    x[5:8] = np.nan  # 3 frames: filled on the straight line
    x[10:17] = np.nan  # 7 frames: longer than max_gap
    x[19] = np.nan  # trailing
    out, filled = fill_gaps(x, max_gap=5)
    assert filled == 3
    np.testing.assert_allclose(out[5:8, 0], [5.0, 6.0, 7.0])
    assert np.isnan(out[[0, 1, 19]]).all() and np.isnan(out[10:17]).all()
    assert fill_gaps(x, max_gap=0)[1] == 0


def test_unknown_tool_points_never_make_contact_frames() -> None:
    codes = np.array([0] * 10 + [1] * 30, dtype=np.int8)  # precision [10, 40)
    tools = np.zeros((40, 1, 3))
    tools[:, 0, 0] = np.minimum(np.arange(40), 30) * 0.01  # moving until frame 30
    grip = np.ones((40, 1))
    full = contact_codes(codes, tools, grip, distance=0.035, window=0)
    assert np.flatnonzero(full == CONTACT).tolist() == list(range(27, 40))
    gap = tools.copy()
    gap[33:36] = np.nan  # unknown after the arm stopped: no frame before or inside it is a contact frame
    out = contact_codes(codes, gap, grip, distance=0.035, window=0)
    assert np.flatnonzero(out == CONTACT).tolist() == list(range(36, 40))
    end = tools.copy()
    end[39] = np.nan  # the run's last frame unknown: its remaining path is unknown too
    assert not (contact_codes(codes, end, grip, distance=0.035, window=0) == CONTACT).any()
    grip[25:] = 0.0  # a gripper event still marks its window where the centers are unknown
    near = contact_codes(codes, end, grip, distance=0.035, window=1)
    assert np.flatnonzero(near == CONTACT).tolist() == [24, 25, 26]


def test_relations_tool_points_pick_the_best_camera_and_fill_short_gaps(tmp_path: Path) -> None:
    rel = tmp_path / "rel"
    _write_relations(rel, [0, 1], hidden={"top": [(0, 40, 43), (1, 10, 40)]})
    pts = relations_tool_points(rel, {0: LENGTHS[0], 1: LENGTHS[1]}, max_gap=5)
    assert pts.source == "relations" and pts.facts["grippers"] == list(GRIPPERS)
    e0, e1 = pts.facts["episodes"][0], pts.facts["episodes"][1]
    # side misses every third frame (frame 0 first: it stays unknown); top misses 3 frames in episode 0
    # and 30 in episode 1, where side has more
    assert e0 == {"camera": "top", "measured": 57, "filled": 3, "unknown": 0}
    assert e1 == {"camera": "side", "measured": 50, "filled": 24, "unknown": 1}
    w = _world(0, LENGTHS[0])
    np.testing.assert_allclose(pts.tools[0][:40], (w[:40] @ _R.T) + _T, atol=1e-12)
    steps = np.linalg.norm(np.diff(pts.tools[0], axis=0), axis=2)
    np.testing.assert_allclose(steps[:39], np.linalg.norm(np.diff(w, axis=0), axis=2)[:39], atol=1e-12)


# -- through the stage -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("contact_rel")
    ds = make_v3_dataset(root / "raw", lengths=LENGTHS, dim=4, env_state=True)
    write_table(
        frame_labels(LENGTHS, precision=(20, 45)), root / "labels" / "frame_labels.parquet", "frame_labels"
    )
    _write_relations(root / "rel", [0, 1], hidden={"top": [(1, 50, 53)]})
    return ds, root / "labels", root / "rel"


CP = CompileParams(chunk_size=10, contact_factor=1, contact_distance=0.05, contact_window=0)


def _compile(out: Path, cp: CompileParams, **inputs: Path) -> dict:
    run("compile", out, params_with(compile=cp), None, **inputs)
    return json.loads((out / COMPILE_JSON).read_text())


def test_contact_from_the_relations_equals_contact_from_the_oracle(
    tiny: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    ds, labels, rel = tiny
    summary = _compile(tmp_path / "rel", CP, dataset=ds, labels=labels, relations=rel)
    contact = summary["contact"]
    assert contact["source"] == "relations" and contact["file"] == CENTERS_FILE
    assert (
        contact["cameras"] == {"top": 2} and contact["frames_filled"] == 3 and contact["frames_unknown"] == 0
    )
    man = json.loads((tmp_path / "rel" / "manifest.json").read_text())
    assert man["metrics"]["contact_source"] == "relations"
    assert "relations" in {i["name"] for i in man["inputs"]}
    _write_oracle(ds)
    try:
        oracle = _compile(tmp_path / "oracle", CP, dataset=ds, labels=labels)  # auto: the oracle is there
        forced = _compile(
            tmp_path / "forced",
            CP.model_copy(update={"contact_source": "relations"}),
            dataset=ds,
            labels=labels,
            relations=rel,
        )
    finally:
        (ds / "sim" / "oracle.parquet").unlink()
    assert oracle["contact"]["source"] == "oracle" and forced["contact"]["source"] == "relations"
    a = read_table(tmp_path / "rel" / REPLICAS_FILE, "replicas").to_pandas()
    b = read_table(tmp_path / "oracle" / REPLICAS_FILE, "replicas").to_pandas()
    assert a.equals(b), "a rigid camera transform and a 3-frame fill change no contact frame"
    assert oracle["contact"]["frames_in"] == contact["frames_in"] > 0
    for e, n in enumerate(LENGTHS):  # RBD's cover: every source frame is in some replica
        assert set(a[a.source_episode == e].source_frame) == set(range(n))


def test_missing_or_incomplete_relations_are_clear_errors(
    tiny: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    ds, labels, _rel = tiny
    with pytest.raises(MissingInputError, match=r"oracle\.parquet: not found and no relations were given"):
        _compile(tmp_path / "a", CP, dataset=ds, labels=labels)
    with pytest.raises(MissingInputError, match="contact_source is 'relations' but no relations"):
        _compile(
            tmp_path / "b", CP.model_copy(update={"contact_source": "relations"}), dataset=ds, labels=labels
        )
    with pytest.raises(MissingInputError, match=r"oracle\.parquet"):
        _compile(
            tmp_path / "c", CP.model_copy(update={"contact_source": "oracle"}), dataset=ds, labels=labels
        )
    one = tmp_path / "one"
    _write_relations(one, [0])
    with pytest.raises(
        ContactError, match=r"centers\.parquet: episode 1: no gripper rows \(column episode_index"
    ):
        _compile(tmp_path / "d", CP, dataset=ds, labels=labels, relations=one)
    lefty = tmp_path / "lefty"
    _write_relations(lefty, [0, 1], entities=("left_gripper", "peg"))
    (lefty / RELATIONS_FILE).unlink()  # no relations table: the grippers are the default pair
    with pytest.raises(
        ContactError, match=r"column entity has no rows for the gripper\(s\) \['right_gripper'\]"
    ):
        _compile(tmp_path / "e", CP, dataset=ds, labels=labels, relations=lefty)
    assert not any((tmp_path / x).exists() for x in "abcde"), "a failed compile publishes nothing"


def test_an_episode_without_centers_gets_no_contact_by_distance(tmp_path: Path) -> None:
    blind = tmp_path / "blind"
    _write_relations(blind, [0, 1], hidden={"top": [(1, 0, 75)], "side": [(1, 0, 75)]})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pts = relations_tool_points(blind, {0: 60, 1: 75})
    assert any(issubclass(w.category, NoCentersWarning) and "[1]" in str(w.message) for w in caught)
    assert np.isnan(pts.tools[1]).all() and pts.facts["episodes"][1]["unknown"] == 75
    codes = np.ones(75, dtype=np.int8)
    assert not (contact_codes(codes, pts.tools[1], np.ones((75, 1)), 0.05, 0) == CONTACT).any()
    reps = plan_replicas(
        contact_codes(codes, pts.tools[1], np.ones((75, 1)), 0.05, 0), {0: 4, 1: 2, CONTACT: 1}
    )
    assert set(np.concatenate([r.frames for r in reps]).tolist()) == set(range(75))


def test_contact_from_the_relations_shards_like_the_whole(
    tiny: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    from tests.tasks.test_compile_shards import assert_same_files, compile_sharded

    ds, labels, rel = tiny
    params = params_with(compile=CP)
    whole = tmp_path / "whole" / "06_compile"
    run("compile", whole, params, dataset=ds, labels=labels, relations=rel)
    sharded = compile_sharded(ds, labels, tmp_path / "sharded" / "06_compile", params, 2, relations=rel)
    assert_same_files(sharded, whole)
    assert json.loads((sharded / COMPILE_JSON).read_text())["contact"]["cameras"] == {"top": 2}


def test_the_g1_subset_without_relations_is_refused_in_one_line(g1_copy: Path, tmp_path: Path) -> None:
    """The G1 subset has no tracks or relations (no gripper centers: perception needs Grounding DINO, SAM2
    and a depth model, not in the test environment), and no simulator oracle: contact_factor on it names
    what is missing instead of compiling without contact frames."""
    hand = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"
    cp = CompileParams(contact_factor=1, video="none")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(MissingInputError, match=r"g1/sim/oracle\.parquet: not found and no relations"):
            _compile(tmp_path / "g1c", cp, dataset=g1_copy, labels=hand)


@pytest.mark.slow
def test_camera_relations_contact_agrees_with_the_oracle_on_a_rendered_sample(tmp_path: Path) -> None:
    """A rendered insertion episode, tracked (oracle masks + depth) and back-projected (relations.source:
    camera): its gripper centers are mask centroids, not tool points, yet the contact frames they give agree
    with the oracle's on most frames."""
    from tasks.compile.contact import oracle_tool_points
    from tasks.compile.labels import load_frame_codes
    from tasks.dataset.reader import DatasetReader
    from tasks.params import RelationsParams, SampleParams, TracksParams
    from tests.factories import relations_stage, tracks_stage

    ds = tmp_path / "sample"
    sp = SampleParams(task="insertion", episodes=1, seed=1, render="top", image_height=240, image_width=320)
    run("sample", ds, params_with(sample=sp))
    tracks_stage(ds, tmp_path / "tracks", TracksParams())
    relations_stage(ds, tmp_path / "tracks", tmp_path / "rel", RelationsParams(source="camera"))
    ep = DatasetReader(ds).read_episode(0)
    lengths = {0: len(ep)}
    cam = relations_tool_points(tmp_path / "rel", lengths)
    assert cam.facts["episodes"][0]["camera"] == "observation.images.top"
    codes = load_frame_codes(ds / "sim" / "phases.parquet", lengths)[0][0]
    grip = ep.action[:, [6, 13]]
    want = contact_codes(codes, oracle_tool_points(ds, lengths)[0], grip, 0.04, 5) == CONTACT
    got = contact_codes(codes, cam.tools[0], grip, 0.04, 5) == CONTACT
    agree = float((want == got).mean())
    overlap = (want & got).sum() / (want | got).sum()
    # measured: 87.0 % of frames agree, overlap 0.65, 96 contact frames from the camera, 148 from the
    # oracle, none outside the oracle's (mask-centroid jitter lengthens the path: fewer, never extra)
    assert want.sum() > 100 and got.sum() > 0.5 * want.sum(), (want.sum(), got.sum())
    assert agree >= 0.8 and overlap >= 0.5, (agree, overlap)
    assert (got & ~want).sum() <= 0.05 * got.sum(), "camera centers must not invent contact frames"
