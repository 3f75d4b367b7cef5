"""``espada lineage PATH``: the chain of stages behind an artefact, back to the raw dataset.

Every stage leaves a deterministic ``manifest.json`` in its output folder naming its inputs (paths
relative to the project root, the parts read, their content hashes) and, beside the data folder, a run
record with when, where and how long (``PARENT/.runs/NAME/<sha>.json``, :mod:`tasks.contract`).
:func:`lineage` follows the manifests' inputs upstream from any stage folder or file inside one and
returns the nodes in run order, raw dataset first, each with its run record when there is one.

:func:`verify` recomputes everything a manifest claims and reports every drift, upstream first:

* an output file or the folder's content no longer hashes to what the manifest records;
* a recorded input no longer hashes to what the stage read (an edited episode file, an upstream
  folder replaced by another run's output);
* the manifest's own fingerprint does not follow from its params, code and inputs (edited params);
* an input that is a stage's output folder has no readable manifest (a deleted or corrupt manifest is
  a drift, never a "raw" input);
* an output's ``rows`` differ from the Parquet file's row count;
* the manifest's ``metrics`` or ``backend`` differ from what the run that wrote it recorded in its run
  record (:func:`unverifiable` names the folders without one, where these two cannot be checked).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasks.contract import project_root, read_run_record, record_path, resolve_recorded
from tasks.errors import EspadaError
from tasks.hashing import MANIFEST, parts_sha256, tree_sha256
from tasks.manifest import InputRef, ManifestError, StageManifest, fingerprint, read_manifest
from tasks.stages import STAGES


@dataclass
class LineageNode:
    path: Path
    """The stage folder (or the raw dataset / file without a manifest)."""
    manifest: StageManifest | None
    sha256: str | None
    upstream: list[str] = field(default_factory=list)
    """Paths of the nodes this one read."""
    run: dict[str, Any] | None = None
    """The run record of the execution that produced this folder (times, host, git commit)."""
    problem: str | None = None
    """Why this node is not what the chain expects (a stage folder without a readable manifest)."""
    kind: str = "raw"
    """What a node without a manifest is: ``raw`` (a dataset or file) or ``labels`` (a person's labels)."""

    @property
    def stage(self) -> str:
        return self.manifest.stage if self.manifest else self.kind

    def to_json(self) -> dict[str, Any]:
        m = self.manifest
        doc: dict[str, Any] = {
            "stage": self.stage,
            "path": str(self.path),
            "sha256": self.sha256,
            "upstream": self.upstream,
        }
        if self.problem:
            doc["problem"] = self.problem
        if m is not None:
            doc |= {
                "fingerprint": m.fingerprint,
                "outputs": [{"path": o.path, "sha256": o.sha256, "rows": o.rows} for o in m.outputs],
                "params": m.params,
                "code": m.code,
                "episodes": m.episodes,
                "backend": m.backend,
                "inputs": [
                    {
                        "name": i.name,
                        "path": i.path,
                        "parts": list(i.parts),
                        "sha256": i.sha256,
                        "origin": i.origin,
                    }
                    for i in m.inputs
                ],
            }
        if self.run is not None:
            doc["run"] = {
                k: self.run.get(k)
                for k in (
                    "started",
                    "finished",
                    "seconds",
                    "host",
                    "user",
                    "git_commit",
                    "command",
                    "out_dir",
                )
            }
        return doc


class LineageError(EspadaError, ValueError):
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


def _expects_manifest(stage: str, ref: InputRef) -> bool:
    """The input is declared as an upstream stage's output (a folder there must have a manifest)."""
    spec = STAGES.get(stage)
    if spec is None:
        return False
    try:
        return spec.input(ref.name).upstream is not None
    except KeyError:
        return False


def lineage(path: Path) -> list[LineageNode]:
    """Nodes from the raw dataset to the stage owning ``path``, each folder once, upstream first."""
    path = Path(path)
    if not path.exists():
        raise LineageError(f"{path}: no such file or folder")
    start = owning_folder(path)
    if start is None:
        raise LineageError(f"{path}: not inside a stage output folder (no {MANIFEST} here or above)")
    from tasks.segments import PERSON_LABELS  # tables and their schemas: imported only when walking

    nodes: dict[Path, LineageNode] = {}
    order: list[LineageNode] = []

    def visit_stage(folder: Path) -> str:
        if folder in nodes:
            return str(folder)
        manifest = read_manifest(folder)
        node = LineageNode(folder, manifest, manifest.sha256, run=read_run_record(folder, manifest.sha256))
        nodes[folder] = node  # before recursing: a cycle (it cannot happen) would not loop
        root = project_root(folder.parent)
        for ref in manifest.inputs:
            target = resolve_recorded(ref.path, root)
            if not target.exists():
                node.upstream.append(str(target))
                continue
            if target.is_dir() and (target / MANIFEST).exists():
                try:
                    node.upstream.append(visit_stage(target))
                    continue
                except ManifestError as exc:
                    node.upstream.append(visit_other(target, str(exc)))
                    continue
            if target.is_dir() and (target / PERSON_LABELS).is_file():
                node.upstream.append(visit_other(target, None, "labels"))  # a person's labels: an input
                continue
            if target.is_dir() and _expects_manifest(manifest.stage, ref):
                node.upstream.append(
                    visit_other(
                        target, f"{target / MANIFEST}: missing; {ref.name!r} should be a stage output"
                    )
                )
                continue
            owner = owning_folder(target)
            if owner is not None and owner != folder and target.is_file():
                node.upstream.append(visit_stage(owner))
            else:
                node.upstream.append(visit_other(dataset_root(target) or target, None))
        order.append(node)
        return str(folder)

    def visit_other(target: Path, problem: str | None, kind: str = "raw") -> str:
        if target not in nodes:
            sha = tree_sha256(target) if problem is None else None
            node = LineageNode(target, None, sha, problem=problem, kind=kind)
            nodes[target] = node
            order.append(node)
        return str(target)

    visit_stage(start)
    return order


def upstream(path: Path, stage: str) -> LineageNode | None:
    """The nearest output of ``stage`` in the lineage of the output at ``path`` (a compile output's
    ``relations`` or ``sample``), or ``None`` when there is none or the lineage cannot be read: the
    viewers and the printed commands use it for what is optional to them."""
    try:
        nodes = lineage(Path(path))
    except (EspadaError, OSError, ValueError):
        return None
    return next((n for n in nodes if n.manifest is not None and n.manifest.stage == stage), None)


@dataclass(frozen=True)
class Drift:
    artefact: str
    """What drifted: an output of a stage, a stage's recorded input, its manifest."""
    stage: str
    expected: str | None
    found: str | None
    detail: str | None = None

    def __str__(self) -> str:
        if self.detail:
            return f"{self.artefact} (stage {self.stage}): {self.detail}"
        found = "missing" if self.found is None else f"sha256 {self.found[:12]}"
        expected = (self.expected or "?")[:12]
        return f"{self.artefact} (stage {self.stage}): recorded sha256 {expected}, now {found}"


def current_input_sha(ref: InputRef, root: Path) -> str | None:
    target = resolve_recorded(ref.path, root)
    if not target.exists():
        return None
    return parts_sha256(target, ref.parts) if ref.parts and target.is_dir() else tree_sha256(target)


def verify(nodes: Iterable[LineageNode]) -> list[Drift]:
    """Every drift in the chain, upstream first (recomputed from the files, not from caches)."""
    drifts: list[Drift] = []
    for node in nodes:
        if node.problem:
            drifts.append(Drift(str(node.path), "?", None, None, node.problem))
        m = node.manifest
        if m is None:
            continue
        for o in m.outputs:
            p = node.path / o.path
            found = tree_sha256(p) if p.exists() else None
            if found != o.sha256:
                drifts.append(Drift(str(p), m.stage, o.sha256, found))
            rows = _parquet_rows(p)
            if rows != o.rows and found is not None:
                drifts.append(
                    Drift(
                        str(p),
                        m.stage,
                        None,
                        None,
                        f"the manifest records {o.rows} rows, the file has {rows}",
                    )
                )
        recorded = (node.run or {}).get("manifest")
        if isinstance(recorded, dict):
            for key in ("metrics", "backend"):
                was, now = _plain(recorded.get(key)), _plain(getattr(m, key))
                if was != now:
                    keys = (
                        sorted(k for k in {*was, *now} if was.get(k) != now.get(k))
                        if isinstance(was, dict) and isinstance(now, dict)
                        else []
                    )
                    drifts.append(
                        Drift(
                            str(node.path / MANIFEST),
                            m.stage,
                            None,
                            None,
                            f"its {key} {keys} differ from what the run that wrote it recorded "
                            f"(in {record_path(node.path, m.sha256)}; the manifest was edited)",
                        )
                    )
        found = tree_sha256(node.path)
        if found != m.sha256:
            drifts.append(Drift(f"{node.path} (folder content)", m.stage, m.sha256, found))
        expected_fp = fingerprint(m.stage, m.code, m.params, m.inputs, m.episodes)
        if expected_fp != m.fingerprint:
            drifts.append(
                Drift(
                    str(node.path / MANIFEST),
                    m.stage,
                    m.fingerprint,
                    expected_fp,
                    "its fingerprint does not follow from its params, code and inputs (the manifest was edited)",
                )
            )
        root = project_root(node.path.parent)
        for ref in m.inputs:
            found_in = current_input_sha(ref, root)
            if found_in != ref.sha256:
                drifts.append(Drift(f"input {ref.name!r} = {ref.path}", m.stage, ref.sha256, found_in))
    return drifts


def _parquet_rows(path: Path) -> int | None:
    """Rows of a Parquet output file (what a manifest's ``outputs[].rows`` records), else ``None``."""
    if path.suffix != ".parquet" or not path.is_file():
        return None
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        return int(pq.read_metadata(path).num_rows)
    except (OSError, pa.ArrowInvalid):
        return None


def _plain(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def unverifiable(nodes: Iterable[LineageNode]) -> list[str]:
    """The manifest fields :func:`verify` could not recompute or compare, one line per stage folder.

    Hashes, row counts and the fingerprint (stage, params, code, inputs, episodes) are recomputed from
    the files; ``metrics`` and ``backend`` can only be compared with the run record the run wrote beside
    the data folder (``.runs/``), which a folder pulled with dvc or copied from elsewhere does not have.
    """
    out = []
    for node in nodes:
        if node.manifest is not None and not isinstance((node.run or {}).get("manifest"), dict):
            out.append(
                f"{node.path}: metrics and backend (no run record of the run that wrote it here, e.g. pulled "
                "with dvc, or written by an older espada)"
            )
    return out


def stale_code(nodes: Iterable[LineageNode]) -> list[str]:
    """Stages whose output was produced by other code than this checkout's (not a drift: not re-run yet)."""
    out = []
    for node in nodes:
        m = node.manifest
        if m is not None and m.stage in STAGES and STAGES[m.stage].code_sha256 != m.code:
            out.append(m.stage)
    return out


# -- the DVC side of an audit: which dvc.lock entry and commit recorded the artefact, its source -----------
def dvc_entry(folder: Path) -> dict[str, Any] | None:
    """The ``dvc.lock`` entry whose output is the stage folder ``folder``, with the git commit that
    recorded it (the oldest commit whose ``dvc.lock`` holds that output hash; ``None`` while the entry
    is not committed). ``None`` when no project ``dvc.lock`` records the folder."""
    import subprocess

    import yaml

    root = project_root(Path(folder).parent)
    lock_path = root / "dvc.lock"
    if not lock_path.is_file():
        return None
    lock = yaml.safe_load(lock_path.read_text()) or {}
    rel = (
        Path(folder).resolve().relative_to(root).as_posix()
        if Path(folder).resolve().is_relative_to(root)
        else None
    )
    for name, entry in (lock.get("stages") or {}).items():
        outs = entry.get("outs") or []
        if not any(o.get("path") == rel for o in outs):
            continue
        md5 = next(o.get("md5") for o in outs if o.get("path") == rel)
        proc = subprocess.run(
            ["git", "log", "--format=%H", "-S", str(md5), "--", "dvc.lock"],
            cwd=root,
            capture_output=True,
            text=True,
            check=False,
        )
        commits = proc.stdout.split() if proc.returncode == 0 else []
        return {
            "stage": name,
            "project": str(root),
            "commit": commits[-1] if commits else None,
            "lock": entry,
        }
    return None


def source_of(nodes: Iterable[LineageNode]) -> dict[str, Any] | None:
    """The raw dataset the chain starts from: its origin (repo id, revision) and content hashes as the
    first stage that read it recorded them."""
    for node in nodes:
        m = node.manifest
        if m is None or m.stage not in STAGES:
            continue
        for ref in m.inputs:
            if ref.name == "dataset" and STAGES[m.stage].input("dataset").upstream is None:
                return {
                    "repo_id": (ref.origin or {}).get("repo_id"),
                    "revision": (ref.origin or {}).get("revision"),
                    "path": ref.path,
                    "parts": list(ref.parts),
                    "sha256": ref.sha256,
                    "read_by": m.stage,
                }
    return None


def missing_upstream(nodes: Iterable[LineageNode]) -> list[Path]:
    """Recorded inputs of the chain that are not on disk (an upstream folder not pulled yet)."""
    out = []
    for node in nodes:
        for up in node.upstream:
            if not Path(up).exists():
                out.append(Path(up))
    return out


def fetch_missing(start: Path) -> list[str]:
    """``dvc pull`` the outputs of ``dvc.lock`` that the chain behind ``start`` reads and this checkout
    lacks (each pulled once, until the chain is whole); returns their paths."""
    from flows.dvc import run_dvc

    fetched: list[str] = []
    for _ in range(len(STAGES) + 1):
        missing = missing_upstream(lineage(start))
        if not missing:
            break
        root = project_root(Path(start).resolve().parent)
        todo = [p for p in missing if p.resolve().is_relative_to(root) and str(p) not in fetched]
        if not todo:
            break
        run_dvc(root, ["pull", "-q", *(p.resolve().relative_to(root).as_posix() for p in todo)])
        fetched += [str(p) for p in todo]
    return fetched


def dvc_drift(nodes: Iterable[LineageNode]) -> list[Drift]:
    """Stage folders of the chain whose content is not what ``dvc.lock`` records (``dvc status``)."""
    from flows.dvc import run_dvc

    found: list[Drift] = []
    entries = [(n, dvc_entry(n.path)) for n in nodes if n.manifest is not None]
    by_root: dict[str, list[str]] = {}
    for _, e in entries:
        if e is not None:
            by_root.setdefault(e["project"], []).append(e["stage"])
    import json

    for root, stages in by_root.items():
        status = json.loads(run_dvc(Path(root), ["status", "--json", *stages]) or "{}")
        for stage, changes in status.items():
            if changes != ["always changed"]:
                found.append(Drift(f"dvc.lock stage {stage!r}", stage, None, None, f"dvc status: {changes}"))
    return found


# -- where an audit starts: a compile folder, the card `espada push` wrote, or a published copy ---------
CARD_LINEAGE = re.compile(r"compile output sha256 `([0-9a-f]{64})`, fingerprint `([0-9a-f]{64})`")
"""The card's lineage line (:func:`flows.push.card_description`)."""


def card_identity(card: Path) -> tuple[str, str]:
    """The compile output sha256 and fingerprint a dataset card written by ``espada push`` names."""
    try:
        text = Path(card).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise LineageError(f"{card}: cannot read it as a dataset card ({exc})") from None
    found = CARD_LINEAGE.search(text)
    if found is None:
        raise LineageError(
            f"{card}: not a dataset card written by espada push (no line 'Lineage: compile output sha256 "
            "`...`, fingerprint `...`')"
        )
    return found.group(1), found.group(2)


def compile_folders(project: Path) -> list[Path]:
    """The compile output folders of ``project``: those its ``dvc.lock`` records, then any
    ``data/06_compile`` or ``data/<name>/06_compile`` on disk."""
    import yaml

    root = Path(project).resolve()
    found: list[Path] = []
    lock = root / "dvc.lock"
    if lock.is_file():
        doc = yaml.safe_load(lock.read_text()) or {}
        for name, entry in (doc.get("stages") or {}).items():
            if name == "compile":
                found += [root / o["path"] for o in entry.get("outs") or [] if o.get("path")]
    folder = STAGES["compile"].folder
    found += [root / "data" / folder, *sorted((root / "data").glob(f"*/{folder}"))]
    out: list[Path] = []
    for f in found:
        if f.resolve() not in out and (f / MANIFEST).is_file():
            out.append(f.resolve())
    return out


def start_of_audit(path: Path, project: Path) -> tuple[Path, dict[str, Any] | None]:
    """The stage folder an audit of ``path`` starts from, and how it was found.

    A dataset card (``README.md`` as ``espada push`` wrote it) names the compile output's sha256 and
    fingerprint; a published copy of a compiled dataset (downloaded from the hub: the files ``espada
    push`` uploads, its ``manifest.json`` among them) carries them in its manifest. Either is matched
    to the compile output of ``project`` with the same two hashes, and the audit starts there: the same
    chain, ``dvc.lock`` entry, commit, source and seed as an audit of that folder. Anything else (a
    stage folder of the project, a file in one) starts where it is, with ``None``."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".md":
        kind = "dataset card"
        sha, fp = card_identity(path)
    else:
        owner = owning_folder(path) if path.exists() else None
        if owner is None or dvc_entry(owner) is not None:
            return path, None
        try:
            manifest = read_manifest(owner)
        except ManifestError:
            return path, None
        if manifest.stage != "compile":
            return path, None
        kind = "published compiled dataset"
        sha, fp = manifest.sha256, manifest.fingerprint
    candidates = compile_folders(project)
    for folder in candidates:
        try:
            m = read_manifest(folder)
        except ManifestError:
            continue
        if m.sha256 == sha and m.fingerprint == fp:
            how = {"from": str(path), "kind": kind, "sha256": sha, "fingerprint": fp, "folder": str(folder)}
            return folder, how
    looked = ", ".join(str(f) for f in candidates) or "none found"
    message = (
        f"{path}: {kind} of the compile output sha256 {sha[:16]} (fingerprint {fp[:16]}); no compile output "
        f"of the project {Path(project).resolve()} has it (compile outputs there: {looked}). Run it in the "
        "project that produced it, at the commit whose dvc.lock records it, after 'dvc pull'"
    )
    if kind == "dataset card":
        raise LineageError(message)
    return path, {"from": str(path), "kind": kind, "sha256": sha, "fingerprint": fp, "folder": None,
                  "note": message}  # fmt: skip
