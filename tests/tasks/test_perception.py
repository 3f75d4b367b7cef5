"""The grounded_sam2 tracks backend: masks, chunked decoding, keyframes, association logic (on synthetic
masks with known answers) and the real model code paths on tiny random models and real G1 frames."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tasks.dataset.reader import DatasetReader
from tasks.manifest import read_manifest
from tasks.params import DepthParams, EntityPrompt, GroundedSam2Params, RelationsParams, TracksParams
from tasks.schemas import read_table
from tasks.tracks.depth import smooth_depth
from tasks.tracks.keyframes import Keyframe, load_keyframes
from tasks.tracks.masks import box_iou, decode_rle, encode_rle, geometry, mask_depth, points_inside
from tasks.tracks.tracker import Detections, MultiTracker, Prompt, assign_entities
from tasks.tracks.weights import WeightsError, resolve_weights
from tasks.video import evenly_spaced, iter_frame_chunks, quiet_libav_logging, sample_frames
from tests.factories import relations_stage, tracks_stage
from tests.tasks.perception_fixtures import save_tiny_depth, save_tiny_grounding_dino, save_tiny_sam2

CAM = "observation.images.cam_high"
G1_ENTITIES = (
    EntityPrompt(name="left_gripper", prompt="left robot hand", role="gripper"),
    EntityPrompt(name="right_gripper", prompt="right robot hand", role="gripper"),
    EntityPrompt(name="bottle", prompt="yellow bottle", role="object"),
)


# -- masks ------------------------------------------------------------------------------------------------
def test_rle_roundtrip_and_geometry_known_answers() -> None:
    m = np.zeros((48, 64), bool)
    m[10:20, 30:34] = True  # 10 rows x 4 cols
    text = encode_rle(m)
    assert json.loads(text)["size"] == [48, 64]
    assert np.array_equal(decode_rle(text), m)
    g = geometry(m)
    assert g is not None and g.bbox == (30.0, 10.0, 34.0, 20.0) and g.area == 40
    assert g.centroid == pytest.approx((31.5, 14.5))
    assert geometry(np.zeros((4, 4), bool)) is None
    assert len(text) < m.size / 4  # compact


def test_box_iou_points_and_mask_depth_known_answers() -> None:
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[5, 0, 15, 10], [20, 20, 30, 30], [0, 0, 10, 10]])
    assert box_iou(a, b)[0] == pytest.approx([50 / 150, 0.0, 1.0])
    m = np.zeros((10, 10), bool)
    m[2:5, 2:5] = True
    assert points_inside(np.array([[3, 3], [8, 8], [4, 2]]), np.array([1, 1, 0]), m) == 0.5
    depth = np.full((10, 10), 9.0)
    depth[2:5, 2:5] = [[1, 2, 3], [4, 5, 6], [7, 8, 0]]  # 0 is invalid
    assert mask_depth(depth, m) == pytest.approx(4.5)
    assert np.isnan(mask_depth(depth, np.zeros((10, 10), bool)))


def test_depth_smoothing_keeps_missing_samples_missing() -> None:
    x = np.array([1.0, 10.0, 1.0, 1.0, np.nan, 1.0, 2.0])
    med = smooth_depth(x, DepthParams(smoothing="median", window=3))
    assert med[:4] == pytest.approx([5.5, 1.0, 1.0, 1.0]) and np.isnan(med[4])
    assert med[5:] == pytest.approx([1.5, 1.5])
    ema = smooth_depth(x, DepthParams(smoothing="ema", alpha=0.5))
    assert ema[:4] == pytest.approx([1.0, 5.5, 3.25, 2.125]) and np.isnan(ema[4])
    assert ema[5:] == pytest.approx([1.5625, 1.78125])  # the state carries over the missing sample
    assert np.array_equal(smooth_depth(x, DepthParams(smoothing="none")), x, equal_nan=True)


# -- chunked decoding -----------------------------------------------------------------------------------
def test_chunked_decoding_matches_one_pass_and_is_bounded(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    ref = reader.video(1, CAM)
    fps, length = reader.info.fps, reader.episode(1).length
    chunks = list(iter_frame_chunks(ref, fps, length, chunk=4, stop=10))
    assert [c.frames.shape[0] for c in chunks] == [4, 4, 2]
    assert all(c.frames.shape[1:] == (480, 640, 3) and c.frames.dtype == np.uint8 for c in chunks)
    idx = np.concatenate([c.frame_index for c in chunks])
    assert idx.tolist() == list(range(10))
    from tasks.video import decode_episode_frames

    whole = decode_episode_frames(ref, fps, length, needed=np.arange(10))
    assert np.array_equal(np.concatenate([c.frames for c in chunks]), whole[:10])
    picked = sample_frames(ref, fps, length, [7, 2])
    assert sorted(picked) == [2, 7] and np.array_equal(picked[7], whole[7])
    with pytest.raises(ValueError, match=r"frames \[2, 9999\] requested; the episode has frames 0..392"):
        sample_frames(ref, fps, length, [2, 9999])
    assert (
        evenly_spaced(393, 10)[0] == 0
        and evenly_spaced(393, 10)[-1] == 392
        and len(evenly_spaced(393, 10)) == 10
    )
    assert evenly_spaced(3, 10) == [0, 1, 2]


def test_decoding_past_the_video_end_names_the_file(g1_root: Path) -> None:
    reader = DatasetReader(g1_root)
    ref = reader.video(2, CAM)
    with pytest.raises(
        ValueError, match=r"episode_000002.mp4: camera .* the video ends after 343 frame\(s\)"
    ):
        list(iter_frame_chunks(ref, reader.info.fps, 400, chunk=200))


# -- keyframes ------------------------------------------------------------------------------------------
def test_keyframe_file_formats_and_errors(tmp_path: Path) -> None:
    f = tmp_path / "kf.yaml"
    f.write_text(
        "- {episode: 1, frame: 0, entity: bottle, box: [10, 20, 30, 40]}\n"
        "- {episode: 1, frame: 5, entity: left_gripper, camera: cam_high, points: [[3, 4], [5, 6]], labels: [1, 0]}\n"
    )
    kf = load_keyframes(f, ["left_gripper", "bottle"])
    assert len(kf) == 2
    at = kf.at(1, CAM)
    assert at[0][0].box == (10, 20, 30, 40) and at[5][0].point_labels == (1, 0)
    assert kf.at(1, "observation.images.wrist") == {0: [at[0][0]]}  # camera-less keyframes apply everywhere
    j = tmp_path / "kf.json"
    j.write_text(
        json.dumps({"keyframes": [{"episode": 2, "frame": 3, "entity": "bottle", "points": [[1, 1]]}]})
    )
    assert load_keyframes(j, ["bottle"]).at(2, CAM)[3][0].point_labels == (1,)
    bad = {
        "- {episode: 1, frame: 0, entity: cup, box: [0, 0, 1, 1]}": r"entity 'cup' is not one of",
        "- {episode: 1, frame: 0, entity: bottle, box: [0, 0, 1, 1], points: [[1, 1]]}": "exactly one of",
        "- {episode: 1, frame: 0, entity: bottle, box: [5, 0, 1, 1]}": "x1 > x0",
        "- {episode: 1, frame: 0, entity: bottle, points: [[1, 1]], labels: [0]}": "at least one point",
        "- {episode: 1, frame: 0, entity: bottle, box: [0, 0, 1, 1]}\n- {episode: 1, frame: 0, entity: bottle, box: [0, 0, 2, 2]}": "both set",
        "{a: 1}": "expected a list of keyframes",
    }
    for text, msg in bad.items():
        f.write_text(text)
        with pytest.raises(ValueError, match=msg):
            load_keyframes(f, ["left_gripper", "bottle"])
    with pytest.raises(FileNotFoundError, match=r"tracks\.keyframes"):
        load_keyframes(tmp_path / "none.yaml", ["bottle"])


# -- tracking logic on synthetic masks ----------------------------------------------------------------------
H, W = 60, 80


class Scene:
    """Squares moving right one pixel a frame; ``hidden[name] = (a, b)`` hides an object on frames [a, b)."""

    def __init__(self, objects: dict[str, tuple[int, int]], hidden: dict[str, tuple[int, int]] | None = None):
        self.objects = objects
        self.hidden = hidden or {}

    def box(self, name: str, t: int) -> np.ndarray:
        x, y = self.objects[name]
        return np.array([x + t, y, x + t + 10, y + 10], float)

    def visible(self, name: str, t: int) -> bool:
        a, b = self.hidden.get(name, (0, 0))
        return not (a <= t < b)

    def mask(self, name: str, t: int) -> np.ndarray:
        m = np.zeros((H, W), bool)
        if self.visible(name, t):
            x0, y0, x1, y1 = self.box(name, t).astype(int)
            m[y0:y1, x0:x1] = True
        return m


class FakeSegmenter:
    """Each track follows the scene object its prompt overlaps most; it forgets the object for good after
    ``forget_after`` hidden frames (as a real tracker drifts)."""

    def __init__(self, scene: Scene, forget_after: int = 10**9) -> None:
        self.scene, self.forget_after, self.t = scene, forget_after, 0
        self.opened: list[tuple[int, str]] = []

    def start_frame(self, frame_index: int, image: np.ndarray) -> None:
        self.t = frame_index

    def _target(self, prompt: Prompt) -> str:
        def overlap(name: str) -> float:
            if prompt.box is not None:
                return float(box_iou(np.array(prompt.box), self.scene.box(name, self.t))[0, 0])
            return points_inside(
                np.array(prompt.points), np.array(prompt.labels), self.scene.mask(name, self.t)
            )

        return max(self.scene.objects, key=overlap)

    def open(self, frame_index: int, prompt: Prompt) -> dict[str, Any]:
        target = self._target(prompt)
        self.opened.append((frame_index, target))
        return {"target": target, "hidden_for": 0, "lost": False}

    def refine(self, handle: dict[str, Any], frame_index: int, prompt: Prompt) -> None:
        handle.update(target=self._target(prompt), hidden_for=0, lost=False)

    def step(self, handles: Sequence[dict[str, Any]], frame_index: int) -> list[tuple[np.ndarray, float]]:
        out = []
        for h in handles:
            visible = self.scene.visible(h["target"], frame_index)
            h["hidden_for"] = 0 if visible else h["hidden_for"] + 1
            if h["hidden_for"] >= self.forget_after:
                h["lost"] = True
            show = visible and not h["lost"]
            out.append((self.scene.mask(h["target"], frame_index) if show else np.zeros((H, W), bool), 0.9))
        return out

    def close(self, handle: dict[str, Any]) -> None:
        handle["lost"] = True


class FakeDetector:
    """Boxes of the visible objects; ``labels[t]`` maps object -> entity index at frame t (default ``labels[-1]``)."""

    def __init__(self, scene: Scene, labels: dict[int, dict[str, int]], n_entities: int) -> None:
        self.scene, self.labels, self.n = scene, labels, n_entities
        self.calls: list[int] = []
        self.t = 0

    def detect(self, image: np.ndarray) -> Detections:
        t = int(image[0, 0, 0])  # the synthetic frames carry their index
        self.calls.append(t)
        mapping = self.labels.get(t, self.labels[-1])
        names = [n for n in self.scene.objects if self.scene.visible(n, t)]
        scores = np.zeros((len(names), self.n))
        for i, n in enumerate(names):
            if n in mapping:
                scores[i, mapping[n]] = 0.9
        return Detections(np.array([self.scene.box(n, t) for n in names]).reshape(-1, 4), scores)


def run(tracker: MultiTracker, frames: int) -> list[list[Any]]:
    return [tracker.process(t, np.full((H, W, 3), t, np.uint8)) for t in range(frames)]


def gparams(**kw: Any) -> GroundedSam2Params:
    return GroundedSam2Params(
        **{"keep_alive": 3, "redetect_every": 4, "min_area": 4, "box_threshold": 0.5, **kw}
    )


def test_hungarian_assignment_beats_greedy_and_respects_threshold() -> None:
    det = Detections(np.arange(8).reshape(2, 4), np.array([[0.9, 0.8], [0.85, 0.1]]))
    got = assign_entities(det, 0.5)
    assert {e: s for e, (_, s) in got.items()} == {1: 0.8, 0: 0.85}  # total 1.65, greedy would give 1.0
    assert assign_entities(det, 0.95) == {}


def test_initial_detection_then_propagation_without_redetection() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)})
    det = FakeDetector(scene, {-1: {"A": 0, "B": 1}}, 2)
    tr = MultiTracker(["a", "b"], FakeSegmenter(scene), det, gparams())
    obs = run(tr, 12)
    assert det.calls == [0]  # every entity stays live: no re-detection
    assert [[o.track_id for o in fo] for fo in obs] == [[0, 1]] * 12
    assert all(o.source == "grounded_sam2" and o.mask is not None for fo in obs for o in fo)
    assert obs[7][0].geometry.bbox == (12.0, 5.0, 22.0, 15.0)


def test_keep_alive_holds_geometry_through_a_short_outage() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)}, hidden={"A": (5, 8)})
    det = FakeDetector(scene, {-1: {"A": 0, "B": 1}}, 2)
    tr = MultiTracker(["a", "b"], FakeSegmenter(scene), det, gparams(keep_alive=3))
    obs = run(tr, 12)
    a = [fo[0] for fo in obs]
    assert [o.source for o in a[4:9]] == [
        "grounded_sam2",
        "keep_alive",
        "keep_alive",
        "keep_alive",
        "grounded_sam2",
    ]
    assert a[6].geometry == a[4].geometry and a[6].mask is None and a[6].score is None
    assert {o.track_id for o in a} == {0} and det.calls == [0]


def test_lost_track_is_recovered_by_periodic_redetection_with_a_new_id() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)}, hidden={"A": (3, 10)})
    seg = FakeSegmenter(scene, forget_after=2)
    det = FakeDetector(scene, {-1: {"A": 0, "B": 1}}, 2)
    tr = MultiTracker(["a", "b"], seg, det, gparams(keep_alive=2, redetect_every=4))
    obs = run(tr, 16)
    a = [fo[0] for fo in obs]
    # hidden 3..9: keep-alive 3, 4; lost from 5; A reappears at 10 but its track forgot it. Detection runs
    # at 0, then on multiples of 4 while A is lost: not at 4 (still in its outage), at 8 (hidden), at 12.
    assert det.calls == [0, 8, 12]
    assert [o.status for o in a[2:7]] == ["active", "outage", "outage", "lost", "lost"]
    assert all(o.geometry is None for o in a[5:12])
    assert (
        [o.track_id for o in a[11:14]] == [0, 2, 2]
        and a[12].source == "grounded_sam2"
        and a[12].mask is not None
    )
    assert tr.stats.reinits == 1 and tr.stats.inits == 2
    assert [o.track_id for o in (fo[1] for fo in obs)] == [1] * 16
    assert any(
        e["event"] == "init" and e["track_id"] == 2 and "re-detection after" in e["reason"]
        for e in tr.stats.history
    )


def test_detection_overlapping_another_live_track_does_not_duplicate_it() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)})
    # at frame 0 the detector sees only A (for entity a); later it calls A "b" as well
    det = FakeDetector(scene, {0: {"A": 0}, -1: {"A": 1}}, 2)
    tr = MultiTracker(["a", "b"], FakeSegmenter(scene), det, gparams(redetect_every=4))
    obs = run(tr, 9)
    assert det.calls == [0, 4, 8]  # b is still pending, so detection keeps running
    assert all(fo[1].track_id == -1 and fo[1].status == "pending" for fo in obs)
    assert tr.stats.ambiguous == 2


def test_keyframe_relabel_moves_the_track_id_to_the_user_label() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)})
    # frame 0: the detector swaps the labels (a on B, b on A); afterwards it is right
    det = FakeDetector(scene, {0: {"A": 1, "B": 0}, -1: {"A": 0, "B": 1}}, 2)
    kf = Keyframe(episode=0, frame=3, entity="a", box=tuple(scene.box("A", 3)))
    tr = MultiTracker(["a", "b"], FakeSegmenter(scene), det, gparams(redetect_every=2), {3: [kf]})
    obs = run(tr, 8)
    assert (obs[0][0].track_id, obs[0][1].track_id) == (0, 1)
    assert obs[0][0].geometry.bbox[1] == 40  # a was on B
    # frame 3: track 1 (labelled b, following A) becomes a's; b is released and re-found at frame 4
    assert obs[3][0].track_id == 1 and obs[3][0].source == "keyframe" and obs[3][0].geometry.bbox[1] == 5
    assert obs[3][1].track_id == -1 and obs[3][1].status == "pending"
    assert obs[4][1].track_id == 2 and obs[4][1].geometry.bbox[1] == 40
    assert tr.stats.keyframe_relabels == 1 and det.calls == [0, 4]
    events = [(e["frame"], e["entity"], e["track_id"], e["event"]) for e in tr.stats.history]
    assert (
        (3, "a", 1, "relabel") in events
        and (3, "b", -1, "released") in events
        and (4, "b", 2, "init") in events
    )


def test_keyframe_refines_its_own_track_or_starts_one() -> None:
    scene = Scene({"A": (5, 5), "B": (5, 40)})
    det = FakeDetector(scene, {-1: {"A": 0}}, 2)
    refine = Keyframe(episode=0, frame=2, entity="a", points=((scene.box("A", 2)[0] + 3, 8.0),))
    start = Keyframe(episode=0, frame=3, entity="b", box=tuple(scene.box("B", 3)))
    seg = FakeSegmenter(scene)
    tr = MultiTracker(["a", "b"], seg, det, gparams(redetect_every=100), {2: [refine], 3: [start]})
    obs = run(tr, 6)
    assert [fo[0].track_id for fo in obs] == [0] * 6 and obs[2][0].source == "keyframe"
    assert [fo[1].track_id for fo in obs] == [-1, -1, -1, 1, 1, 1] and obs[3][1].source == "keyframe"
    assert obs[4][1].source == "grounded_sam2"
    assert tr.stats.keyframe_refines == 1 and tr.stats.keyframe_inits == 1
    assert seg.opened == [(0, "A"), (3, "B")]


# -- real models (tiny, random) on real G1 frames -------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("models")
    words = " ".join(e.prompt for e in G1_ENTITIES).split()
    return {
        "gdino": save_tiny_grounding_dino(d / "gdino", words),
        "sam2": save_tiny_sam2(d / "sam2"),
        "depth": save_tiny_depth(d / "depth"),
        "depth_metric": save_tiny_depth(d / "depth_metric", kind="metric"),
    }


@pytest.fixture(scope="module")
def g1_frames(g1_root: Path) -> np.ndarray:
    reader = DatasetReader(g1_root)
    return next(
        iter_frame_chunks(reader.video(1, CAM), reader.info.fps, reader.episode(1).length, chunk=3)
    ).frames


def test_grounding_dino_scores_each_entity_phrase(
    tiny_models: dict[str, Path], g1_frames: np.ndarray
) -> None:
    from tasks.tracks.models import GroundingDinoDetector

    det = GroundingDinoDetector.load(tiny_models["gdino"], [e.prompt for e in G1_ENTITIES], "cpu")
    assert det.text == "left robot hand . right robot hand . yellow bottle ."
    assert len(det.spans) == 3 and all(len(s) in (2, 3) for s in det.spans)
    out = det.detect(g1_frames[0])
    q = det.model.config.num_queries
    assert out.boxes.shape == (q, 4) and out.scores.shape == (q, 3)
    assert (out.boxes[:, [0, 2]] >= 0).all() and (out.boxes[:, [0, 2]] <= 640).all()
    assert (out.boxes[:, [1, 3]] <= 480).all() and ((out.scores >= 0) & (out.scores <= 1)).all()
    with pytest.raises(ValueError, match="longer than the model's 32 tokens"):
        GroundingDinoDetector.load(tiny_models["gdino"], ["left robot hand " * 12], "cpu")


def test_sam2_segmenter_streams_masks_and_prunes_memory(
    tiny_models: dict[str, Path], g1_frames: np.ndarray
) -> None:
    from tasks.tracks.models import Sam2Segmenter

    seg = Sam2Segmenter.load(tiny_models["sam2"], "cpu", __import__("torch").float32)
    seg.horizon = 1  # keep only what the last frame needs, to see the pruning on a few frames
    handles = []
    for t, img in enumerate(g1_frames):
        seg.start_frame(t, img)
        if t == 0:
            handles = [
                seg.open(0, Prompt(box=(200, 150, 320, 300))),
                seg.open(0, Prompt(points=((400, 200),), labels=(1,))),
            ]
        res = seg.step(handles, t)
        assert len(res) == 2
        for mask, score in res:
            assert mask.shape == (480, 640) and mask.dtype == bool and 0 <= score <= 1
    assert list(seg.frames) == [2]  # one frame slot, shared by every track
    for h in handles:
        assert h.cache is seg.cache and sorted(h.output_dict_per_obj[0]["non_cond_frame_outputs"]) == [1, 2]
        assert list(h.output_dict_per_obj[0]["cond_frame_outputs"]) == [0]


def test_depth_anything_samples_each_mask(tiny_models: dict[str, Path], g1_frames: np.ndarray) -> None:
    import torch

    from tasks.tracks.models import DepthAnythingEstimator

    est = DepthAnythingEstimator.load(tiny_models["depth"], "cpu", torch.float32, batch_size=2)
    assert est.kind == "relative"
    m1 = np.zeros((480, 640), bool)
    m1[100:200, 100:300] = True
    m2 = np.zeros((480, 640), bool)
    m2[300:400, 400:500] = True
    got = est.at_masks(g1_frames, [[m1, m2], [], [m2]])
    assert [len(g) for g in got] == [2, 0, 1]
    # the known answer: 1 / median disparity inside the mask, from the model's own map
    inputs = est.processor(images=[g1_frames[0]], return_tensors="pt")
    with torch.no_grad():
        pred = est.model(**inputs).predicted_depth
    full = torch.nn.functional.interpolate(
        pred[:, None], size=(480, 640), mode="bilinear", align_corners=False
    )[0, 0].numpy()
    want = 1.0 / mask_depth(full, m1)
    assert got[0][0] == pytest.approx(want, rel=1e-4) or (np.isnan(got[0][0]) and np.isnan(want))
    metric = DepthAnythingEstimator.load(tiny_models["depth_metric"], "cpu", torch.float32)
    assert metric.kind == "metric" and metric.units == "metres"


def g1_params(models: dict[str, Path], **kw: Any) -> TracksParams:
    base: dict[str, Any] = {
        "backend": "grounded_sam2",
        "entities": G1_ENTITIES,
        "cameras": (CAM,),
        "max_frames": 6,
        "grounded_sam2": {
            "detector": str(models["gdino"]),
            "segmenter": str(models["sam2"]),
            "chunk_frames": 4,
            "box_threshold": 0.01,
        },
        "depth": {"model": str(models["depth"]), "window": 3},
    }
    base.update(kw)
    return TracksParams.model_validate(base)


def test_grounded_sam2_tracks_g1_with_keyframes_depth_and_rle(
    tiny_models: dict[str, Path], g1_root: Path, tmp_path: Path
) -> None:
    kf = tmp_path / "keyframes.yaml"
    kf.write_text("- {episode: 1, frame: 2, entity: bottle, box: [300, 200, 380, 330]}\n")
    man = tracks_stage(g1_root, tmp_path / "tracks", g1_params(tiny_models), episodes=[1], keyframes=kf)
    t = read_table(tmp_path / "tracks" / "tracks.parquet", "tracks")
    assert t.num_rows == 6 * 3
    assert t.column("frame_index").to_pylist() == [f for f in range(6) for _ in range(3)]
    assert t.column("entity").to_pylist()[:3] == ["left_gripper", "right_gripper", "bottle"]
    rows = t.to_pylist()
    kf_rows = [r for r in rows if r["source"] == "keyframe"]
    assert [(r["frame_index"], r["entity"]) for r in kf_rows] == [(2, "bottle")]
    for r in rows:
        if r["mask_rle"] is None:
            continue
        m = decode_rle(r["mask_rle"])
        g = geometry(m)
        assert m.shape == (480, 640) and g is not None and g.area == r["area"]
        assert (r["bbox_x0"], r["bbox_y0"], r["bbox_x1"], r["bbox_y1"]) == pytest.approx(g.bbox)
        assert (r["centroid_u"], r["centroid_v"]) == pytest.approx(g.centroid, rel=1e-5)
        assert r["depth"] is None or r["depth"] > 0
    with_mask = [r for r in rows if r["mask_rle"] is not None]
    assert with_mask and any(r["depth"] is not None for r in with_mask)
    metrics = man.metrics
    auto = sum(r["source"] == "grounded_sam2" and r["mask_rle"] is not None for r in rows) / len(rows)
    assert metrics["tracked_fraction"] == pytest.approx(auto) and metrics[
        "keyframe_fraction"
    ] == pytest.approx(1 / 18)
    assert metrics["per_episode"]["1"]["frames"] == 6 and metrics["frames"] == 6
    by_entity = metrics["per_episode"]["1"]["tracked_fraction_by_entity"]
    assert by_entity["bottle"] == pytest.approx(
        sum(
            r["entity"] == "bottle" and r["source"] == "grounded_sam2" and r["mask_rle"] is not None
            for r in rows
        )
        / 6
    )
    assert any(
        e["event"] in ("refine", "relabel", "init") and e["frame"] == 2 for e in metrics["label_map"]["1"]
    )
    b = man.backend
    assert b["name"] == "grounded_sam2" and set(b["models"]) == {"grounding_dino", "sam2", "depth"}
    assert b["models"]["depth"]["kind"] == "relative" and b["depth"]["units"] == "relative (1 / disparity)"
    refs = {i.name: i for i in read_manifest(tmp_path / "tracks").inputs}
    assert set(refs) == {"dataset", "keyframes"} and "videos" in refs["dataset"].parts
    # relations back-project the tracked centroids with the sampled depth (pinhole K from the field of view)
    rel = relations_stage(
        g1_root, tmp_path / "tracks", tmp_path / "rel", RelationsParams(source="camera", fov_deg=90.0)
    )
    r = read_table(tmp_path / "rel" / "relations.parquet", "relations")
    assert r.num_rows == 6 * 2 and set(r.column("object").to_pylist()) == {"bottle"}
    assert rel.backend["cameras"] == [CAM]


def test_missing_weights_fail_before_any_frame_is_decoded(
    tiny_models: dict[str, Path], g1_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tasks.tracks.grounded_sam2 as gs

    def no_decoding(*a: Any, **k: Any) -> Any:
        raise AssertionError("decoded a frame before checking the weights")

    monkeypatch.setattr(gs, "iter_frame_chunks", no_decoding)
    monkeypatch.delenv("ESPADA_SAM2", raising=False)
    p = g1_params(tiny_models, grounded_sam2={"detector": str(tiny_models["gdino"])})
    with pytest.raises(WeightsError, match=r"sam2 weights: .*tracks.grounded_sam2.segmenter.*ESPADA_SAM2"):
        tracks_stage(g1_root, tmp_path / "out", p, episodes=[1])
    monkeypatch.setenv("ESPADA_SAM2", str(tmp_path / "nowhere"))
    with pytest.raises(WeightsError, match=r"nowhere \(from \$ESPADA_SAM2\) is not a folder"):
        tracks_stage(g1_root, tmp_path / "out", p, episodes=[1])
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("ESPADA_DEPTH", str(tmp_path / "empty"))
    with pytest.raises(WeightsError, match=r"empty \(from \$ESPADA_DEPTH\) has no config.json"):
        resolve_weights("depth", None)
    assert not (tmp_path / "out" / "tracks.parquet").exists()
    # an explicit episode without its video is an error naming the file
    with pytest.raises(ValueError, match=r"episode_000000.mp4: video of episode 0"):
        tracks_stage(g1_root, tmp_path / "out", g1_params(tiny_models), episodes=[0])


def test_dataset_depth_stream_is_sampled_at_masks(
    tiny_models: dict[str, Path], g1_root: Path, tmp_path: Path
) -> None:
    """A copy of G1 episode 1 with a synthetic depth video (is_depth_map) of known values."""
    import av

    root = tmp_path / "g1d"
    shutil.copytree(g1_root / "meta", root / "meta")
    (root / "data" / "chunk-000").mkdir(parents=True)
    shutil.copy(g1_root / "data" / "chunk-000" / "episode_000001.parquet", root / "data" / "chunk-000")
    vdir = root / "videos" / "chunk-000"
    (vdir / CAM).mkdir(parents=True)
    (vdir / CAM / "episode_000001.mp4").symlink_to(
        g1_root / "videos" / "chunk-000" / CAM / "episode_000001.mp4"
    )
    info = json.loads((root / "meta" / "info.json").read_text())
    dkey = f"{CAM}_depth"
    info["features"][dkey] = {
        **info["features"][CAM],
        "info": {**info["features"][CAM]["info"], "video.is_depth_map": True},
    }
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (vdir / dkey).mkdir()
    quiet_libav_logging()
    with av.open(str(vdir / dkey / "episode_000001.mp4"), "w") as c:
        s = c.add_stream("libx264", rate=30, options={"qp": "0", "preset": "ultrafast"})
        s.width, s.height, s.pix_fmt = 640, 480, "yuv420p"
        for i in range(8):
            img = np.full((480, 640), 100 + 10 * i, np.uint8)
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="gray").reformat(format="yuv420p")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    p = g1_params(tiny_models, depth={"source": "dataset", "stream_scale": 0.01, "smoothing": "none"})
    man = tracks_stage(root, tmp_path / "tracks", p, episodes=[1])
    assert man.backend["depth"]["source"] == "dataset" and "depth" not in man.backend["models"]
    rows = read_table(tmp_path / "tracks" / "tracks.parquet", "tracks").to_pylist()
    seen = [r for r in rows if r["mask_rle"] is not None]
    assert seen
    for r in seen:  # constant depth frames: the median is the frame's value (x 0.01), up to YUV rounding
        assert r["depth"] == pytest.approx((100 + 10 * r["frame_index"]) * 0.01, rel=0.05)
