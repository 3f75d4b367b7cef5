"""Typed ``params.yaml``: one frozen pydantic model per stage section, parsed once at the entry point.

``load_params(path)`` rejects unknown keys, wrong types and out-of-range values before any stage
runs, naming the offending key (``propagate.rho: ...``). Each stage receives only its own section, and
``dvc.yaml`` lists only that section's keys as the stage's params.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SampleParams(_Section):
    """``espada sample aloha``: simulated scripted demonstrations (the default data set)."""

    task: Literal["transfer_cube", "insertion"] = "transfer_cube"
    episodes: int = Field(50, ge=1, le=100_000)
    seed: int = 0
    jitter: float = Field(0.3, ge=0.0, lt=1.0)
    render: Literal["none", "top"] = "none"


class EntityPrompt(_Section):
    """An entity to track: its label in the tables and its text prompt for open-vocabulary detection."""

    name: str
    prompt: str
    role: Literal["gripper", "object"]


class TracksParams(_Section):
    """tracks stage: which perception backend produces per-frame masks, and for which entities."""

    backend: Literal["oracle", "grounded_sam2"] = "oracle"
    entities: tuple[EntityPrompt, ...] = (
        EntityPrompt(name="left_gripper", prompt="left robot gripper", role="gripper"),
        EntityPrompt(name="right_gripper", prompt="right robot gripper", role="gripper"),
        EntityPrompt(name="cube", prompt="red cube", role="object"),
    )
    cameras: tuple[str, ...] = ("observation.images.top",)
    keyframes: str | None = None
    """Optional YAML/JSON file of user boxes or points at chosen frames (seeding and correction)."""


class RelationsParams(_Section):
    """relations stage: back-projection (paper Eq. 1) and gripper–object distances (Eq. 2)."""

    source: Literal["camera", "world"] = "world"
    """``camera``: back-project tracked centroids with depth; ``world``: simulator 3D positions."""
    z_scale: float = Field(1.0, gt=0.0)
    preferred_cameras: tuple[str, ...] = ("observation.images.top", "observation.images.cam_high")
    intrinsics: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]] | None = None
    """Camera matrix K; when absent it comes from ``sim/cameras.json`` or the dataset."""


class RulesParams(_Section):
    """Thresholds of the deterministic segmenter; the paper's policy hints, as numbers."""

    near_contact: float = Field(0.05, gt=0.0)
    """Gripper–object distance (scene units, metres in simulation) below which a gripper is 'near'."""
    near_relative: float = Field(0.15, gt=0.0, le=1.0)
    """Scale-free alternative: 'near' below this fraction of the episode's distance range."""
    l_min: int = Field(8, ge=1)
    g_min: int = Field(5, ge=0)
    hysteresis: int = Field(3, ge=1)
    l_micro: int = Field(6, ge=0)
    max_segments: int = Field(4, ge=2)
    smoothing: int = Field(5, ge=1)


class SeedLabelsParams(_Section):
    """seed_labels stage: segment one episode into casual / precision spans."""

    backend: Literal["rules", "llm"] = "rules"
    seed_episode: int = Field(0, ge=0)
    rules: RulesParams = RulesParams()
    llm_fallback: Literal["fail", "rules"] = "rules"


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


class PropagateParams(_Section):
    """propagate stage: banded DTW label transfer from seed episode(s) (paper §B)."""

    rho: float | Literal["auto"] = 0.08
    snap_window: int = Field(12, ge=0)
    snap_pool: int = Field(5, ge=1)
    features: tuple[Literal["action", "kinematics", "norms", "angles"], ...] = (
        "action",
        "kinematics",
        "norms",
        "angles",
    )
    seed_episodes: tuple[int, ...] = (0,)
    workers: int = Field(2, ge=1)
    gripper: GripperParams = GripperParams()

    @field_validator("rho")
    @classmethod
    def _rho_range(cls, v: float | str) -> float | str:
        if isinstance(v, float) and not 0.0 < v <= 1.0:
            raise ValueError("rho must be in (0, 1] or 'auto' (the paper uses 0.05 to 0.10)")
        return v


class CompileParams(_Section):
    """compile stage: replicate-before-downsample and geometric consistency (paper §C)."""

    factors: dict[Literal["casual", "precision"], int] = {"precision": 2, "casual": 4}
    chunk_size: int = Field(100, ge=1)
    """Original chunk horizon K (ACT's default 100)."""
    write_dataset: bool = True
    video: bool = True

    @field_validator("factors")
    @classmethod
    def _factors(cls, v: dict[str, int]) -> dict[str, int]:
        for label in ("casual", "precision"):
            if label not in v:
                raise ValueError(f"a factor for {label!r} is required")
            if v[label] < 1:
                raise ValueError(f"factor for {label!r} is {v[label]}; factors must be >= 1")
        return v


class Params(_Section):
    """The whole ``params.yaml``."""

    sample: SampleParams = SampleParams()
    tracks: TracksParams = TracksParams()
    relations: RelationsParams = RelationsParams()
    seed_labels: SeedLabelsParams = SeedLabelsParams()
    propagate: PropagateParams = PropagateParams()
    compile: CompileParams = CompileParams()

    @model_validator(mode="before")
    @classmethod
    def _none_sections(cls, data: Any) -> Any:
        if isinstance(data, dict):
            return {k: v for k, v in data.items() if v is not None}
        return data


class ParamsError(ValueError):
    """``params.yaml`` is invalid; the message names the file and the key."""


def parse_params(data: dict[str, Any] | None, where: str = "params.yaml") -> Params:
    try:
        return Params.model_validate(data or {})
    except ValidationError as exc:
        lines = []
        for err in exc.errors():
            key = ".".join(str(p) for p in err["loc"])
            lines.append(f"  {key}: {err['msg']} (got {err.get('input')!r})")
        raise ParamsError(f"{where}: invalid parameters\n" + "\n".join(lines)) from None


def load_params(path: Path | None) -> Params:
    """Parse ``params.yaml`` (or the defaults when ``path`` is None)."""
    if path is None:
        return Params()
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: params file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML ({exc})") from exc
    if data is not None and not isinstance(data, dict):
        raise ParamsError(f"{path}: expected a mapping of stage sections, got {type(data).__name__}")
    return parse_params(data, str(path))
