"""Stage manifests: the small record every stage leaves in its output folder (``OUT/manifest.json``).

A manifest is a function of the stage's inputs, parameters and code only, so two runs of the same
pipeline on the same inputs, on two machines, in clones at different paths, write byte-identical
manifests (and DVC sees byte-identical output folders). It holds:

* ``stage``, ``fingerprint`` (the hash a stage is up to date by: code + params + input hashes + episode
  subset; see :func:`fingerprint`), ``code`` (hash of the stage's import closure),
* ``params``: every section the stage read, as in effect,
* ``inputs``: name, path relative to the project root, the sub-paths read, and their content hash,
* ``outputs``: files with content hashes and row counts, and ``sha256``: the folder's content hash
  (what a downstream stage records as its input),
* ``backend`` and ``metrics``: deterministic facts about what ran and what came out.

Wall times, dates, host names, pids, absolute paths and the git commit go to the run record beside
the data folder (``DATA/.runs/``, see :mod:`tasks.contract`), never into the manifest.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tasks.errors import EspadaError
from tasks.hashing import MANIFEST


class ManifestError(EspadaError, ValueError):
    """A ``manifest.json`` is missing, unreadable or not a stage manifest; the message names the file."""


@dataclass(frozen=True)
class OutputFile:
    path: str
    """Path relative to the stage's output folder (POSIX)."""
    sha256: str
    rows: int | None = None


@dataclass(frozen=True)
class InputRef:
    name: str
    path: str
    """Relative to the project root (POSIX; may start with ``..`` for a dataset outside it)."""
    sha256: str
    """Content hash of ``parts`` of ``path`` (the whole of it when ``parts`` is empty)."""
    parts: tuple[str, ...] = ()
    origin: dict[str, str] = field(default_factory=dict)
    """Where a dataset came from when it was named by hub repo id: ``repo_id``, ``revision``."""


@dataclass
class StageManifest:
    stage: str
    fingerprint: str
    code: str
    params: dict[str, Any]
    inputs: list[InputRef]
    outputs: list[OutputFile]
    sha256: str
    """Content hash of the output folder (all files but this manifest)."""
    episodes: list[int] | None = None
    backend: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def dumps(self) -> str:
        """The file's text: sorted keys, fixed indentation, a trailing newline (byte-reproducible)."""
        return json.dumps(self.to_json(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, d: Mapping[str, Any], where: str = MANIFEST) -> StageManifest:
        try:
            doc = dict(d)
            doc["outputs"] = [OutputFile(**o) for o in doc.get("outputs", [])]
            doc["inputs"] = [
                InputRef(**{**i, "parts": tuple(i.get("parts", ()))}) for i in doc.get("inputs", [])
            ]
            return cls(**doc)
        except (TypeError, KeyError) as exc:
            raise ManifestError(f"{where}: not a stage manifest of this espada version ({exc})") from None

    def output(self, path: str) -> OutputFile:
        for o in self.outputs:
            if o.path == path:
                return o
        raise KeyError(path)


def fingerprint(
    stage: str,
    code: str,
    params: Mapping[str, Any],
    inputs: list[InputRef],
    episodes: list[int] | None,
) -> str:
    """What a stage's result is a function of. Paths are left out on purpose: the same contents at
    another path (another clone, a ``dvc pull``) are the same input."""
    doc = {
        "stage": stage,
        "code": code,
        "params": params,
        "inputs": sorted((i.name, i.sha256, list(i.parts)) for i in inputs),
        "episodes": episodes,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def read_manifest(folder: Path) -> StageManifest:
    """The manifest of a stage folder; :class:`ManifestError` naming the file when it is absent or corrupt."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise ManifestError(f"{path}: no stage manifest; was this folder written by an espada stage?")
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ManifestError(f"{path}: corrupt stage manifest ({exc})") from None
    if not isinstance(doc, dict) or "stage" not in doc:
        raise ManifestError(f"{path}: not a stage manifest (no 'stage' key)")
    return StageManifest.from_json(doc, str(path))


def manifest_stage(folder: Path) -> str | None:
    """The stage that wrote ``folder`` (from its manifest), or ``None`` if it has no readable one."""
    try:
        return read_manifest(folder).stage
    except ManifestError:
        return None


def params_dict(section: Any) -> dict[str, Any]:
    """A params section (pydantic model) or mapping as plain JSON-able data."""
    if section is None:
        return {}
    if hasattr(section, "model_dump"):
        return dict(section.model_dump(mode="json"))
    return dict(section)
