"""User keyframes: boxes or point groups per entity at chosen frames (paper §A, interactive keyframe seeding).

``tracks.keyframes`` names a YAML or JSON file holding a list of records (or ``{"keyframes": [...]}``)::

    - episode: 1
      frame: 0
      entity: bottle
      box: [412, 250, 468, 352]           # x0, y0, x1, y1 in pixels of the original frame
    - episode: 1
      frame: 180
      entity: left_gripper
      camera: observation.images.cam_high  # optional; default: every tracked camera
      points: [[300, 200], [310, 230]]
      labels: [1, 1]                       # optional; 1 foreground (default), 0 background

At its frame a keyframe overrides the tracker for that entity: it is associated by IoU with the live
tracks (:func:`tasks.tracks.association.plan_keyframe`) and refines, relabels or reinitialises one.

    keyframes = load_keyframes(path, entities=["left_gripper", "bottle"])
    keyframes.at(episode=1, camera="observation.images.cam_high")   # {frame: [Keyframe, ...]}
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tasks.errors import InputError, MissingInputError
from tasks.params import YamlLoader


class Keyframe(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    episode: int = Field(ge=0)
    frame: int = Field(ge=0)
    entity: str
    camera: str | None = None
    box: tuple[float, float, float, float] | None = None
    points: tuple[tuple[float, float], ...] | None = None
    labels: tuple[int, ...] | None = None

    @model_validator(mode="after")
    def _one_prompt(self) -> Keyframe:
        if (self.box is None) == (self.points is None):
            raise InputError("give exactly one of 'box' or 'points'")
        if self.box is not None:
            x0, y0, x1, y1 = self.box
            if not (x1 > x0 and y1 > y0):
                raise InputError(f"box {list(self.box)} must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0")
        if self.points is not None:
            if not self.points:
                raise InputError("'points' is empty")
            if self.labels is not None and len(self.labels) != len(self.points):
                raise InputError(f"{len(self.labels)} labels for {len(self.points)} points")
            if self.labels is not None and not set(self.labels) <= {0, 1}:
                raise InputError(f"labels must be 0 (background) or 1 (foreground), got {list(self.labels)}")
            if self.labels is not None and 1 not in self.labels:
                raise InputError("at least one point must be foreground (label 1)")
        elif self.labels is not None:
            raise InputError("'labels' goes with 'points'")
        return self

    @property
    def point_labels(self) -> tuple[int, ...]:
        assert self.points is not None
        return self.labels if self.labels is not None else (1,) * len(self.points)


class Keyframes:
    """Keyframes indexed by episode, camera and frame."""

    def __init__(self, items: list[Keyframe], source: str = "") -> None:
        self.items = items
        self.source = source

    def __len__(self) -> int:
        return len(self.items)

    def at(self, episode: int, camera: str) -> dict[int, list[Keyframe]]:
        from tasks.dataset.cameras import camera_matches

        out: dict[int, list[Keyframe]] = defaultdict(list)
        for k in self.items:
            if k.episode == episode and (k.camera is None or camera_matches(camera, k.camera)):
                out[k.frame].append(k)
        return dict(out)


def load_keyframes(path: str | Path | None, entities: list[str]) -> Keyframes:
    """Parse and check a keyframe file; entities must be declared in ``tracks.entities``."""
    if path is None:
        return Keyframes([])
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: keyframe file (tracks.keyframes in params.yaml) not found")
    text = path.read_text()
    try:
        raw: Any = json.loads(text) if path.suffix.lower() == ".json" else yaml.load(text, Loader=YamlLoader)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise InputError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} ({exc})") from exc
    if isinstance(raw, dict) and "keyframes" in raw:
        raw = raw["keyframes"]
    if raw is None:
        raw = []
    if not isinstance(raw, list):
        raise InputError(
            f"{path}: expected a list of keyframes (or {{keyframes: [...]}}), got {type(raw).__name__}"
        )
    items = []
    for i, rec in enumerate(raw):
        try:
            k = Keyframe.model_validate(rec)
        except ValidationError as exc:
            msgs = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'record'}: {e['msg']}" for e in exc.errors())
            raise InputError(f"{path}: keyframe {i}: {msgs}") from None
        if k.entity not in entities:
            raise InputError(
                f"{path}: keyframe {i}: entity {k.entity!r} is not one of tracks.entities {entities}"
            )
        items.append(k)
    seen: dict[tuple[int, str | None, int, str], int] = {}
    for i, k in enumerate(items):
        key = (k.episode, k.camera, k.frame, k.entity)
        if key in seen:
            raise InputError(
                f"{path}: keyframes {seen[key]} and {i} both set entity {k.entity!r} at episode {k.episode}, "
                f"frame {k.frame}"
            )
        seen[key] = i
    return Keyframes(items, str(path))
