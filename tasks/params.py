"""Typed ``params.yaml``: one frozen pydantic model per stage section, parsed once at the entry point.

``load_params(path, overrides)`` rejects unknown keys, wrong types (strictly: ``rho: true`` is not
1.0, ``"5"`` is not 5), out-of-range values, duplicate YAML keys and non-UTF-8 files before any stage
runs, naming the offending key (``propagate.rho: ...``). ``overrides`` are lerobot-style
``--section.key=value`` flags. A stage is handed :meth:`Params.restrict` of the sections it declares
(``tasks/stages.py``), and ``dvc.yaml`` lists exactly those sections as the stage's params.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from tasks.errors import EspadaError

VideoCodec = Literal[
    "libsvtav1",
    "h264",
    "hevc",
    "auto",
    "h264_videotoolbox",
    "hevc_videotoolbox",
    "h264_nvenc",
    "hevc_nvenc",
    "h264_vaapi",
    "h264_qsv",
]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SampleParams(_Section):
    """``espada sample aloha``: simulated scripted demonstrations (the default data set)."""

    task: Literal["transfer_cube", "insertion"] = "transfer_cube"
    episodes: int = Field(50, ge=1, le=100_000)
    seed: int = 0
    jitter: float = Field(0.3, ge=0.0, lt=1.0)
    """Tempo jitter: every waypoint interval is scaled by a factor drawn from [1 - jitter, 1 + jitter]."""
    render: Literal["none", "top"] = "none"
    pose_noise: float = Field(0.02, ge=0.0, le=0.1)
    """Waypoint position noise in metres per unit of jitter: at most ``jitter * pose_noise`` per axis
    (6 mm at the default jitter 0.3; none at jitter 0, which reproduces ACT's nominal schedule)."""
    image_height: int = Field(480, ge=16, le=480)
    """Rendered ``top`` camera size (only with ``render: top``); MuJoCo's offscreen buffer is 480x640."""
    image_width: int = Field(640, ge=16, le=640)


class EntityPrompt(_Section):
    """An entity to track: its label in the tables and its text prompt for open-vocabulary detection."""

    name: str
    prompt: str
    role: Literal["gripper", "object"]


class GroundedSam2Params(_Section):
    """``tracks.backend: grounded_sam2``: Grounding DINO detections seed SAM2 video propagation (paper §A).

    Model folders come from here or from ``ESPADA_GROUNDING_DINO`` / ``ESPADA_SAM2`` (loaded offline).
    """

    detector: str | None = None
    """Local Grounding DINO folder (``GroundingDinoForObjectDetection`` + processor); else ``ESPADA_GROUNDING_DINO``."""
    segmenter: str | None = None
    """Local SAM2 folder (``Sam2VideoModel`` + ``Sam2VideoProcessor``); else ``ESPADA_SAM2``."""
    box_threshold: float = Field(0.35, gt=0.0, lt=1.0)
    """An entity's detection counts when its phrase score (max token sigmoid) reaches this."""
    iou_match: float = Field(0.3, gt=0.0, le=1.0)
    """IoU (boxes; for point prompts: fraction of positive points inside the mask) that associates a
    detection or a user keyframe with an existing track."""
    keep_alive: int = Field(10, ge=0)
    """Frames a track may go without a mask before it is lost; during the outage its last geometry is held
    (``source = keep_alive``) and its track id is kept."""
    redetect_every: int = Field(15, ge=1)
    """Re-run the detector every K frames while some entity is lost or not yet found."""
    min_area: int = Field(16, ge=1)
    """A mask smaller than this many pixels counts as no mask."""
    mask_threshold: float = 0.0
    """SAM2 mask logits above this are foreground."""
    chunk_frames: int = Field(32, ge=1)
    """Frames decoded (and depth-estimated) at a time: memory is bounded by this, not the episode length."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "bfloat16", "float16"] = "float32"


class DepthParams(_Section):
    """Depth sampled at each tracked mask for back-projection (paper §A, Eq. 1); maps are never stored."""

    source: Literal["depth_anything", "dataset", "none"] = "depth_anything"
    """``depth_anything``: Depth Anything V2 (``DepthAnythingForDepthEstimation``) per frame; ``dataset``: the
    dataset's own depth video stream for the camera; ``none``: leave the ``depth`` column null."""
    model: str | None = None
    """Local Depth Anything folder; else ``ESPADA_DEPTH``. Metric or relative is read from its config:
    relative models predict inverse depth, stored as ``1 / disparity`` (scale it with ``relations.z_scale``)."""
    stream: str | None = None
    """``source: dataset``: the depth video key; ``None`` finds the video feature marked
    ``video.is_depth_map`` whose name contains the colour camera's name."""
    stream_scale: float = Field(0.001, gt=0.0)
    """``source: dataset``: multiply decoded depth values by this (millimetres to metres by default)."""
    smoothing: Literal["median", "ema", "none"] = "median"
    """Temporal smoothing of each entity's per-frame mask depth: a centred running median (robust to
    single-frame flicker, keeps steps) or a causal EMA; missing samples are skipped, never invented."""
    window: int = Field(5, ge=1)
    """``median``: window in frames (odd is centred)."""
    alpha: float = Field(0.5, gt=0.0, le=1.0)
    """``ema``: weight of the new sample."""
    batch_size: int = Field(8, ge=1)
    """Frames per depth-model forward pass."""


class TracksParams(_Section):
    """tracks stage: which perception backend produces per-frame masks, and for which entities."""

    backend: Literal["oracle", "grounded_sam2"] = "oracle"
    entities: tuple[EntityPrompt, ...] = (
        EntityPrompt(name="left_gripper", prompt="left robot gripper", role="gripper"),
        EntityPrompt(name="right_gripper", prompt="right robot gripper", role="gripper"),
        EntityPrompt(name="cube", prompt="red cube", role="object"),
        EntityPrompt(name="peg", prompt="red peg", role="object"),
        EntityPrompt(name="socket", prompt="blue socket", role="object"),
    )
    """Entities to track; backends track those present in the scene (ALOHA: cube, or peg and socket)."""
    cameras: tuple[str, ...] = ("observation.images.top",)
    keyframes: str | None = None
    """Optional YAML/JSON file of user boxes or points at chosen frames (seeding and correction; see
    :mod:`tasks.tracks.keyframes` for the format), relative to the project root. ``espada run`` hands it to
    the tracks stage as its ``keyframes`` input (so its content is part of the stage's fingerprint)."""
    max_frames: int | None = Field(None, ge=1)
    """Track only the first N frames of each episode (quick looks, tests, benchmarks)."""
    grounded_sam2: GroundedSam2Params = GroundedSam2Params()
    depth: DepthParams = DepthParams()


DISTORTION_COUNTS: dict[str, tuple[int, ...]] = {"opencv": (4, 5, 8), "fisheye": (4,), "none": (0,)}
"""Coefficient counts each lens model takes (OpenCV's ``distCoeffs`` and ``cv2.fisheye``'s ``D``)."""
DISTORTION_NAMES = {
    "opencv": "k1 k2 p1 p2, then k3, then k4 k5 k6",  # no brackets: the CLI prints errors as rich markup
    "fisheye": "k1 k2 k3 k4",
    "none": "a distortion-free camera",
}


class Distortion(_Section):
    """Lens distortion of one camera in OpenCV's conventions (pixels are undistorted before Eq. 1).

    ``opencv``: the Brown–Conrady / rational model of ``cv2.undistortPoints``, 4, 5 or 8 coefficients
    ``k1 k2 p1 p2 [k3 [k4 k5 k6]]``; ``fisheye``: the equidistant model of ``cv2.fisheye``, 4 coefficients
    ``k1 k2 k3 k4``; ``none``: a distortion-free camera (overrides a calibration in the dataset).
    """

    model: Literal["opencv", "fisheye", "none"]
    coefficients: tuple[float, ...] = ()

    @model_validator(mode="after")
    def _count(self) -> Distortion:
        counts = DISTORTION_COUNTS[self.model]
        n = len(self.coefficients)
        if n not in counts:
            expected = ", ".join(str(c) for c in counts[:-1]) + " or " * (len(counts) > 1) + str(counts[-1])
            raise ValueError(
                f"model {self.model!r} takes {expected} coefficients ({DISTORTION_NAMES[self.model]}), got {n}"
            )
        bad = [c for c in self.coefficients if not math.isfinite(c)]
        if bad:
            raise ValueError(f"distortion coefficients must be finite numbers, got {list(self.coefficients)}")
        return self


def _distortion_message(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}" if loc else msg)
    return "; ".join(parts)


def parse_distortion(entry: Any, where: str) -> Distortion:
    """A :class:`Distortion` from a ``{"model": ..., "coefficients": [...]}`` mapping; ``ValueError`` naming
    ``where`` (a file and camera, or a params key) otherwise."""
    if isinstance(entry, Distortion):
        return entry
    if not isinstance(entry, dict):
        raise ValueError(
            f"{where}: expected {{model: opencv|fisheye|none, coefficients: [...]}}, got {entry!r}"
        )
    try:
        return Distortion.model_validate(entry)
    except ValidationError as exc:
        raise ValueError(f"{where}: {_distortion_message(exc)}") from None


class RelationsParams(_Section):
    """relations stage: back-projection (paper Eq. 1) and gripper–object distances (Eq. 2)."""

    source: Literal["camera", "world"] = "world"
    """``camera``: back-project tracked centroids with depth; ``world``: simulator 3D positions."""
    z_scale: float = Field(1.0, gt=0.0)
    preferred_cameras: tuple[str, ...] = ("observation.images.top", "observation.images.cam_high")
    intrinsics: (
        tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] | None
    ) = None
    """Camera matrix K; when absent it comes from ``sim/cameras.json`` or the dataset."""
    fov_deg: float | None = Field(None, gt=0.0, lt=180.0)
    """Horizontal field of view for a pinhole K (principal point at the image centre) when neither
    ``intrinsics`` nor the dataset has a calibration; only the temporal trend of r_t matters (paper §A)."""
    distortion: dict[str, Distortion] | None = None
    """Lens distortion per camera (key: camera name, ``wrist`` or ``observation.images.wrist``), e.g.
    ``{wrist: {model: opencv, coefficients: [k1, k2, p1, p2, k3]}}``; it overrides the dataset's own
    (``"distortion"`` next to ``K`` in ``cameras.json`` or ``meta/info.json``). Cameras without one are
    pinhole."""
    grippers: tuple[str, ...] = ("left_gripper", "right_gripper")
    """Entities that are grippers (the g of r_t(g, o)); every other entity is an object."""
    objects: tuple[str, ...] | None = None
    """Objects to relate to the grippers; ``None``: every non-gripper entity present."""

    @field_validator("distortion", mode="before")
    @classmethod
    def _distortion(cls, v: Any) -> Any:
        if v is None:
            return None
        if not isinstance(v, dict):
            raise ValueError(
                "expected a mapping camera -> {model: opencv|fisheye|none, coefficients: [...]}, "
                f"got {type(v).__name__}"
            )
        return {str(cam): parse_distortion(entry, f"camera {cam!r}") for cam, entry in v.items()}


class RulesParams(_Section):
    """Thresholds of the deterministic ``rules`` segmenter: the paper's policy hints, as numbers.

    Distances are in scene units (metres for the simulator and for metric depth; relative depth needs
    ``relations.z_scale``); speeds are in scene units per second. See :mod:`tasks.seed_labels.rules`.
    """

    near_contact: float = Field(0.05, gt=0.0)
    """r_t below this: the gripper touches or holds the object (a near-contact plateau when r_t is flat)."""
    near_zone: float = Field(0.14, gt=0.0)
    """r_t below this and closing: a fine approach (precision)."""
    plateau_speed: float = Field(0.02, gt=0.0)
    """|dr/dt| below this: r_t is flat (a plateau); above: the pair is closing or separating."""
    transit_speed: float = Field(0.20, gt=0.0)
    """Closing faster than this is transit, not a fine approach."""
    separate_speed: float = Field(0.05, gt=0.0)
    """r_t growing faster than this, the gripper itself moving away at least as fast: a retreat (casual)."""
    static_speed: float = Field(0.01, ge=0.0)
    """Gripper speed below this: static, no evidence either way (the previous intent continues)."""
    slow_speed: float = Field(0.08, gt=0.0)
    """Gripper speed below this (and above ``static_speed``): a micro-adjustment; above: transit."""
    steady_accel: float = Field(0.2, gt=0.0)
    """|d speed/dt| below this: steady, low-variance motion (a micro-adjustment, not a speed-up or slow-down)."""
    smoothing: int = Field(5, ge=1)
    """Window (frames) of the moving average applied to r_t and positions before differentiating."""
    l_min: int = Field(8, ge=1)
    g_min: int = Field(5, ge=0)
    hysteresis: int = Field(3, ge=1)
    l_micro: int = Field(6, ge=0)
    max_segments: int = Field(4, ge=1)
    """Parsimony: segments beyond this many are merged away unless their evidence is strong."""
    strong_evidence: int = Field(15, ge=0)
    """Frames of a segment's own-label evidence that make it 'strong' (kept against parsimony)."""
    proprio_slow: float = Field(0.35, gt=0.0, le=1.0)
    """Proprioception fallback: joint speed below this fraction of the episode's 90th percentile is slow."""
    event_context: int = Field(15, ge=0)
    """Proprioception fallback: frames around a gripper-event window where slow motion means precision;
    farther from every event is casual."""


class LlmParams(_Section):
    """``seed_labels.backend: llm``: segmentation by an OpenAI-compatible chat endpoint (paper §A)."""

    model: str | None = None
    """Model name sent to the endpoint; else ``ESPADA_LLM_MODEL``."""
    base_url: str | None = None
    """Endpoint, e.g. ``http://127.0.0.1:8000/v1``; else ``ESPADA_LLM_BASE_URL``, else ``OPENAI_BASE_URL``."""
    api_key_env: str = "OPENAI_API_KEY"
    """Environment variable holding the API key (never written to params or manifests); unset: ``EMPTY``."""
    char_budget: int = Field(16_000, ge=500)
    """Characters of frame-wise data in the prompt: the most evenly spaced frames that fit are sent."""
    decimals: int = Field(3, ge=0, le=8)
    """Float rounding of the compact prompt data."""
    max_attempts: int = Field(3, ge=1, le=10)
    """Requests per episode; an invalid answer is sent back with the validation error."""
    timeout_s: float = Field(120.0, gt=0.0)
    temperature: float | None = None
    """Sent only when set (some reasoning models accept only their default)."""
    max_tokens: int | None = Field(None, ge=1)
    json_mode: bool = True
    """Ask for ``response_format: json_object``."""
    replay: str | None = None
    """An earlier ``llm_exchanges.jsonl`` (or its seed_labels folder): requests whose prompt hash is there
    reuse the recorded answer instead of calling the endpoint."""
    offline: bool = False
    """With ``replay``: never call the endpoint; a request missing from the cache is a failure."""


class VlmParams(_Section):
    """The VLM episode summary attached to the LLM prompt (paper §A): ~10 frames plus their 3D cues."""

    backend: Literal["internvl", "openai", "none"] = "openai"
    """``internvl``: local ``InternVLForConditionalGeneration``; ``openai``: an OpenAI-compatible vision
    endpoint (``seed_labels.llm``'s unless ``base_url``/``model`` are set here); ``none``: no summary."""
    model: str | None = None
    """``internvl``: local folder, else ``ESPADA_VLM``; ``openai``: model name, else ``ESPADA_VLM_MODEL``, else
    the llm model."""
    base_url: str | None = None
    frames: int = Field(10, ge=4, le=10)
    """Evenly sampled frames of the seed episode (the paper uses 4 to 10)."""
    camera: str | None = None
    """Camera whose frames are shown; ``None``: the camera selected most often in the relations."""
    image_size: int = Field(448, ge=28, le=2048)
    """Frames are downscaled so that their longer side is at most this many pixels."""
    max_new_tokens: int = Field(768, ge=16)
    max_attempts: int = Field(2, ge=1, le=10)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    dtype: Literal["float32", "bfloat16", "float16"] = "bfloat16"


class SeedLabelsParams(_Section):
    """seed_labels stage: segment one episode into casual / precision spans."""

    backend: Literal["rules", "llm"] = "rules"
    seed_episode: int | None = Field(None, ge=0)
    """The episode to segment; ``None``: the dataset's first episode (of ``--episodes`` when given)."""
    rules: RulesParams = RulesParams()
    llm_fallback: Literal["fail", "rules"] = "rules"
    """When the ``llm`` backend cannot give a valid answer (endpoint down, timeouts, invalid answers after
    ``llm.max_attempts``, no relations): fail, or segment with ``rules`` and record which happened."""
    llm: LlmParams = LlmParams()
    vlm: VlmParams = VlmParams()
    force_gripper: bool = False
    """Apply gripper-event precision forcing (paper §C) to the seed labels themselves. Off by default:
    forcing goes on top of the final labels downstream, and ALOHA's gripper opens during the approach."""


class GripperParams(_Section):
    """Gripper-event precision forcing (paper §C)."""

    dims: tuple[int, ...] | None = None
    """Action dimensions that are grippers; ``None`` finds them from the dataset's feature names."""
    lookahead: int = Field(4, ge=1)
    threshold: float = Field(0.03, gt=0.0)
    eps: float = Field(3.0, gt=0.0)
    """DBSCAN neighbourhood in frames."""
    min_samples: int = Field(1, ge=1)
    pad: int = Field(2, ge=0)
    max_event_s: float | None = Field(1.2, gt=0.0)
    """A cluster of candidate frames lasting longer than this (seconds) is a slow, continuous gripper
    motion (a scripted gripper opening all along an approach, a hand drifting), not a grasp or release:
    it is not forced. ``None`` applies the paper's rule literally."""


class PropagateParams(_Section):
    """propagate stage: banded DTW label transfer from seed episode(s) (paper §B)."""

    rho: float | Literal["auto"] = "auto"
    """Band half-width ``b = floor(rho * max(T0, Tk))``; the paper's default is 0.08. ``auto`` (the project
    default) widens the band from 0.05 while the alignment cost still improves materially: demonstrations
    differ in the tempo of each phase, not only overall, and a fixed 0.08 can clip the true alignment
    (see ``benchmarks/sim_propagation.py`` and ``benchmarks/g1_propagation.py``)."""
    snap_window: int = Field(12, ge=0)
    snap_pool: int = Field(5, ge=1)
    snap_window_s: float | None = Field(None, ge=0.0)
    """The boundary snap window in seconds; when set it replaces ``snap_window`` (frames), so one setting
    means the same at 12, 30 and 50 fps (12 frames is 0.24 s at 50 fps but 1 s at 12 fps)."""
    snap_pool_s: float | None = Field(None, gt=0.0)
    """The snap's feature-summary pool in seconds; when set it replaces ``snap_pool`` (frames)."""
    features: tuple[Literal["action", "kinematics", "norms", "angles"], ...] = (
        "action",
        "kinematics",
        "norms",
        "angles",
    )
    seed_episodes: tuple[int, ...] | None = None
    """Which labelled episodes of the seed-labels input act as seeds; ``None``: every one."""
    auto_rho_tol: float = Field(0.02, gt=0.0, lt=1.0)
    """``rho: auto``: keep widening the band while the normalised cost falls by at least this fraction."""
    auto_rho_max: float = Field(0.4, gt=0.05, le=1.0)
    auto_rho_min: float = Field(0.05, gt=0.0, le=1.0)
    """``rho: auto``: the band it starts from (and the narrowest it keeps)."""
    force_seeds: bool = False
    """Apply gripper-event forcing to the seed episodes too. Off by default: a seed's labels (often a
    person's) come back exactly as given; target episodes are always forced."""
    min_segment_s: float = Field(0.2, ge=0.0)
    """Shortest propagated segment, seconds: a shorter span is absorbed by its neighbours, gripper-forced
    precision winning over casual (:mod:`tasks.propagate.refine`). Seeds keep their labels as given.
    0.2 s removes the 1-5 frame slivers and changes no labelled figure: the shortest true segment is
    10 frames at 50 fps on the simulator, 40 at 30 fps on the G1 (benchmarks/results/labels); 0 is off."""
    combine: Literal["best", "vote"] = "best"
    """Several seeds: ``best``, each target takes the labels of the seed it aligns with best; ``vote``,
    every seed votes at every frame, weighted by its local alignment cost (:mod:`tasks.propagate.vote`)."""
    vote_window_s: float = Field(0.5, gt=0.0)
    """Window, seconds, over which the local alignment cost behind votes and confidence is averaged."""
    boundary_events: tuple[Literal["gripper", "speed", "relation"], ...] = ()
    """Move each mapped boundary to the target's signal event of the kind next to the seed's boundary
    (gripper command onset/end, joint-speed minimum, an ``r_t`` threshold crossing of the same pair and
    direction: needs the relations stage's output); empty: off (:mod:`tasks.propagate.refine`)."""
    relation_thresholds: tuple[float, ...] = Field((0.14,), min_length=1)
    """``boundary_events: [relation]``: the ``r_t`` values (the relations' units, metres for the
    simulator's world positions) whose crossings are events; 0.14 is the rules segmenter's ``near_zone``."""
    event_window_s: float = Field(0.3, gt=0.0)
    """How far, seconds, an event may be from a boundary (seed) and from its predicted place (target)."""
    method: Literal["dtw", "learned", "dtw+learned"] = "dtw"
    """``dtw``: the paper's transfer; ``learned``: a frame classifier on the seeds' frames, HMM-smoothed
    (:mod:`tasks.propagate.learned`); ``dtw+learned``: their probabilities averaged (``learned_weight``)."""
    learned_model: Literal["gbt", "logreg"] = "gbt"
    learned_weight: float = Field(0.5, ge=0.0, le=1.0)
    """``dtw+learned``: the classifier's share of the per-frame precision probability."""

    @field_validator("rho")
    @classmethod
    def _rho_range(cls, v: float | str) -> float | str:
        if isinstance(v, float) and not 0.0 < v <= 1.0:
            raise ValueError("rho must be in (0, 1] or 'auto' (the paper uses 0.05 to 0.10)")
        return v


class CompileParams(_Section):
    """compile stage: replicate-before-downsample and geometric consistency (paper §C)."""

    factors: dict[Literal["casual", "precision"], int] = {"precision": 2, "casual": 4}
    """RBD downsampling factor per label (the paper's settings: 2/4, 1/3, 4/6 as precision/casual)."""
    chunk_size: int = Field(100, ge=1)
    """Original chunk horizon K (ACT's default 100)."""
    repo_id: str | None = None
    """The compiled dataset's name in its metadata and on the hub; ``None``: ``<input name>_espada``."""
    require_all: bool = False
    """Fail when some source episodes would not be compiled (unlabelled, or outside ``--episodes``)
    instead of naming them in one warning."""
    write_dataset: bool = True
    """False: write only ``replicas.parquet`` and ``compile.json`` (no LeRobot dataset; streams)."""
    video: Literal["reference", "reencode", "none"] = "reference"
    """Cameras of the compiled dataset. ``reference``: the source video files themselves (linked), each
    row keeping its source frame's timestamp, so every frame lerobot returns is the source frame, bit for
    bit, and nothing is decoded or encoded (:mod:`tasks.compile.reference`); ``reencode``: the kept frames
    decoded and encoded again with ``vcodec`` (evenly spaced timestamps, for tools that need them);
    ``none``: no cameras."""
    missing_video: Literal["drop_camera", "drop_episodes", "fail"] = "drop_camera"
    """When some compiled episodes have no video for a camera (lerobot needs every episode to have every
    camera): leave the camera out, leave those episodes out, or fail; the choice is named in one warning."""
    val_fraction: float = Field(0.0, ge=0.0, lt=1.0)
    """Share of source episodes (the last ones) whose replicas form ``meta/info.json``'s ``val`` split; all
    replicas of a source episode are on one side, so no source leaks between train and validation."""
    min_replica_frames: int = Field(2, ge=1)
    """Replicas keeping fewer frames than this are not written (only very short episodes have them)."""
    writer: Literal["bulk", "add_frame"] = "bulk"
    """How episodes go through lerobot's API: whole columns at once, or lerobot's per-frame loop."""
    vcodec: VideoCodec = "libsvtav1"
    """Video codec for re-encoded cameras: lerobot 0.4.4's ``VALID_VIDEO_CODECS`` (a test checks the list)."""
    action_target: Literal["command", "reached", "lead"] = "command"
    """What a compiled step commands (:mod:`tasks.compile.targets`): the demonstration's command at the
    stride's end (``command``), the joint pose it reached ``reached_lag`` frames after that command
    (``reached``), or its command ``reached_lag`` frames later (``lead``, ahead of the stride); grippers keep
    their command. Measured by ``espada evaluate replay`` (``docs/replay.md``)."""
    reached_lag: int = Field(2, ge=0)
    """``k`` of ``reached`` / ``lead``: 2 frames, the controller lag measured on both simulated ALOHA tasks
    (``|state[t + k] - action[t]|`` is smallest at ``k = 2``, ``benchmarks/results/replay``)."""
    contact_factor: int | None = Field(None, ge=1)
    """Graded speed inside precision (:mod:`tasks.compile.contact`): precision frames in the last
    ``contact_distance`` metres of a precision span's tool-point path, or within ``contact_window`` frames
    of a gripper event, get this factor; ``None``: off. Needs tool positions (a simulated sample's
    ``sim/oracle.parquet``)."""
    contact_distance: float = Field(0.04, ge=0.0)
    """Metres of tool-point path left in a precision span below which frames are contact frames. 0.04:
    insertion replays 32/32 at 1.82x with contact frames at 1x (0.02: 22/32 at 1.97x; see
    ``benchmarks/results/replay``)."""
    contact_window: int = Field(5, ge=0)
    """Frames either side of a gripper event that are contact frames."""

    @field_validator("repo_id")
    @classmethod
    def _repo_id(cls, v: str | None) -> str | None:
        # the hub's rule (huggingface_hub.utils.validate_repo_id): [namespace/]name, letters, digits,
        # '-', '_', '.', no '--' or '..', not starting or ending with '-' or '.', at most 96 characters
        part = r"(?!.*(--|\.\.))[A-Za-z0-9_](?:[A-Za-z0-9_.-]*[A-Za-z0-9_])?"
        if v is not None and (len(v) > 96 or not re.fullmatch(rf"(?:{part}/)?{part}", v)):
            raise ValueError(
                f"{v!r} is not a hub repo id; expected NAME or NAMESPACE/NAME of letters, digits, '-', '_' "
                "and '.' (no '..', no path)"
            )
        return v

    @field_validator("factors")
    @classmethod
    def _factors(cls, v: dict[str, int]) -> dict[str, int]:
        for label in ("casual", "precision"):
            if label not in v:
                raise ValueError(f"a factor for {label!r} is required")
            if v[label] < 1:
                raise ValueError(f"factor for {label!r} is {v[label]}; factors must be >= 1")
        return v


class EvaluateParams(_Section):
    """``espada evaluate policy``: train one policy per condition and roll it out in gym-aloha."""

    profile: Literal["cpu", "gpu"] = "cpu"
    """``cpu``: reduced-width ACT on state (joints + object poses); ``gpu``: the paper's image ACT and DP."""
    rollouts: int = Field(50, ge=1)
    steps: int = Field(3000, ge=1)
    """Training steps per condition (the same for every condition)."""
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-4, gt=0.0)
    chunk_size: int = Field(50, ge=2)
    """Original chunk horizon K of the evaluated policy (accelerated conditions use K' from it)."""
    dim_model: int = Field(128, ge=8)
    n_encoder_layers: int = Field(2, ge=1)
    n_decoder_layers: int = Field(1, ge=1)
    dim_feedforward: int = Field(512, ge=8)
    n_heads: int = Field(8, ge=1)
    max_steps: int = Field(400, ge=1)
    """Rollout step limit at the dataset's control rate (the demonstrations' length)."""
    seed: int = 0
    eval_seed: int = 100_000
    """Rollout ``i`` resets the environment with seed ``eval_seed + i`` (the same for every condition)."""
    entropy_samples: int = Field(10, ge=2)
    """DemoSpeedup: action chunks sampled from ACT's CVAE prior per frame."""
    entropy_pool: int = Field(5, ge=1)
    """Chunks starting at ``t - pool + 1 .. t`` are pooled for frame ``t`` (``pool * samples`` actions)."""
    entropy_bandwidth: float = Field(1.0, gt=0.0)
    min_cluster_size: int = Field(5, ge=2)
    image_size: tuple[int, int] = (240, 320)
    """``gpu`` profile: top-camera frames are resized to (height, width) before the backbone."""
    pretrained_backbone: bool = True
    """``gpu`` profile: ImageNet ResNet-18 weights (the paper's setting; needs them cached or a network)."""
    temporal_ensemble_coeff: float | None = None
    """ACT's temporal ensembling at rollout (a chunk every step, ACT's coefficient 0.01); ``None``: off
    (:mod:`tasks.evaluate.execution_options`)."""
    precision_action_steps: int | None = Field(None, ge=1)
    """At most this many actions of a chunk run open loop while the observation is in a precision span
    (read from the training data's ``espada_label``); ``None``: the whole ``n_action_steps``."""


class DatasetParams(_Section):
    """The dataset a project runs on (``espada init DATASET``); empty: the simulated sample.

    Read by ``espada run`` and by the ``dvc.yaml`` that ``espada dvc-yaml`` writes for the project (its
    commands interpolate these keys, so DVC tracks them), never by a stage: a stage is handed the
    dataset itself, and its identity is the content hash of the parts it reads.
    """

    repo_id: str | None = Field(None, pattern=r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")
    """A hub repo id (``user/name``), found the way lerobot finds it (``HF_LEROBOT_HOME/<repo id>``,
    then the hub cache)."""
    revision: str | None = Field(None, pattern=r"^[\w./-]+$")
    """A hub revision (branch, tag or commit) of ``repo_id``; ``None``: the local copy, else ``main``."""
    path: str | None = None
    """A dataset folder instead of a repo id (relative to the project)."""
    episodes: str | None = Field(None, pattern=r"^\d+(-\d+)?(,\d+(-\d+)?)*$")
    """The episode subset, as ``--episodes`` takes it (``"1,2,4-9"``); ``None``: every episode."""

    @field_validator("episodes", mode="before")
    @classmethod
    def _one_episode(cls, v: Any) -> Any:
        return str(v) if isinstance(v, int) and not isinstance(v, bool) else v  # ``episodes: 3``

    @model_validator(mode="after")
    def _one_source(self) -> DatasetParams:
        if self.repo_id is not None and self.path is not None:
            raise ValueError("give repo_id or path, not both")
        if self.revision is not None and self.repo_id is None:
            raise ValueError("revision needs repo_id (a folder has no revisions)")
        if self.episodes is not None and self.repo_id is None and self.path is None:
            raise ValueError("episodes needs repo_id or path (the sample's size is sample.episodes)")
        return self

    @property
    def spec(self) -> str | None:
        """What ``--dataset`` would be given: the repo id or the path (``None``: the sample)."""
        return self.repo_id or self.path

    @property
    def episode_list(self) -> list[int] | None:
        """:attr:`episodes` as indices (``"1,4-6"`` -> ``[1, 4, 5, 6]``)."""
        if self.episodes is None:
            return None
        out: list[int] = []
        for part in self.episodes.split(","):
            a, _, b = part.partition("-")
            out.extend(range(int(a), int(b or a) + 1))
        return out

    @property
    def name(self) -> str | None:
        """The data folder's name under ``data/``: the repo id's or the path's last part."""
        spec = self.spec
        return None if spec is None else Path(spec).name


class Params(_Section):
    """The whole ``params.yaml``."""

    dataset: DatasetParams = DatasetParams()
    sample: SampleParams = SampleParams()
    tracks: TracksParams = TracksParams()
    relations: RelationsParams = RelationsParams()
    seed_labels: SeedLabelsParams = SeedLabelsParams()
    gripper: GripperParams = GripperParams()
    propagate: PropagateParams = PropagateParams()
    compile: CompileParams = CompileParams()
    evaluate: EvaluateParams = EvaluateParams()

    def section_dump(self, keys: tuple[str, ...]) -> dict[str, Any]:
        """The named sections as JSON-able values (what a stage's manifest and cache key record)."""
        return {key: getattr(self, key).model_dump(mode="json") for key in keys}

    def restrict(self, keys: tuple[str, ...], stage: str) -> Params:
        """A copy in which only the sections ``keys`` can be read; any other raises naming the stage.

        A stage is handed this view, so a stage reading a section it does not declare (whose changes
        would then not invalidate its cache or its DVC stage) fails loudly instead of going stale.
        """
        unknown = sorted(set(keys) - set(type(self).model_fields))
        if unknown:
            raise ValueError(f"stage {stage!r} declares unknown params section(s) {unknown}")
        values: dict[str, Any] = {
            name: getattr(self, name) if name in keys else Undeclared(stage, name, keys)
            for name in type(self).model_fields
        }
        return type(self).model_construct(None, **values)


class Undeclared:
    """Stands in for a params section a stage did not declare (see :meth:`Params.restrict`)."""

    def __init__(self, stage: str, section: str, declared: tuple[str, ...]) -> None:
        self._where = (stage, section, declared)

    def __getattr__(self, name: str) -> Any:
        stage, section, declared = object.__getattribute__(self, "_where")
        raise UndeclaredParamsError(
            f"stage {stage!r} read params section {section!r} ({section}.{name}) but declares only "
            f"{list(declared)}; add it to the stage's params in tasks/stages.py"
        )


class UndeclaredParamsError(RuntimeError):
    """A stage read a params section it does not declare: a bug in the stage table, not user input."""


class ParamsError(EspadaError, ValueError):
    """``params.yaml`` is invalid; the message names the file and the key."""


MOVED = {
    ("propagate", "gripper"): "gripper",
    ("propagate", "workers"): "is an execution option now (the --workers flag), not a parameter",
    ("sample", "workers"): "is an execution option now (the --workers flag), not a parameter",
    ("tracks", "episodes"): "is the --episodes option now (every stage and espada run take it)",
    ("compile", "require_video"): "is compile.missing_video now (drop_camera, drop_episodes or fail)",
}
"""Keys that moved or became execution options (``--workers``), with a message instead of 'extra input'."""


def _moved_keys(data: dict[str, Any], where: str) -> None:
    for (section, key), target in MOVED.items():
        if isinstance(data.get(section), dict) and key in data[section]:
            what = target if " " in target else f"moved to the top-level section {target!r}"
            raise ParamsError(f"{where}: {section}.{key} {what}")
    video = data.get("compile", {}).get("video") if isinstance(data.get("compile"), dict) else None
    if isinstance(video, bool):
        raise ParamsError(
            f"{where}: compile.video is {video!r}; it is one of reference, reencode or none now "
            "(true was reencode, false none)"
        )


def parse_params(data: dict[str, Any] | None, where: str = "params.yaml") -> Params:
    """Validate a params document strictly: types as written (``rho: true`` is not 1.0, ``episodes: "5"``
    is not 5), unknown keys rejected, each error naming the dotted key."""
    data = {k: v for k, v in (data or {}).items() if v is not None}  # an empty section: its defaults
    _moved_keys(data, where)
    try:
        doc = json.dumps(data)
    except (TypeError, ValueError) as exc:
        raise ParamsError(
            f"{where}: a value is not plain data (numbers, strings, lists, mappings): {exc}"
        ) from exc
    try:
        return Params.model_validate_json(doc, strict=True)
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(
                str(p) for p in err["loc"] if not str(p).startswith(("function-", "json-or-python"))
            )
            lines.append(f"  {key}: {err['msg']} (got {err.get('input')!r})")
        raise ParamsError(f"{where}: invalid parameters\n" + "\n".join(lines)) from None


MAX_YAML_NODES = 100_000
"""The most nodes a YAML document may expand to through its aliases (``*a``): a 300-byte alias bomb
expands to billions, which took 9 s and printed a 28 MB error before this limit."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, refusing a mapping that repeats a key (YAML itself keeps the last one) and a
    document whose aliases expand it beyond :data:`MAX_YAML_NODES` nodes (an alias bomb)."""

    def compose_document(self) -> Any:
        node = super().compose_document()
        sizes: dict[int, int] = {}

        def expanded(n: yaml.Node, depth: int) -> int:
            if id(n) in sizes:
                return sizes[id(n)]
            if depth > 200:
                raise yaml.composer.ComposerError(None, None, "nested deeper than 200 levels", n.start_mark)
            sizes[id(n)] = MAX_YAML_NODES + 1  # a recursive alias counts as too big
            total = 1
            if isinstance(n, yaml.MappingNode):
                for k, v in n.value:
                    total += expanded(k, depth + 1) + expanded(v, depth + 1)
            elif isinstance(n, yaml.SequenceNode):
                for c in n.value:
                    total += expanded(c, depth + 1)
            sizes[id(n)] = total
            if total > MAX_YAML_NODES:
                raise yaml.composer.ComposerError(
                    None,
                    None,
                    f"its aliases expand it beyond {MAX_YAML_NODES:,} nodes (an alias bomb?)",
                    n.start_mark,
                )
            return total

        if node is not None:
            expanded(node, 0)
        return node


def _mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None,
                None,
                f"duplicate key {key!r} (first on line {seen[key] + 1})",
                key_node.start_mark,
            )
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _mapping)
YamlLoader = _UniqueKeyLoader
"""The loader every YAML reader of the project uses (params, overrides, keyframe files)."""


def read_yaml(path: Path) -> Any:
    """A YAML file as plain data; non-UTF-8 text, binary files and duplicate keys are :class:`ParamsError`."""
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found")
    raw = path.read_bytes()
    if b"\0" in raw:
        raise ParamsError(f"{path}: a binary file, not YAML text")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParamsError(
            f"{path}: not UTF-8 text (byte {exc.start}: {raw[exc.start : exc.start + 1]!r})"
        ) from None
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML ({' '.join(str(exc).split())})") from None


def _default_mapping(path: Sequence[str]) -> dict[str, Any]:
    """The default value at ``path`` (``["compile", "factors"]``) when it is a mapping, else ``{}``: an
    override ``--compile.factors.casual=3`` changes one factor and keeps the others."""
    node: Any = Params().model_dump(mode="json")
    for part in path:
        node = node.get(part) if isinstance(node, dict) else None
    return dict(node) if isinstance(node, dict) else {}


def apply_overrides(data: dict[str, Any], overrides: Sequence[str], where: str = "--") -> dict[str, Any]:
    """``["propagate.rho=0.1", "compile.factors.casual=3"]`` merged into a params document.

    Values are read as YAML scalars or flow collections (``0.1``, ``auto``, ``[1, 2]``, ``null``), the
    same way a value in ``params.yaml`` is, then validated with the rest.
    """
    out = json.loads(json.dumps(data or {}))
    for item in overrides:
        text = item[2:] if item.startswith("--") else item
        key, sep, value = text.partition("=")
        parts = key.split(".")
        if not sep or not key or any(not p for p in parts) or len(parts) < 2:
            raise ParamsError(
                f"{where}{text}: expected --SECTION.KEY=VALUE, e.g. --propagate.rho=0.1 or "
                "--compile.factors.casual=3"
            )
        try:
            parsed = yaml.load(value, Loader=_UniqueKeyLoader) if value.strip() else None
        except yaml.YAMLError as exc:
            raise ParamsError(
                f"{where}{text}: the value is not valid YAML ({' '.join(str(exc).split())})"
            ) from None
        node = out
        for depth, part in enumerate(parts[:-1]):
            if depth and part not in node:  # a mapping key (compile.factors): merge into its default
                node[part] = _default_mapping(parts[: depth + 1])
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ParamsError(f"{where}{text}: {part} is a value, not a section")
            node = child
        node[parts[-1]] = parsed
    return out


def load_params(path: Path | None, overrides: Sequence[str] = ()) -> Params:
    """Parse ``params.yaml`` (or the defaults when ``path`` is None), then ``--section.key=value`` overrides."""
    data: Any = {}
    where = "defaults" if path is None else str(path)
    if path is not None:
        data = read_yaml(Path(path))
        if data is not None and not isinstance(data, dict):
            raise ParamsError(f"{path}: expected a mapping of stage sections, got {type(data).__name__}")
    if overrides:
        data = apply_overrides(data or {}, overrides)
        where = f"{where} with {' '.join(overrides)}"
    return parse_params(data, where)
