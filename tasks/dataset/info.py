"""A LeRobot dataset's metadata, as read from ``meta/info.json``: features, cameras, fps, episodes.

:func:`load_info` validates ``meta/info.json`` (v2.0, v2.1 and v3.0) into a :class:`DatasetInfo`;
:class:`EpisodeMeta` and :class:`VideoRef` describe one episode and one of its videos, :class:`Episode` its
numeric columns once read (:class:`tasks.dataset.reader.DatasetReader` reads them).

    info = load_info(Path("~/datasets/g1_pick_bottle").expanduser())
    info.fps, info.cameras, info.dim("action")
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tasks.errors import EspadaError

SUPPORTED_VERSIONS = ("v2.0", "v2.1", "v3.0")
STATE = "observation.state"
ACTION = "action"
ENV_STATE = "observation.environment_state"
VELOCITY = "observation.velocity"
NUMERIC_COLUMNS = (ACTION, STATE, ENV_STATE, VELOCITY)


class DatasetError(EspadaError, ValueError):
    """The dataset on disk is not what its metadata says; the message names path, episode and column."""


class MissingVideoWarning(UserWarning):
    """A video listed in ``meta/info.json`` is absent on disk."""


@dataclass(frozen=True)
class Feature:
    name: str
    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None


@dataclass(frozen=True)
class VideoRef:
    camera: str
    path: Path
    from_timestamp: float = 0.0
    to_timestamp: float | None = None

    @property
    def exists(self) -> bool:
        return self.path.is_file()


@dataclass(frozen=True)
class EpisodeMeta:
    episode_index: int
    length: int
    tasks: tuple[str, ...]
    data_file: Path
    dataset_from_index: int | None = None
    """First global ``index`` of the episode (v3.0); ``None`` when the file holds this episode alone."""
    dataset_to_index: int | None = None
    videos: dict[str, VideoRef] = field(default_factory=dict)

    @property
    def missing_videos(self) -> list[str]:
        return [cam for cam, ref in self.videos.items() if not ref.exists]


@dataclass(frozen=True)
class DatasetInfo:
    root: Path
    codebase_version: str
    fps: float
    robot_type: str | None
    total_episodes: int
    total_frames: int
    features: dict[str, Feature]
    data_path: str
    video_path: str | None

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(k for k, f in self.features.items() if f.dtype in ("video", "image"))

    @property
    def video_cameras(self) -> tuple[str, ...]:
        return tuple(k for k, f in self.features.items() if f.dtype == "video")

    def dim(self, name: str) -> int:
        return int(np.prod(self.features[name].shape))

    def names(self, name: str) -> tuple[str, ...] | None:
        return self.features[name].names if name in self.features else None


@dataclass
class Episode:
    """One episode's numeric columns as numpy arrays (rows in ``frame_index`` order)."""

    meta: EpisodeMeta
    fps: float
    frame_index: np.ndarray
    timestamp: np.ndarray
    action: np.ndarray
    state: np.ndarray
    env_state: np.ndarray | None = None
    velocity: np.ndarray | None = None

    @property
    def index(self) -> int:
        return self.meta.episode_index

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])


def _flat_names(raw: Any) -> tuple[str, ...] | None:
    if raw is None:
        return None
    if isinstance(raw, dict):  # {"motors": [...]} style
        vals = next(iter(raw.values()), None)
        return _flat_names(vals)
    if isinstance(raw, list):
        out: list[str] = []
        for item in raw:
            if isinstance(item, list):
                out.extend(str(x) for x in item)
            else:
                out.append(str(item))
        return tuple(out)
    return None


def load_info(root: Path) -> DatasetInfo:
    """Parse and check ``meta/info.json``."""
    root = Path(root)
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise DatasetError(f"{path}: missing; expected a LeRobot dataset root containing meta/info.json")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from exc
    except UnicodeDecodeError as exc:
        raise DatasetError(
            f"{path}: not valid JSON (not UTF-8 text: byte {exc.start} is {exc.object[exc.start : exc.start + 1]!r})"
        ) from None
    if not isinstance(raw, dict):
        raise DatasetError(
            f"{path}: expected a JSON object with codebase_version, fps and features, got {type(raw).__name__}"
        )
    version = raw.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise DatasetError(
            f"{path}: codebase_version {version!r} is not supported; expected one of {SUPPORTED_VERSIONS}"
        )
    for key in ("fps", "features", "data_path"):
        if key not in raw:
            raise DatasetError(f"{path}: missing key {key!r}")
    fps = raw["fps"]
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or fps <= 0:
        raise DatasetError(
            f"{path}: key 'fps' is {fps!r}; expected a positive finite number of frames per second"
        )
    if not isinstance(raw["features"], dict):
        raise DatasetError(
            f"{path}: key 'features' is a {type(raw['features']).__name__}; expected a mapping"
        )
    features = {}
    for name, spec in raw["features"].items():
        if not isinstance(spec, dict):
            raise DatasetError(
                f"{path}: feature {name!r} is {spec!r}; expected a mapping with 'dtype' and 'shape'"
            )
        dtype = spec.get("dtype")
        shape = spec.get("shape")
        if dtype is None or shape is None:
            raise DatasetError(f"{path}: feature {name!r} needs 'dtype' and 'shape'")
        if (
            not isinstance(shape, list | tuple)
            or not shape
            or any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in shape)
        ):
            raise DatasetError(
                f"{path}: feature {name!r} has shape {shape!r}; expected a list of positive integers, e.g. [26]"
            )
        names = _flat_names(spec.get("names")) if dtype not in ("video", "image") else None
        features[name] = Feature(name, str(dtype), tuple(int(s) for s in shape), names)
    for needed in (ACTION, STATE):
        if needed not in features:
            raise DatasetError(f"{path}: feature {needed!r} is required by ESPADA and is not declared")
    return DatasetInfo(
        root=root,
        codebase_version=version,
        fps=float(fps),
        robot_type=raw.get("robot_type"),
        total_episodes=int(raw.get("total_episodes", 0)),
        total_frames=int(raw.get("total_frames", 0)),
        features=features,
        data_path=raw["data_path"],
        video_path=raw.get("video_path"),
    )


def gripper_dims(info: DatasetInfo, explicit: Sequence[int] | None = None) -> tuple[int, ...]:
    """Action dimensions that command grippers / hands.

    ``explicit`` (from ``params.yaml``) wins and is range-checked. Otherwise the action's feature names
    are searched for gripper or hand joints (``*gripper*``; G1 Inspire hands: names containing ``Hand``
    or finger names).
    """
    dim = info.dim(ACTION)
    if explicit is not None:
        bad = [d for d in explicit if not 0 <= d < dim]
        if bad:
            raise DatasetError(
                f"{info.root}: gripper dimension(s) {bad} out of range; column 'action' has {dim} dims"
            )
        return tuple(explicit)
    names = info.names(ACTION) or ()
    keys = ("gripper", "hand", "finger", "thumb", "index", "middle", "ring", "pinky", "little")
    found = tuple(i for i, n in enumerate(names) if any(k in n.lower() for k in keys))
    if not found:
        raise DatasetError(
            f"{info.root}: cannot tell which 'action' dimensions are grippers from the feature names "
            f"{list(names)[:8]}...; set gripper.dims in params.yaml"
        )
    return found
