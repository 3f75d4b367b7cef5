"""Stage manifests: the small record every stage leaves beside its outputs (``OUT/manifest.json``).

A manifest names the stage, the files it wrote with their content hashes and row counts, the exact
parameters it used, a hash of the stage's code, the backend and model identifiers, and the hashes of
its inputs. Flows pass manifests (never tables) between tasks, and ``espada lineage`` follows the
``inputs`` of manifests back to the raw dataset.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import pyarrow.parquet as pq
from pydantic import BaseModel

from tasks.schemas import atomic_path

MANIFEST = "manifest.json"


def file_sha256(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def tree_sha256(path: Path) -> str:
    """Content hash of a file, or of a folder (relative paths and file hashes, sorted)."""
    path = Path(path)
    if path.is_file():
        return file_sha256(path)
    h = hashlib.sha256()
    for f in sorted(
        p for p in path.rglob("*") if p.is_file() and p.name != MANIFEST and not p.name.startswith(".")
    ):
        h.update(str(f.relative_to(path)).encode())
        h.update(file_sha256(f).encode())
    return h.hexdigest()


def code_sha256(*modules: ModuleType | str | Path) -> str:
    """Hash of the source of the given modules or files (a stage's code version)."""
    h = hashlib.sha256()
    for m in modules:
        src = Path(m.__file__ or "") if isinstance(m, ModuleType) else Path(m)
        files = sorted(src.rglob("*.py")) if src.is_dir() else [src]
        for f in files:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def git_commit(cwd: Path | None = None) -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=cwd or Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


@dataclass(frozen=True)
class OutputFile:
    path: str
    """Path relative to the stage's output folder."""
    sha256: str
    rows: int | None = None


@dataclass(frozen=True)
class InputRef:
    name: str
    path: str
    sha256: str


@dataclass
class StageManifest:
    stage: str
    out_dir: str
    outputs: list[OutputFile]
    params: dict[str, Any]
    code_sha256: str
    inputs: list[InputRef] = field(default_factory=list)
    backend: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    git_commit: str | None = None
    started: float = 0.0
    finished: float = 0.0

    @property
    def sha256(self) -> str:
        """One hash over all outputs (what a downstream stage records as its input hash)."""
        h = hashlib.sha256()
        for o in sorted(self.outputs, key=lambda o: o.path):
            h.update(o.path.encode())
            h.update(o.sha256.encode())
        return h.hexdigest()

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["sha256"] = self.sha256
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> StageManifest:
        d = dict(d)
        d.pop("sha256", None)
        d["outputs"] = [OutputFile(**o) for o in d.get("outputs", [])]
        d["inputs"] = [InputRef(**i) for i in d.get("inputs", [])]
        return cls(**d)


def params_dict(section: BaseModel | Mapping[str, Any] | None) -> dict[str, Any]:
    if section is None:
        return {}
    if isinstance(section, BaseModel):
        return section.model_dump(mode="json")
    return dict(section)


def describe_outputs(out_dir: Path, files: Iterable[Path]) -> list[OutputFile]:
    out = []
    for f in files:
        f = Path(f)
        rows = pq.read_metadata(f).num_rows if f.suffix == ".parquet" and f.is_file() else None
        sha = tree_sha256(f)
        out.append(OutputFile(str(f.relative_to(out_dir)), sha, rows))
    return out


def input_ref(name: str, path: Path) -> InputRef:
    """Reference an upstream artefact: its manifest hash when it has one, else its content hash."""
    path = Path(path)
    man = (path if path.is_dir() else path.parent) / MANIFEST
    sha = read_manifest(path).sha256 if path.is_dir() and man.is_file() else tree_sha256(path)
    return InputRef(name, str(path), sha)


def write_manifest(
    out_dir: Path,
    stage: str,
    files: Iterable[Path],
    params: BaseModel | Mapping[str, Any] | None,
    code: str,
    inputs: Iterable[InputRef] = (),
    backend: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
    started: float | None = None,
    publish_as: Path | None = None,
) -> StageManifest:
    """Describe ``files`` (inside ``out_dir``) and write ``out_dir/manifest.json`` atomically.

    ``publish_as``: the folder ``out_dir`` will be renamed to (a stage building its outputs in a
    temporary folder records where they are published, not where they were built).
    """
    out_dir = Path(out_dir)
    man = StageManifest(
        stage=stage,
        out_dir=str(publish_as if publish_as is not None else out_dir),
        outputs=describe_outputs(out_dir, files),
        params=params_dict(params),
        code_sha256=code,
        inputs=list(inputs),
        backend=dict(backend or {}),
        metrics=dict(metrics or {}),
        git_commit=git_commit(),
        started=started if started is not None else time.time(),
        finished=time.time(),
    )
    with atomic_path(out_dir / MANIFEST) as tmp:
        tmp.write_text(json.dumps(man.to_json(), indent=2, sort_keys=True))
    return man


def read_manifest(out_dir: Path) -> StageManifest:
    path = Path(out_dir) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no stage manifest; was this folder written by an espada stage?")
    return StageManifest.from_json(json.loads(path.read_text()))
