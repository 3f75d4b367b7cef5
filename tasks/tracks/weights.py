"""Where model weights come from: a local folder named in ``params.yaml`` or by an environment variable.

    path = resolve_weights("sam2", params.grounded_sam2.segmenter)   # Path, or WeightsError
    model_identity(path)                                               # what the manifest records

Nothing is ever downloaded: every loader passes ``local_files_only=True`` (and the test suite runs with
``HF_HUB_OFFLINE=1``). A folder is usable when it holds a ``config.json``; stages resolve every folder they
need before any work, so a missing one fails at once with a message naming the key and the variable.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tasks.errors import EspadaError


class WeightsError(EspadaError, FileNotFoundError):
    """A model folder is not configured or not usable; the message names the params key and the env var."""


@dataclass(frozen=True)
class ModelSpec:
    name: str
    param: str
    """``params.yaml`` key that names the folder."""
    env: str
    """Environment variable consulted when the key is unset."""
    kind: str
    """What the folder must hold (for messages)."""


MODELS: dict[str, ModelSpec] = {
    "grounding_dino": ModelSpec(
        "grounding_dino",
        "tracks.grounded_sam2.detector",
        "ESPADA_GROUNDING_DINO",
        "GroundingDinoForObjectDetection + processor (e.g. IDEA-Research/grounding-dino-base)",
    ),
    "sam2": ModelSpec(
        "sam2",
        "tracks.grounded_sam2.segmenter",
        "ESPADA_SAM2",
        "Sam2VideoModel + Sam2VideoProcessor (e.g. facebook/sam2.1-hiera-large)",
    ),
    "depth": ModelSpec(
        "depth",
        "tracks.depth.model",
        "ESPADA_DEPTH",
        "DepthAnythingForDepthEstimation + image processor (e.g. depth-anything/Depth-Anything-V2-Small-hf)",
    ),
    "vlm": ModelSpec(
        "vlm",
        "seed_labels.vlm.model",
        "ESPADA_VLM",
        "InternVLForConditionalGeneration + processor (e.g. OpenGVLab/InternVL3_5-8B-HF)",
    ),
}


def configured_path(name: str, configured: str | None) -> tuple[str | None, str]:
    """The folder named for model ``name`` and where the name came from (``params``, ``env`` or ``unset``)."""
    spec = MODELS[name]
    if configured:
        return configured, "params"
    env = os.environ.get(spec.env)
    if env:
        return env, "env"
    return None, "unset"


def resolve_weights(name: str, configured: str | None) -> Path:
    """The local folder of model ``name``: ``configured`` (params.yaml) else its env var; checked to exist."""
    spec = MODELS[name]
    raw, origin = configured_path(name, configured)
    if raw is None:
        raise WeightsError(
            f"{name} weights: no local folder configured; set {spec.param} in params.yaml or the environment "
            f"variable {spec.env} to a folder holding {spec.kind} (weights are never downloaded)"
        )
    path = Path(raw).expanduser()
    where = f"{spec.param}" if origin == "params" else f"${spec.env}"
    if not path.is_dir():
        raise WeightsError(f"{name} weights: {path} (from {where}) is not a folder; expected {spec.kind}")
    if not (path / "config.json").is_file():
        raise WeightsError(
            f"{name} weights: {path} (from {where}) has no config.json; expected a saved {spec.kind} "
            "(save_pretrained output or a hub snapshot folder)"
        )
    return path


def weights_status(name: str, configured: str | None) -> tuple[bool, str]:
    """``(usable, why)`` for ``espada doctor``: never raises."""
    try:
        path = resolve_weights(name, configured)
    except WeightsError as exc:
        return False, str(exc)
    return True, f"{path}"


def model_identity(path: Path) -> dict[str, Any]:
    """What a manifest records of a model folder: its path, architecture and a hash of its config and file
    listing (names and sizes; hashing gigabytes of weights on every run would cost more than it tells)."""
    import json

    path = Path(path)
    h = hashlib.sha256()
    cfg_text = (path / "config.json").read_text()
    h.update(cfg_text.encode())
    for f in sorted(p for p in path.rglob("*") if p.is_file()):
        h.update(f"{f.relative_to(path)}:{f.stat().st_size}".encode())
    try:
        arch = json.loads(cfg_text).get("architectures")
    except json.JSONDecodeError:
        arch = None
    return {"path": str(path), "architectures": arch, "sha256": h.hexdigest()}


def pick_device(device: Literal["auto", "cpu", "cuda"]) -> str:
    """``auto``: CUDA when available; ``cuda`` without a GPU is an error naming the setting."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device: cuda was requested (params.yaml) but torch sees no CUDA device")
    return device


def torch_dtype(name: str) -> Any:
    import torch

    return {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}[name]
