"""A project for a user's own dataset: ``espada init``, the dataset's identity for DVC, and DVC metrics.

``espada init DATASET [--episodes 1,2] [DIR]`` makes (or completes) a project folder: a git repository,
``.dvc/``, a ``params.yaml`` whose ``dataset`` section names the dataset (repo id and revision, or a
path) and the episode subset, and the ``dvc.yaml`` generated for it (:func:`flows.dvc.dvc_yaml`). Then
``espada run``, ``dvc repro`` and ``dvc exp run -S ...`` are the same pipeline.

DVC never copies the dataset. What identifies it is :func:`write_source`'s folder
``data/<name>/00_source/``: ``dataset.json`` (repo id, revision or path: nothing machine-specific) and
one ``<part>.sha256`` file per part a stage reads (``meta``, ``data``, ``videos``, ...), the same
content hashes the stage manifests record. ``dvc.yaml``'s ``source`` stage rewrites it when params.yaml's
``dataset`` section changes or, for a dataset named by path, when the folder does (``espada run`` always
re-hashes it: hashes are memoised on size and mtime), and each stage depends on the files of exactly the
parts it reads, so an edited episode file re-runs what reads it and nothing else.

:func:`write_metrics` writes ``data/<name>/metrics.json`` and the ``plots/`` tables from the stage
folders (their manifests and tables: deterministic, no timings), which ``dvc.yaml`` declares as DVC
metrics and plots (``dvc exp show``, ``dvc metrics diff``, ``dvc plots diff``).
"""

from __future__ import annotations

import csv
import io
import json
import subprocess
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from flows.layout import COST_PLOT, METRICS, SPEEDUP_PLOT, part_file
from tasks.atomic import write_text
from tasks.errors import EspadaError, InputError
from tasks.hashing import hasher
from tasks.params import Params
from tasks.stages import STAGES

METRICS_MEMO = "metrics-memo.json"
"""In the project's cache: per data folder, what its metrics files were last written from (a no-op run skips them)."""


class ProjectError(EspadaError, ValueError):
    """A project cannot be made or read as asked."""


def source_parts() -> tuple[str, ...]:
    """Every part of the raw dataset some stage reads (the union of the ``dataset`` inputs' parts)."""
    parts: set[str] = set()
    for spec in STAGES.values():
        for inp in spec.inputs:
            if inp.name == "dataset" and inp.upstream is None:
                parts.update(inp.parts)
    return tuple(sorted(parts))


def source_identity(
    root: Path, origin: Mapping[str, str], params: Params, cache: Path | None
) -> dict[str, str]:
    """File name -> content of the identity folder for the dataset at ``root``."""
    ds = params.dataset
    ident: dict[str, Any] = {"repo_id": ds.repo_id, "revision": ds.revision, "path": ds.path}
    if origin.get("revision") and ds.revision is not None:
        ident["resolved_revision"] = origin["revision"]  # the hub snapshot's commit for a branch or tag
    files = {"dataset.json": json.dumps(ident, indent=1, sort_keys=True) + "\n"}
    h = hasher(cache)
    for part in source_parts():
        path = Path(root) / part
        files[part_file(part)] = (h.tree(path) if path.exists() else "absent") + "\n"
    return files


def write_source(
    out: Path, root: Path, origin: Mapping[str, str], params: Params, cache: Path | None
) -> bool:
    """Write the identity folder ``out`` (see the module docstring); returns whether anything changed.
    Each file is replaced atomically, and only when its content differs."""
    changed = False
    out = Path(out)
    want = source_identity(root, origin, params, cache)
    for name, text in want.items():
        changed = _write_if_changed(out / name, text) or changed
    for stale in out.glob("*.sha256") if out.is_dir() else ():
        if stale.name not in want:  # a part no stage reads any more
            stale.unlink()
            changed = True
    return changed


# -- metrics -------------------------------------------------------------------------------------------
def _manifest_metrics(folder: Path) -> dict[str, Any] | None:
    from tasks.manifest import ManifestError, read_manifest

    try:
        return dict(read_manifest(folder).metrics)
    except ManifestError:
        return None


def stage_metrics(data: Path, dataset: Path | None) -> dict[str, Any]:
    """Per stage, the figures to compare runs by (see :func:`write_metrics`)."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    data = Path(data)
    out: dict[str, Any] = {}
    seed = _manifest_metrics(data / STAGES["seed_labels"].folder)
    if seed is not None:
        eps = seed.get("episodes") or {}
        out["seed_labels"] = {
            "episodes": len(eps),
            "segments": sum(int(e.get("segments", 0)) for e in eps.values() if isinstance(e, dict)),
            "manual": any(isinstance(e, dict) and e.get("input") == "manual" for e in eps.values()),
        }
    prop_dir = data / STAGES["propagate"].folder
    prop = _manifest_metrics(prop_dir)
    if prop is not None:
        fig: dict[str, Any] = {
            "episodes": prop.get("episodes"),
            "frames": prop.get("frames"),
            "precision_fraction": _round(prop.get("precision_fraction")),
            "forced_fraction": _round(prop.get("forced_fraction")),
            "dtw_cost_per_frame": _round(_mean([c for _, c in episode_costs(prop_dir)])),
        }
        truth = None if dataset is None else Path(dataset) / "sim" / "phases.parquet"
        if truth is not None and truth.is_file():
            from tasks.evaluate.segments import evaluate_segments

            acc = evaluate_segments(prop_dir, Path(dataset))["overall"]["frame_accuracy"]  # type: ignore[arg-type]
            fig["frame_accuracy"] = _round(acc)
        out["propagate"] = fig
    comp_dir = data / STAGES["compile"].folder
    comp = _manifest_metrics(comp_dir)
    if comp is not None:
        fig = {k: comp.get(k) for k in ("source_episodes", "frames_in", "frames_out", "replicas")}
        fig["mean_speedup"] = _round(comp.get("mean_speedup"))
        fig["K_prime"] = comp.get("chunk_horizon")
        replicas = comp_dir / "replicas.parquet"
        if replicas.is_file():
            labels = pq.read_table(replicas, columns=["label"]).column("label")
            fig["precision_fraction_out"] = _round(
                (pc.sum(pc.equal(labels, "precision")).as_py() or 0) / max(len(labels), 1)
            )
        out["compile"] = fig
    return out


def _round(v: Any) -> Any:
    return round(float(v), 6) if isinstance(v, int | float) and not isinstance(v, bool) else v


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def episode_costs(prop_dir: Path) -> list[tuple[int, float]]:
    """Per propagated (non-seed) episode, its DTW cost divided by its frame count."""
    import pyarrow.parquet as pq

    segs_path, frames_path = prop_dir / "segments.parquet", prop_dir / "frame_labels.parquet"
    if not segs_path.is_file() or not frames_path.is_file():
        return []
    segs = pq.read_table(segs_path, columns=["episode_index", "seed_episode", "dtw_cost"]).to_pylist()
    eps = pq.read_table(frames_path, columns=["episode_index"]).column("episode_index").to_numpy()
    import numpy as np

    ids, counts = np.unique(eps, return_counts=True)
    length = dict(zip(ids.tolist(), counts.tolist(), strict=True))
    seen: dict[int, float] = {}
    for r in segs:
        e = int(r["episode_index"])
        if e in seen or r["dtw_cost"] is None or e == r["seed_episode"] or not length.get(e):
            continue
        seen[e] = float(r["dtw_cost"]) / length[e]
    return sorted(seen.items())


def speedups(comp_dir: Path, prop_dir: Path) -> list[tuple[int, int, float]]:
    """Per compiled replica episode: (replica episode, source episode, source frames / replica frames)."""
    import numpy as np
    import pyarrow.parquet as pq

    replicas, frames = comp_dir / "replicas.parquet", prop_dir / "frame_labels.parquet"
    if not replicas.is_file() or not frames.is_file():
        return []
    t = pq.read_table(replicas, columns=["replica_episode", "source_episode"])
    rep, src = t.column("replica_episode").to_numpy(), t.column("source_episode").to_numpy()
    ids, first, counts = np.unique(rep, return_index=True, return_counts=True)
    eps = pq.read_table(frames, columns=["episode_index"]).column("episode_index").to_numpy()
    sids, scounts = np.unique(eps, return_counts=True)
    source_len = dict(zip(sids.tolist(), scounts.tolist(), strict=True))
    out = []
    for r, f, n in zip(ids.tolist(), first.tolist(), counts.tolist(), strict=True):
        s = int(src[f])
        if source_len.get(s):
            out.append((int(r), s, round(source_len[s] / n, 6)))
    return out


HIST_BIN = 0.5
"""Width of the speed-up histogram's bins."""


def histogram(values: list[float]) -> list[tuple[str, int]]:
    """Counts of ``values`` in bins of :data:`HIST_BIN` (``"2.5-3.0"``), every bin from the lowest to
    the highest present, empty ones included."""
    import math

    if not values:
        return []
    lo, hi = (math.floor(v / HIST_BIN) for v in (min(values), max(values)))
    counts = dict.fromkeys(range(lo, hi + 1), 0)
    for v in values:
        counts[math.floor(v / HIST_BIN)] += 1
    return [(f"{b * HIST_BIN:.1f}-{(b + 1) * HIST_BIN:.1f}", n) for b, n in counts.items()]


def _csv(header: list[str], rows: list[tuple[Any, ...]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def metrics_key(data: Path, dataset: Path | None) -> str:
    """What the metrics are computed from: the manifests of the stage folders they read (each names its
    outputs' content hashes), the ground-truth file's stat, and the source tree's signature (the code)."""
    import hashlib

    from flows.code_memo import source_signature

    h = hashlib.sha256(source_signature().encode())
    for stage in ("seed_labels", "propagate", "compile"):
        manifest = Path(data) / STAGES[stage].folder / "manifest.json"
        h.update(f"\0{stage}\0".encode())
        h.update(manifest.read_bytes() if manifest.is_file() else b"absent")
    truth = None if dataset is None else Path(dataset) / "sim" / "phases.parquet"
    if truth is not None and truth.is_file():
        st = truth.stat()
        h.update(f"\0truth\0{truth.resolve()}\0{st.st_size}\0{st.st_mtime_ns}\0{st.st_ino}".encode())
    return h.hexdigest()


def _text_sha(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode()).hexdigest()


def _memo_hit(data: Path, memo: Path, key: str) -> dict[str, Any] | None:
    """The metrics document when ``memo`` says the files under ``data`` were written for ``key`` and they
    still hold what was written, else ``None``."""
    try:
        entry = json.loads(memo.read_text()).get(str(data.resolve()))
        if not isinstance(entry, dict) or entry.get("key") != key:
            return None
        files = entry.get("files") or {}
        if set(files) != {METRICS, SPEEDUP_PLOT, COST_PLOT}:
            return None
        texts = {name: (data / name).read_text() for name in files}
    except (OSError, ValueError, AttributeError):
        return None
    if any(_text_sha(texts[name]) != sha for name, sha in files.items()):
        return None
    doc = json.loads(texts[METRICS])
    return doc if isinstance(doc, dict) else None


def write_metrics(data: Path, dataset: Path | None, memo: Path | None = None) -> dict[str, Any]:
    """``DATA/metrics.json`` (per stage: frames, replicas, mean speed-up, K', precision fraction, DTW cost
    per frame, frame accuracy where the dataset has ground-truth phases) and the plot tables
    ``DATA/plots/speedup.csv`` (the histogram of the replicas' speed-ups) and ``DATA/plots/episode_cost.csv``. Only values
    computed from the stage folders: two runs of the same outputs write the same bytes.

    ``memo`` (a JSON file in the project's ``.espada-cache/``): skip the computation when the files were
    last written from the same stage manifests and code (:func:`metrics_key`) and still hold that text."""
    data = Path(data)
    key = metrics_key(data, dataset) if memo is not None else ""
    if memo is not None and (hit := _memo_hit(data, memo, key)) is not None:
        return hit
    doc = stage_metrics(data, dataset)
    files = {
        METRICS: json.dumps(doc, indent=2, sort_keys=True) + "\n",
        SPEEDUP_PLOT: _csv(
            ["speedup", "replicas"],
            histogram(
                [
                    s
                    for _, _, s in speedups(
                        data / STAGES["compile"].folder, data / STAGES["propagate"].folder
                    )
                ]
            ),
        ),
        COST_PLOT: _csv(
            ["episode_index", "dtw_cost_per_frame"],
            [(e, round(c, 6)) for e, c in episode_costs(data / STAGES["propagate"].folder)],
        ),
    }
    for name, text in files.items():
        _write_if_changed(data / name, text)
    if memo is not None:
        try:
            known = json.loads(memo.read_text()) if memo.is_file() else {}
        except (OSError, ValueError):
            known = {}
        known = known if isinstance(known, dict) else {}
        known[str(data.resolve())] = {"key": key, "files": {n: _text_sha(t) for n, t in files.items()}}
        write_text(memo, json.dumps(known, indent=1, sort_keys=True) + "\n")
    return doc


def _write_if_changed(target: Path, text: str) -> bool:
    """Replace ``target`` atomically with ``text`` unless it already holds it; whether it was written."""
    if target.is_file() and target.read_text() == text:
        return False
    write_text(target, text)
    return True


# -- espada init ---------------------------------------------------------------------------------------
GITIGNORE = """\
/.espada-cache/
/.prefect/
.runs/
.espada.lock
"""
"""What a project keeps out of git: memos, Prefect's home, run records (times and hosts: they stay on the
machine that ran) and the data folder's lock. DVC adds its outputs itself; the metrics, the plots and a
person's labels (``data/<name>/labels/``) are committed to git."""


def _git(project: Path, *args: str) -> None:
    proc = subprocess.run(["git", *args], cwd=project, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ProjectError(f"git {' '.join(args)} (in {project}) failed: {proc.stderr.strip()}")


def init_project(
    project: Path, dataset: str | None, revision: str | None, episodes: str | None
) -> dict[str, Any]:
    """Make ``project`` a project for ``dataset`` (see the module docstring); returns what was done.

    An existing ``params.yaml`` keeps its other sections (only ``dataset`` is set); an existing git
    repository and ``.dvc/`` are kept. ``dataset=None`` makes a project for the built-in sample."""
    from flows.dvc import person_inputs, render_dvc_yaml, run_dvc
    from tasks.dataset.hub import resolve_dataset
    from tasks.params import ParamsError, load_params, parse_params

    project = Path(project).resolve()
    project.mkdir(parents=True, exist_ok=True)
    params_path = project / "params.yaml"
    doc: dict[str, Any] = {}
    if params_path.is_file():
        load_params(params_path)  # a malformed file is reported before anything is changed
        doc = yaml.safe_load(params_path.read_text()) or {}
    section: dict[str, Any] = {}
    if dataset is not None:
        is_path = Path(dataset).expanduser().exists() or not _looks_like_repo_id(dataset)
        if is_path:
            resolve_dataset(dataset, revision)  # a missing folder or a revision on a folder: clear errors
            rel = Path(dataset).expanduser().resolve()
            try:
                section["path"] = rel.relative_to(project).as_posix()
            except ValueError:
                section["path"] = str(rel)
        else:
            section["repo_id"] = dataset
            if revision is not None:
                section["revision"] = revision
        if episodes is not None:
            section["episodes"] = episodes
    elif revision is not None or episodes is not None:
        raise InputError("--revision and --episodes need a DATASET (the sample's size is sample.episodes)")
    doc = {"dataset": section, **{k: v for k, v in doc.items() if k != "dataset"}}
    defaults = Params().model_dump(mode="json")
    for name, values in defaults.items():  # every section written out: DVC records what a stage reads
        if name != "dataset":
            doc.setdefault(name, values)
    try:
        params = parse_params(doc, str(params_path))
    except ParamsError as exc:
        raise ProjectError(str(exc)) from None
    done: list[str] = []
    if not (project / ".git").exists():
        _git(project, "init", "-q")
        done.append("git init")
    if not (project / ".dvc").is_dir():
        run_dvc(project, ["init", "-q"])
        done.append("dvc init")
    gi = project / ".gitignore"
    text = gi.read_text() if gi.is_file() else ""
    missing = [ln for ln in GITIGNORE.splitlines() if ln not in text.splitlines()]
    if missing:
        write_text(gi, text + ("" if not text or text.endswith("\n") else "\n") + "\n".join(missing) + "\n")
    write_text(params_path, yaml.safe_dump(doc, sort_keys=False))
    done.append(f"wrote {params_path.name}")
    seed, keyframes = person_inputs(project, params)
    write_text(project / "dvc.yaml", render_dvc_yaml(params, seed, keyframes, project=project))
    done.append("wrote dvc.yaml")
    return {"project": str(project), "dataset": section or None, "done": done}


def _looks_like_repo_id(text: str) -> bool:
    from tasks.dataset.hub import REPO_ID

    return bool(REPO_ID.match(text))
