"""``compile``: replicate-before-downsample, geometric consistency and the camera/video policy."""

from __future__ import annotations

import re
from typing import Literal

from pydantic import Field, field_validator

from tasks.params.base import MAX_FRAMES, _Section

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


class CompileParams(_Section):
    """compile stage: replicate-before-downsample and geometric consistency (paper §C)."""

    factors: dict[Literal["casual", "precision"], int] = {"precision": 2, "casual": 4}  # noqa: RUF012 (a pydantic field)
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
    reached_lag: int = Field(2, ge=0, le=MAX_FRAMES)
    """``k`` of ``reached`` / ``lead``: 2 frames, the controller lag measured on both simulated ALOHA tasks
    (``|state[t + k] - action[t]|`` is smallest at ``k = 2``, ``benchmarks/results/replay``)."""
    contact_factor: int | None = Field(None, ge=1)
    """Graded speed inside precision (:mod:`tasks.compile.contact`): precision frames in the last
    ``contact_distance`` metres of a precision span's tool-point path, or within ``contact_window`` frames
    of a gripper event, get this factor; ``None``: off. Needs tool positions: a simulated sample's
    ``sim/oracle.parquet`` or the relations stage's gripper centers (``contact_source``)."""
    contact_source: Literal["auto", "oracle", "relations"] = "auto"
    """Where the grippers' tool-point paths come from: ``oracle``, the simulator's tool points
    (``sim/oracle.parquet``); ``relations``, the relations input's gripper ``center_3d`` (one camera per
    episode, short gaps filled; unknown frames are never contact frames by distance); ``auto``: the oracle
    when the dataset has one, else the relations. ``compile.json`` records the source used."""
    contact_max_gap: int = Field(5, ge=0, le=MAX_FRAMES)
    """``contact_source: relations``: gaps of at most this many frames without a gripper center, between
    two frames with one, are filled by linear interpolation; longer gaps stay unknown."""
    contact_distance: float = Field(0.04, ge=0.0)
    """Metres of tool-point path left in a precision span below which frames are contact frames. 0.04:
    insertion replays 32/32 at 1.82x with contact frames at 1x (0.02: 22/32 at 1.97x; see
    ``benchmarks/results/replay``)."""
    contact_window: int = Field(5, ge=0, le=MAX_FRAMES)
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
