"""The stage contract: the one way a stage runs, is recognised as up to date, and publishes its folder.

Every stage function has one shape (declared in :mod:`tasks.stages`)::

    def propagate_labels(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult

It reads its inputs, writes its files into ``out_dir`` (an empty staging folder) and returns what it
wrote with deterministic ``metrics`` and ``backend`` facts (``timings`` go to the run record only).
:func:`run_stage` does everything around it, for the CLI, ``dvc.yaml`` and the Prefect flows alike:

1. checks the output folder before any work: it must not equal, contain or lie inside any input, and
   an existing non-empty folder must be an earlier output of the same stage (its ``manifest.json``
   names the stage); anything else is refused, naming both paths, and left untouched;
2. hashes what the stage reads (the declared parts of each input) and computes the stage's
   fingerprint (code + params + input hashes + episode subset, :func:`tasks.manifest.fingerprint`);
3. if the folder's manifest has that fingerprint and its files still hash to what it records, the
   stage is up to date, whichever machine computed it (a ``dvc pull`` counts), and nothing runs;
4. otherwise runs the stage into ``.NAME.tmp-*`` beside the output, writes the manifest there and
   publishes the folder whole with two renames (old aside, new in place): a reader sees the old
   complete folder or the new complete one. Leftover ``.NAME.tmp-*`` / ``.NAME.old-*`` folders of a
   killed run are swept by the next run, which holds the output's lock;
5. writes the run record (times, host, pid, git commit, absolute paths, timings):
   ``PARENT/.runs/NAME/<output sha256[:16]>.json``, read back by ``espada lineage``.

    run = run_stage("propagate", {"dataset": ds, "seed_labels": seed}, params, Path("data/05_propagate"))
    run.metrics["precision_fraction"], run.state  # "Completed" (it ran) or "Cached" (up to date)
"""

from __future__ import annotations

import getpass
import json
import os
import platform
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tasks.atomic import write_json
from tasks.errors import EspadaError, InputError, MissingInputError
from tasks.hashing import MANIFEST, FileHasher, hasher
from tasks.locks import output_lock
from tasks.manifest import (
    InputRef,
    ManifestError,
    OutputFile,
    StageManifest,
    fingerprint,
    manifest_stage,
    read_manifest,
)
from tasks.params import Params
from tasks.publish import RUNS as RUNS
from tasks.publish import failure_dir as failure_dir
from tasks.publish import leftovers as leftovers
from tasks.publish import publish as publish
from tasks.publish import staging, sweep
from tasks.publish import tidy as tidy
from tasks.stages import STAGES, Stage

ROOT_MARKERS = ("dvc.yaml", ".dvc", ".git")


class OutputError(EspadaError, ValueError):
    """The output folder would overlap an input or replace something espada did not write."""


@dataclass(frozen=True)
class StageInputs:
    """What a stage reads: input paths by name (absent optional inputs left out) and an episode subset."""

    paths: Mapping[str, Path]
    episodes: tuple[int, ...] | None = None
    """Episodes to work on (``--episodes``); ``None``: all (seed_labels: the seed episode)."""
    origins: Mapping[str, Mapping[str, str]] = field(default_factory=dict)
    """Per input, where it came from when named by hub repo id (``repo_id``, ``revision``)."""

    def __getitem__(self, name: str) -> Path:
        try:
            return self.paths[name]
        except KeyError:
            raise KeyError(f"input {name!r} was not given") from None

    def get(self, name: str) -> Path | None:
        return self.paths.get(name)


@dataclass
class StageResult:
    """What a stage function wrote into its staging folder."""

    outputs: list[str]
    """Paths (files or folders) relative to the staging folder that the manifest describes."""
    backend: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    """Deterministic figures about the output (they go into the manifest)."""
    timings: dict[str, Any] = field(default_factory=dict)
    """Seconds and other run-dependent facts (they go to the run record, never the manifest)."""


@dataclass(frozen=True)
class Prepared:
    """A stage call resolved and checked, before it runs: its fingerprint and whether it is up to date."""

    stage: Stage
    inputs: StageInputs
    params: Params
    out_dir: Path
    root: Path
    refs: list[InputRef]
    fingerprint: str
    current: StageManifest | None
    """The output folder's manifest when it is up to date for this fingerprint."""

    @property
    def up_to_date(self) -> bool:
        return self.current is not None


COMPLETED, CACHED, SKIPPED = "Completed", "Cached", "Skipped"
"""What a stage did: it ran; it was up to date, so nothing ran; it does not apply to this run."""


@dataclass
class StageRun:
    """What one stage did: the one result type of :func:`run_stage`, of the flows' stage tasks and of a
    run record's rows (:meth:`to_json`)."""

    stage: str
    state: str
    """:data:`COMPLETED`, :data:`CACHED` or :data:`SKIPPED`."""
    out_dir: Path | None = None
    reason: str | None = None
    """Why it was skipped."""
    seconds: float = 0.0
    """Wall time of the call (:func:`run_prepared`), or of the flow's wait for the stage (submission to
    result, its shards and merge included)."""
    stage_seconds: float | None = None
    """Time inside the stage's own work in this run (``None`` when it was up to date)."""
    manifest: StageManifest | None = None
    record: Path | None = None
    """The contract's record of the execution (``PARENT/.runs/NAME/<sha256[:16]>.json``) when it ran."""
    tasks: list[dict[str, Any]] = field(default_factory=list)
    """Per flow task (the stage, or its shards and merge): name, state."""

    @property
    def ran(self) -> bool:
        return self.state == COMPLETED

    @property
    def sha256(self) -> str | None:
        return self.manifest.sha256 if self.manifest is not None else None

    @property
    def rows(self) -> dict[str, int | None]:
        outputs = self.manifest.outputs if self.manifest is not None else []
        return {o.path: o.rows for o in outputs if o.rows is not None}

    @property
    def metrics(self) -> dict[str, Any]:
        return dict(self.manifest.metrics) if self.manifest is not None else {}

    @property
    def overhead(self) -> float | None:
        """Orchestration time of the stage: waiting, hashing, publishing, Prefect's bookkeeping."""
        return None if self.stage_seconds is None else max(0.0, self.seconds - self.stage_seconds)

    def to_json(self) -> dict[str, Any]:
        """The run record's row for the stage."""
        return {
            "stage": self.stage,
            "state": self.state,
            "out_dir": str(self.out_dir) if self.out_dir is not None else None,
            "reason": self.reason,
            "seconds": self.seconds,
            "stage_seconds": self.stage_seconds,
            "sha256": self.sha256,
            "rows": self.rows,
            "tasks": list(self.tasks),
            "metrics": self.metrics,
            "overhead": self.overhead,
        }


# -- paths ---------------------------------------------------------------------------------------------
def find_project(folder: Path) -> Path | None:
    """The nearest folder at or above ``folder`` with ``dvc.yaml``, ``.dvc`` or ``.git``."""
    folder = Path(folder).resolve()
    for p in (folder, *folder.parents):
        if any((p / m).exists() for m in ROOT_MARKERS):
            return p
    return None


def project_root(folder: Path) -> Path:
    """:func:`find_project`, else ``folder`` itself. Manifests record paths relative to it, so the same
    pipeline in two clones records the same paths."""
    return find_project(folder) or Path(folder).resolve()


def relative(path: Path, root: Path) -> str:
    return Path(os.path.relpath(Path(path).resolve(), root)).as_posix()


def resolve_recorded(recorded: str, root: Path) -> Path:
    p = Path(recorded)
    return (p if p.is_absolute() else Path(root) / p).resolve()


def _inside(a: Path, b: Path) -> bool:
    """``a`` equals ``b`` or lies inside it."""
    return a == b or b in a.parents


def check_overlap(out_path: Path, inputs: Mapping[str, Path | None]) -> None:
    """Refuse an output (folder or file) that is, contains or lies inside one of ``inputs``."""
    out = Path(out_path).resolve()
    for name, path in inputs.items():
        if path is None:
            continue
        inp = Path(path).resolve()
        if _inside(out, inp) or _inside(inp, out):
            how = "is" if out == inp else ("lies inside" if _inside(out, inp) else "contains")
            raise OutputError(
                f"--out {out} {how} the {name} input {inp}; refusing to write there (it would replace or "
                "delete the input). Choose an output outside every input"
            )


def check_writable(out: Path) -> None:
    """Refuse, before any work, an output whose folder someone made read-only (it would be replaced
    without a word, leaving its ``.NAME.old-*`` behind) or whose parent cannot be written (the staging
    folder, ``.runs/`` and the lock live there)."""
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(
            f"--out {out}: {parent} is not writable; espada writes the output, its staging folder and "
            f"{RUNS}/ there. Choose an --out in a writable folder"
        )
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(
            f"--out {out}: the folder is read-only (someone protected it); refusing to replace it. Make it "
            "writable again, or choose another --out"
        )


def check_output(stage: str, out_dir: Path, inputs: Mapping[str, Path]) -> None:
    """Refuse an output folder that overlaps an input or is not an earlier output of ``stage``."""
    out = Path(out_dir).resolve()
    check_overlap(out, inputs)
    check_writable(out)
    if not out.exists():
        return
    if not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder; refusing to replace it")
    if not any(out.iterdir()):
        return
    if not (out / MANIFEST).is_file():
        raise OutputError(
            f"--out {out}: a non-empty folder that is not an espada stage output (no {MANIFEST}); "
            "refusing to replace it. Choose a new or empty folder"
        )
    found = manifest_stage(out)
    if found is None:
        raise OutputError(
            f"--out {out}: its {MANIFEST} is unreadable, so espada cannot tell whether it wrote this "
            "folder; refusing to replace it. Remove the folder yourself if it is a stale output"
        )
    if found != stage:
        raise OutputError(
            f"--out {out}: holds the output of stage {found!r}, not {stage!r}; refusing to replace it"
        )


# -- preparing ----------------------------------------------------------------------------------------
def _input_paths(stage: Stage, given: Mapping[str, Path | None]) -> dict[str, Path]:
    unknown = sorted(set(given) - {i.name for i in stage.inputs})
    if unknown:
        raise InputError(
            f"stage {stage.name!r} takes inputs {[i.name for i in stage.inputs]}; got unknown {unknown}"
        )
    out: dict[str, Path] = {}
    for inp in stage.inputs:
        path = given.get(inp.name)
        if path is None:
            if inp.required:
                raise InputError(f"stage {stage.name!r} needs its {inp.name} input ({inp.option} PATH)")
            continue
        path = Path(path).expanduser()
        if not path.exists():
            raise MissingInputError(f"{inp.option} {path}: no such file or folder ({inp.help})")
        if path.is_dir() and (path / MANIFEST).exists():
            read_manifest(path)  # a corrupt upstream manifest is an error, not a silent input
        out[inp.name] = path.resolve()
    return out


def input_refs(
    stage: Stage,
    paths: Mapping[str, Path],
    root: Path,
    files: FileHasher,
    origins: Mapping[str, Mapping[str, str]] | None = None,
) -> list[InputRef]:
    """What the stage reads, hashed: the declared parts of each input (the whole of an upstream folder)."""
    refs = []
    for inp in stage.inputs:
        if inp.name not in paths:
            continue
        path = paths[inp.name]
        parts = inp.parts if path.is_dir() and inp.parts else ()
        sha = files.parts(path, parts) if parts else files.tree(path)
        refs.append(
            InputRef(inp.name, relative(path, root), sha, parts, dict((origins or {}).get(inp.name, {})))
        )
    return refs


def _episodes(stage: Stage, episodes: Sequence[int] | None) -> tuple[int, ...] | None:
    if episodes is None:
        return None
    if not stage.subset:
        raise InputError(f"stage {stage.name!r} does not take an episode subset (--episodes)")
    eps = tuple(int(e) for e in episodes)
    if not eps:
        raise InputError("--episodes: the episode list is empty")
    dup = sorted({e for e in eps if eps.count(e) > 1})
    if dup:
        raise InputError(f"--episodes: episode(s) {dup} listed more than once")
    return tuple(sorted(eps))


def cache_db(folder: Path) -> Path:
    """The hash memo (an accelerator only: deleting it changes no result): ``$ESPADA_CACHE``, else the
    project's ``.espada-cache/``, else (outside any project) ``~/.cache/espada/``."""
    if os.environ.get("ESPADA_CACHE"):
        return Path(os.environ["ESPADA_CACHE"]) / "hashes.sqlite"
    project = find_project(folder)
    base = (
        project / ".espada-cache"
        if project
        else Path(os.environ.get("XDG_CACHE_HOME", "~/.cache")).expanduser() / "espada"
    )
    return base / "hashes.sqlite"


def prepare(
    name: str,
    inputs: Mapping[str, Path | None],
    params: Params,
    out_dir: Path,
    episodes: Sequence[int] | None = None,
    origins: Mapping[str, Mapping[str, str]] | None = None,
    files: FileHasher | None = None,
) -> Prepared:
    """Resolve and check a stage call and decide whether it is up to date (nothing is written)."""
    if name not in STAGES:
        raise InputError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}")
    stage = STAGES[name]
    out_dir = Path(out_dir).expanduser().resolve()
    paths = _input_paths(stage, inputs)
    check_output(name, out_dir, paths)
    eps = _episodes(stage, episodes)
    root = project_root(out_dir.parent)
    files = files or hasher(cache_db(root))
    refs = input_refs(stage, paths, root, files, origins)
    view = params.restrict(stage.params, name)
    fp = fingerprint(
        name, stage.code_sha256, params.section_dump(stage.params), refs, list(eps) if eps else None
    )
    current = _current(out_dir, name, fp, files)
    return Prepared(
        stage, StageInputs(paths, eps, dict(origins or {})), view, out_dir, root, refs, fp, current
    )


def current(out_dir: Path, name: str, fp: str, files: FileHasher | None = None) -> StageManifest | None:
    """``out_dir``'s manifest if stage (or matrix step) ``name`` made it under fingerprint ``fp`` and its
    files are intact; else None."""
    return _current(Path(out_dir), name, fp, files or hasher(None))


def _current(out_dir: Path, name: str, fp: str, files: FileHasher) -> StageManifest | None:
    """The output's manifest if it was made by this exact call and its files are intact."""
    if not (out_dir / MANIFEST).is_file():
        return None
    try:
        man = read_manifest(out_dir)
    except ManifestError:
        return None
    if man.stage != name or man.fingerprint != fp:
        return None
    if files.tree(out_dir) != man.sha256:
        return None  # an output was edited or deleted since: run again
    return man


# -- running --------------------------------------------------------------------------------------------
Producer = Callable[[StageInputs, Params, Path], StageResult]


def run_prepared(p: Prepared, produce: Producer | None = None, force: bool = False) -> StageRun:
    """Run a prepared stage call unless it is up to date, and publish its folder (see the module doc).

    ``produce`` replaces the stage function (a flow fanning a stage out over shards passes one that
    runs the shards and merges them); the checks, manifest and publishing are the same.
    """
    t0 = time.perf_counter()
    with output_lock(p.out_dir):
        sweep(p.out_dir)
        if p.up_to_date and not force:
            assert p.current is not None
            seconds = time.perf_counter() - t0
            return StageRun(p.stage.name, CACHED, p.out_dir, seconds=seconds, manifest=p.current)
        started = time.time()
        with staging(p.out_dir) as tmp:
            fn = produce or p.stage.resolve()
            result = fn(p.inputs, p.params, tmp)
            manifest = describe(p, tmp, result)
            (tmp / MANIFEST).write_text(manifest.dumps())
        finished = time.time()
        record = write_run_record(p, manifest, result, started, finished)
    seconds = time.perf_counter() - t0
    return StageRun(
        p.stage.name,
        COMPLETED,
        p.out_dir,
        seconds=seconds,
        stage_seconds=seconds,
        manifest=manifest,
        record=record,
    )


def run_stage(
    name: str,
    inputs: Mapping[str, Path | None],
    params: Params,
    out_dir: Path,
    episodes: Sequence[int] | None = None,
    force: bool = False,
    origins: Mapping[str, Mapping[str, str]] | None = None,
) -> StageRun:
    """Prepare and run one stage (what ``espada stage NAME`` and ``dvc repro`` call)."""
    return run_prepared(prepare(name, inputs, params, out_dir, episodes, origins), force=force)


def describe(p: Prepared, folder: Path, result: StageResult) -> StageManifest:
    """The manifest of a finished staging folder (output hashes, row counts, the folder's hash)."""
    import pyarrow.parquet as pq

    files = hasher(None)
    outputs = []
    for rel in result.outputs:
        path = folder / rel
        if not path.exists():
            raise RuntimeError(f"stage {p.stage.name!r} reported output {rel!r} but did not write it")
        rows = pq.read_metadata(path).num_rows if path.suffix == ".parquet" and path.is_file() else None
        outputs.append(OutputFile(Path(rel).as_posix(), files.tree(path), rows))
    return StageManifest(
        stage=p.stage.name,
        fingerprint=p.fingerprint,
        code=p.stage.code_sha256,
        params=p.params.section_dump(p.stage.params),
        inputs=p.refs,
        outputs=outputs,
        sha256=files.tree(folder),
        episodes=list(p.inputs.episodes) if p.inputs.episodes is not None else None,
        backend=_plain(result.backend),
        metrics=_plain(result.metrics),
    )


def _plain(d: Mapping[str, Any]) -> dict[str, Any]:
    """JSON round trip: tuples become lists, so a manifest read back equals the one written."""
    return dict(json.loads(json.dumps(d, allow_nan=False, default=str)))


# -- run records -------------------------------------------------------------------------------------
def git_commit(cwd: Path) -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=5, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def record_path(out_dir: Path, sha256: str) -> Path:
    out_dir = Path(out_dir)
    return out_dir.parent / RUNS / out_dir.name / f"{sha256[:16]}.json"


def write_run_record(
    p: Prepared, manifest: StageManifest, result: StageResult, started: float, finished: float
) -> Path:
    """Times, machine and paths of the execution that produced ``manifest`` (outside the output folder)."""
    inputs = {r.name: str(resolve_recorded(r.path, p.root)) for r in p.refs}
    return write_record(p.stage.name, p.out_dir, manifest, result.timings, started, finished, inputs)


def write_record(
    stage: str,
    out_dir: Path,
    manifest: StageManifest,
    timings: Mapping[str, Any],
    started: float,
    finished: float,
    inputs: Mapping[str, str],
) -> Path:
    """The run record of ``out_dir`` (:func:`record_path`): what no hash covers (timings, host, paths).
    Also written by the evaluation matrix's steps (:mod:`tasks.evaluate.matrix`)."""
    from tasks.execution import current

    path = record_path(out_dir, manifest.sha256)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "stage": stage,
        "out_dir": str(out_dir),
        "sha256": manifest.sha256,
        "fingerprint": manifest.fingerprint,
        "started": started,
        "finished": finished,
        "seconds": round(finished - started, 3),
        "timings": dict(timings),
        "host": socket.gethostname(),
        "user": getpass.getuser(),
        "pid": os.getpid(),
        "python": platform.python_version(),
        "command": sys.argv,
        "git_commit": git_commit(Path(__file__).parent),
        "inputs": dict(inputs),
        "workers": current().workers,
        # what the run wrote into fields no hash covers: `espada lineage --verify` compares them
        "manifest": {"metrics": manifest.metrics, "backend": manifest.backend},
    }
    return write_json(path, doc, default=str)


def read_run_record(out_dir: Path, sha256: str) -> dict[str, Any] | None:
    path = record_path(out_dir, sha256)
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError):
        return None
