"""``tracks``: open-vocabulary detection, segmentation tracking and depth (perception)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from tasks.params.base import MAX_FRAMES, _Section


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
    window: int = Field(5, ge=1, le=MAX_FRAMES)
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
