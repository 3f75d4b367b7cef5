"""``espada lineage PATH``: the chain of stages behind an artefact, back to the raw dataset.

Every stage leaves ``manifest.json`` beside its outputs, naming its inputs with their hashes. Starting
from any stage folder or a file inside one, :func:`lineage` follows ``inputs`` upstream (depth first,
each folder once) and returns the nodes in run order, raw dataset first. A user dataset without a
manifest ends the chain as a ``raw`` node with its content hash.

:func:`verify` recomputes every hash (outputs of each stage; each recorded input against what is
there now) and reports the first artefact, upstream first, that drifted.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasks.manifest import MANIFEST, InputRef, StageManifest, input_ref, read_manifest, tree_sha256


@dataclass
class LineageNode:
    path: Path
    """The stage folder (or the raw dataset / file without a manifest)."""
    manifest: StageManifest | None
    sha256: str
    upstream: list[str] = field(default_factory=list)
    """Paths of the nodes this one read."""

    @property
    def stage(self) -> str:
        return self.manifest.stage if self.manifest else "raw"

    def to_json(self) -> dict[str, Any]:
        m = self.manifest
        doc: dict[str, Any] = {
            "stage": self.stage,
            "path": str(self.path),
            "sha256": self.sha256,
            "upstream": self.upstream,
        }
        if m is not None:
            doc |= {
                "outputs": [{"path": o.path, "sha256": o.sha256, "rows": o.rows} for o in m.outputs],
                "params": m.params,
                "code": {"git_commit": m.git_commit, "code_sha256": m.code_sha256},
                "backend": m.backend,
                "inputs": [{"name": i.name, "path": i.path, "sha256": i.sha256} for i in m.inputs],
                "started": m.started,
                "finished": m.finished,
                "seconds": round(m.finished - m.started, 3),
            }
        return doc


class LineageError(ValueError):
    """The path is not an artefact lineage can start from."""


def owning_folder(path: Path) -> Path | None:
    """The nearest folder at or above ``path`` that holds a stage manifest."""
    path = Path(path).resolve()
    for p in [path, *path.parents] if path.is_dir() else list(path.parents):
        if (p / MANIFEST).is_file():
            return p
    return None


def dataset_root(path: Path) -> Path | None:
    """The LeRobot dataset (folder with ``meta/info.json``) at or above ``path``, if any."""
    path = Path(path).resolve()
    for p in [path, *path.parents] if path.is_dir() else list(path.parents):
        if (p / "meta" / "info.json").is_file():
            return p
    return None


def resolve_recorded(recorded: str, near: Path) -> Path:
    """A path as a manifest recorded it: absolute, or relative to the folder a stage was run from.

    ``dvc repro`` runs stages from the project root with relative paths; try each ancestor of the
    manifest's folder (and the current directory) until the path exists.
    """
    p = Path(recorded)
    if p.is_absolute():
        return p
    for base in [Path(near).resolve(), *Path(near).resolve().parents, Path.cwd()]:
        if (base / p).exists():
            return (base / p).resolve()
    return p


def lineage(path: Path) -> list[LineageNode]:
    """Nodes from the raw dataset to the stage owning ``path``, each folder once, upstream first."""
    path = Path(path)
    if not path.exists():
        raise LineageError(f"{path}: no such file or folder")
    start = owning_folder(path)
    if start is None:
        raise LineageError(f"{path}: not inside a stage output folder (no {MANIFEST} here or above)")
    nodes: dict[Path, LineageNode] = {}
    order: list[LineageNode] = []

    def visit(folder: Path, raw_path: Path | None = None) -> str:
        key = folder if raw_path is None else raw_path
        if key in nodes:
            return str(key)
        if raw_path is not None:
            node = LineageNode(raw_path, None, tree_sha256(raw_path))
            nodes[key] = node
            order.append(node)
            return str(key)
        manifest = read_manifest(folder)
        node = LineageNode(folder, manifest, manifest.sha256)
        nodes[key] = node  # before recursing: a cycle (it cannot happen) would not loop
        for ref in manifest.inputs:
            target = resolve_recorded(ref.path, folder)
            owner = owning_folder(target) if target.exists() else None
            if owner is not None and owner != folder:
                node.upstream.append(visit(owner))
            elif target.exists():
                node.upstream.append(visit(target, raw_path=dataset_root(target) or target))
            else:
                node.upstream.append(str(target))
        order.append(node)
        return str(key)

    visit(start)
    return order


@dataclass(frozen=True)
class Drift:
    artefact: str
    """What drifted: an output file of a stage, or a stage's recorded input."""
    stage: str
    expected: str
    found: str | None

    def __str__(self) -> str:
        found = "missing" if self.found is None else f"sha256 {self.found[:12]}"
        return f"{self.artefact} (stage {self.stage}): recorded sha256 {self.expected[:12]}, now {found}"


def _current_input_sha(ref: InputRef, near: Path) -> str | None:
    target = resolve_recorded(ref.path, near)
    if not target.exists():
        return None
    return input_ref(ref.name, target).sha256


def verify(nodes: Iterable[LineageNode]) -> list[Drift]:
    """Every drift in the chain, upstream first (outputs recomputed from the files, not from caches)."""
    drifts: list[Drift] = []
    for node in nodes:
        m = node.manifest
        if m is None:
            continue
        for o in m.outputs:
            p = node.path / o.path
            found = tree_sha256(p) if p.exists() else None
            if found != o.sha256:
                drifts.append(Drift(str(p), m.stage, o.sha256, found))
        for ref in m.inputs:
            found = _current_input_sha(ref, node.path)
            if found != ref.sha256:
                drifts.append(Drift(f"input {ref.name!r} = {ref.path}", m.stage, ref.sha256, found))
    return drifts
