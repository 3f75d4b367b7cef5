"""``espada evaluate matrix``: the policy evaluation matrix as a Prefect flow of cached, resumable cells.

    from flows.evaluate_matrix import run_matrix
    run_matrix(Path("data/eval/matrix"), MatrixSpec(seeds=(0, 1, 2)), params, workers=2)

Three kinds of Prefect task, each cached with :class:`ContentCachePolicy` (key = the *content* of its
input folders and files, the parameters it reads, its code version and its destination):

* ``evaluate-sample``: data seed ``k`` of a task, a freshly generated sample (``<out>/<task>/seed<k>/sample``);
* ``evaluate-labels``: ESPADA's labels of that sample (``.../labels``: relations -> rules seed -> propagate);
* ``evaluate-cell``: one cell of :mod:`tasks.evaluate.matrix` (``.../<cell>``): its key covers the sample
  (and labels, and for ``entropy`` the ``original`` cell's policy) by content, ``evaluate`` and ``compile``
  params, the precision, and the code of :data:`tasks.evaluate.matrix.CELL_CODE` and the compile stage.

A finished cell is never trained again: Prefect returns its cached result, and should the Prefect record
be gone, a cell folder whose ``cell.json`` carries the same key and whose files still match its manifest
is taken as is. An interrupted matrix (killed, rebooted) therefore resumes where it stopped; a cell folder
is published whole or not at all. Cells run in ``workers`` spawned processes (one torch thread each, or
the GPU when there is one), in plan order as their inputs become ready (``entropy`` after its seed's
``original``, an execution-only variant after its base cell); a failed cell is reported and skipped, with
what depends on it, and the rest go on.
After every cell ``status.json`` and the report (:mod:`tasks.evaluate.matrix_report`) are rewritten.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from prefect import Task, flow, task
from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext
from prefect.futures import PrefectFuture, as_completed
from pydantic import BaseModel

from tasks.evaluate.matrix import (
    CELL_CODE,
    CELL_FILES,
    CELL_STAGES,
    LABEL_STAGES,
    LABELS_CODE,
    Cell,
    MatrixSpec,
    cell_params,
    code_version,
    key_sections,
    make_labels,
    make_sample,
    plan_cells,
    proxy_cell,
    read_cell,
    run_cell,
    sample_params,
)
from tasks.hashing import FileHasher, hasher
from tasks.manifest import ManifestError, StageManifest, read_manifest
from tasks.params import Params

log = logging.getLogger("espada.evaluate.matrix")

CACHE_DIR = ".espada-cache"
SAMPLE_CODE = ("tasks/evaluate/matrix.py",)
"""Besides the ``sample`` stage's own code: the code that runs it for the matrix (:func:`make_sample`)."""
NEEDS_LABELS = ("espada", "uniform2x")
KEY_FILE = ".espada-key"

_POOL: ProcessPoolExecutor | None = None
_POOL_WORKERS = 1


def _setup_worker() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _pool() -> ProcessPoolExecutor:
    global _POOL
    if _POOL is None:
        # A fresh process per job (max_tasks_per_child=1): no state leaks from one cell into the next.
        _POOL = ProcessPoolExecutor(
            _POOL_WORKERS, mp_context=get_context("spawn"), initializer=_setup_worker, max_tasks_per_child=1
        )
    return _POOL


def _shutdown_pool(kill: bool = False) -> None:
    """Stop the workers; ``kill``: at once (an interrupted run: the cells in progress are lost, their
    temporary folders swept by the next run), else after their jobs."""
    global _POOL
    if _POOL is not None:
        if kill:
            for proc in list(getattr(_POOL, "_processes", {}).values()):
                proc.terminate()
        _POOL.shutdown(wait=not kill, cancel_futures=True)
        _POOL = None


def _in_worker(fn: Callable[..., Any], *args: Any) -> Any:
    return _pool().submit(fn, *args).result()


def _worker_logging() -> None:
    """Training progress of ``tasks.*`` on the worker's stderr (the run's log). Importing Prefect in the
    worker configures the root logger at WARNING, so ``tasks`` gets a handler of its own."""
    import sys

    logger = logging.getLogger("tasks")
    if not any(getattr(h, "_espada", False) for h in logger.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s", "%H:%M:%S"))
        h._espada = True  # type: ignore[attr-defined]
        logger.addHandler(h)
    logger.setLevel(logging.INFO)
    logger.propagate = False


# -- jobs, run in a worker process (arguments as plain data) ---------------------------------------
def _sample_job(out_dir: str, pjson: dict[str, Any]) -> str:
    _worker_logging()
    return str(make_sample(Path(out_dir), Params.model_validate(pjson)))


def _labels_job(dataset: str, out_dir: str, pjson: dict[str, Any], key: str) -> str:
    _worker_logging()
    return str(make_labels(Path(dataset), Path(out_dir), Params.model_validate(pjson), key))


def _cell_job(
    cell: dict[str, Any],
    dataset: str,
    labels: str | None,
    proxy: str | None,
    out_dir: str,
    pjson: dict[str, Any],
    sjson: dict[str, Any],
    key: str,
) -> dict[str, Any]:
    _worker_logging()
    return run_cell(
        Cell.from_dict(cell),
        Path(dataset),
        Path(labels) if labels else None,
        Path(proxy) if proxy else None,
        Path(out_dir),
        Params.model_validate(pjson),
        MatrixSpec.model_validate(sjson),
        key,
    )


# -- content-keyed caching ---------------------------------------------------------------------------
@dataclass(frozen=True)
class CacheStore:
    """Where the matrix keeps Prefect's results and its hash memo (``<project>/.espada-cache``)."""

    root: Path

    @property
    def results(self) -> Path:
        return self.root / "results"

    @property
    def hasher(self) -> FileHasher:
        return hasher(self.root / "hashes.sqlite")


def value_hash(value: Any, files: FileHasher) -> Any:
    """A JSON-able fingerprint of a task argument: contents for paths, values for the rest."""
    if isinstance(value, Path):
        return {"sha256": files.tree(value)} if value.exists() else {"absent": True}
    if isinstance(value, BaseModel):
        return {type(value).__name__: value.model_dump(mode="json")}
    if isinstance(value, dict):
        return {str(k): value_hash(v, files) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [value_hash(v, files) for v in value]
    if value is None or isinstance(value, str | int | float | bool):
        return value
    raise TypeError(f"cannot key a matrix task on an argument of type {type(value).__name__}")


@dataclass
class ContentCachePolicy(CachePolicy):
    """Key = the task's arguments by content (paths hashed), its code version and its destination.

    A record whose folder is no longer published under its key (deleted, edited, rebuilt under another
    key) is dropped when the key is computed, so Prefect runs the task again (a *refresh*) instead of
    returning a result that describes files that are gone. Prefect's stock policies would not do:
    ``INPUTS`` hashes a ``Path`` as its string and ``TASK_SOURCE`` sees only the task's own body.
    """

    store: CacheStore | None = None
    stage: str = ""
    code: str = ""
    out_param: str = "out_dir"
    ignore: tuple[str, ...] = ()
    """Arguments that are not part of the key: how to run the task, not what its result depends on."""

    def key_for(self, inputs: dict[str, Any]) -> str:
        assert self.store is not None, "ContentCachePolicy needs a CacheStore"
        files = self.store.hasher
        doc = {
            "stage": self.stage,
            "code": self.code,
            "inputs": {
                name: (str(Path(v).resolve()) if name == self.out_param else value_hash(v, files))
                for name, v in sorted(inputs.items())
                if name not in self.ignore
            },
        }
        return f"{self.stage}-" + hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        key = self.key_for(inputs)
        assert self.store is not None
        record = self.store.results / key
        if record.exists() and not _published(Path(inputs[self.out_param]), key, self.store):
            record.unlink(missing_ok=True)
        return key


# -- Prefect tasks ------------------------------------------------------------------------------------
def _options(store: CacheStore, policy: ContentCachePolicy, name: str) -> dict[str, Any]:
    return {
        "name": name,
        "cache_policy": policy,
        "persist_result": True,
        "result_storage": store.results,
        "result_serializer": "pickle",
    }


def _intact(out_dir: Path, store: CacheStore) -> bool:
    """Every output its manifest lists is there with the hash the manifest recorded."""
    try:
        man = read_manifest(out_dir)
    except ManifestError:
        return False
    for o in man.outputs:
        p = Path(out_dir) / o.path
        if not p.exists() or store.hasher.tree(p) != o.sha256:
            return False
    return True


def _published(out_dir: Path, key: str, store: CacheStore) -> bool:
    """``out_dir`` was published under ``key`` (its key file says so) and is still intact.

    Prefect's record may be gone (a cleared cache) while the folder is fine: then nothing is rebuilt.
    The key file is a dot-file, so it is not part of the folder's content hash.
    """
    f = Path(out_dir) / KEY_FILE
    if f.is_file() and f.read_text() == key:
        return _intact(out_dir, store)
    info = read_cell(out_dir)  # a cell records its key in cell.json
    return info is not None and info.get("key") == key and _intact(out_dir, store)


@dataclass
class MatrixTasks:
    """The three Prefect tasks of one run (built per run: the cache store is only known then)."""

    store: CacheStore
    sample: Task[..., StageManifest] = field(init=False)
    labels: Task[..., StageManifest] = field(init=False)
    cell: Task[..., dict[str, Any]] = field(init=False)

    def __post_init__(self) -> None:
        store = self.store
        sample_policy = ContentCachePolicy(
            store=store, stage="evaluate-sample", code=code_version(SAMPLE_CODE, ("sample",))
        )
        labels_policy = ContentCachePolicy(
            store=store, stage="evaluate-labels", code=code_version(LABELS_CODE, LABEL_STAGES)
        )
        # A cell's key is its data (by content), ``sections`` (:func:`key_sections`: every parameter its
        # result depends on) and its code; ``run`` (the whole params and matrix spec it runs with) is
        # left out, so the same cell planned by another matrix (other seeds, another frontier grid, the
        # one-cell command of cells.csv) is the same cell and is not trained again.
        cell_policy = ContentCachePolicy(
            store=store, stage="evaluate-cell", code=code_version(CELL_CODE, CELL_STAGES), ignore=("run",)
        )

        def evaluate_sample(sections: dict[str, BaseModel], out_dir: Path) -> StageManifest:
            key = sample_policy.key_for({"sections": sections, "out_dir": out_dir})
            if not _published(out_dir, key, store):
                p = Params().model_copy(update=dict(sections))
                _in_worker(_sample_job, str(out_dir), p.model_dump(mode="json"))
                (Path(out_dir) / KEY_FILE).write_text(key)
            man = read_manifest(out_dir)
            return man

        def evaluate_labels(dataset: Path, sections: dict[str, BaseModel], out_dir: Path) -> StageManifest:
            key = labels_policy.key_for({"dataset": dataset, "sections": sections, "out_dir": out_dir})
            if not _published(out_dir, key, store):
                p = Params().model_copy(update=dict(sections))
                _in_worker(_labels_job, str(dataset), str(out_dir), p.model_dump(mode="json"), key)
                (Path(out_dir) / KEY_FILE).write_text(key)
            man = read_manifest(out_dir)
            return man

        def evaluate_cell(
            cell: dict[str, Any],
            dataset: Path,
            labels: Path | None,
            proxy: Path | None,
            sections: dict[str, Any],
            run: dict[str, Any],
            out_dir: Path,
        ) -> dict[str, Any]:
            inputs = {
                "cell": cell,
                "dataset": dataset,
                "labels": labels,
                "proxy": proxy,
                "sections": sections,
                "run": run,
                "out_dir": out_dir,
            }
            key = cell_policy.key_for(inputs)
            info = read_cell(out_dir)
            if info is not None and info.get("key") == key and _intact(out_dir, store):
                log.info("cell %s: already published under this key, not trained again", out_dir)
            else:
                info = _in_worker(
                    _cell_job,
                    cell,
                    str(dataset),
                    str(labels) if labels else None,
                    str(proxy) if proxy else None,
                    str(out_dir),
                    run["params"],
                    run["spec"],
                    key,
                )
            return dict(info)

        self.sample = task(**_options(store, sample_policy, "evaluate-sample"))(evaluate_sample)
        self.labels = task(**_options(store, labels_policy, "evaluate-labels"))(evaluate_labels)
        self.cell = task(**_options(store, cell_policy, "evaluate-cell"))(evaluate_cell)


# -- the plan as a small DAG ---------------------------------------------------------------------------
@dataclass
class Node:
    id: str
    kind: str  # sample | labels | cell
    deps: list[str]
    cell: Cell | None = None
    task: str = ""
    seed: int = 0
    state: str = "pending"  # pending | running | done | cached | failed | skipped
    reason: str | None = None
    seconds: float | None = None
    result: Any = None


def run_order(cells: list[Cell], spec: MatrixSpec) -> list[Cell]:
    """Data seed by data seed: a seed's matrix cells, then its frontier cells, then the next seed, so
    that a matrix cut short has complete seeds of both (the plan's order within each part is kept)."""
    frontier = {c for c in cells if c.factors is not None}
    return sorted(cells, key=lambda c: (c.seed, c in frontier))


def build_nodes(cells: list[Cell], spec: MatrixSpec) -> list[Node]:
    """Sample and labels nodes inserted before the first cell that needs them; cells in
    :func:`run_order`."""
    nodes: dict[str, Node] = {}
    for c in run_order(cells, spec):
        sid, lid = f"sample:{c.task}/seed{c.seed}", f"labels:{c.task}/seed{c.seed}"
        if sid not in nodes:
            nodes[sid] = Node(sid, "sample", [], task=c.task, seed=c.seed)
        deps = [sid]
        if c.condition in NEEDS_LABELS:
            if lid not in nodes:
                nodes[lid] = Node(lid, "labels", [sid], task=c.task, seed=c.seed)
            deps.append(lid)
        proxy = proxy_cell(c, spec)  # entropy's original, or the base an execution-only variant re-rolls
        if proxy is not None:
            deps.append(cell_id(proxy))
        nodes[cell_id(c)] = Node(cell_id(c), "cell", deps, cell=c, task=c.task, seed=c.seed)
    return list(nodes.values())


def cell_id(c: Cell) -> str:
    return f"{c.task}/seed{c.seed}/{c.name}"


def seed_dir(root: Path, task_name: str, seed: int) -> Path:
    return Path(root) / task_name / f"seed{seed}"


# -- the flow ------------------------------------------------------------------------------------------
def write_status(root: Path, nodes: list[Node], started: float) -> None:
    doc = {
        "pid": os.getpid(),
        "started": started,
        "updated": time.time(),
        "cells": {
            n.id: {"state": n.state, "reason": n.reason, "seconds": n.seconds}
            for n in nodes
            if n.kind == "cell"
        },
        "inputs": {n.id: {"state": n.state, "reason": n.reason} for n in nodes if n.kind != "cell"},
    }
    tmp = Path(root) / f".status.json.tmp-{os.getpid()}"
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, Path(root) / "status.json")


_TMP = re.compile(r"^\.(?P<name>.+)\.(tmp|old)-(?P<pid>\d+)-[0-9a-f]{8}$")


def sweep_leftovers(root: Path) -> list[Path]:
    """Remove temporary folders of cells, samples and labels whose writer process is gone (a killed
    run leaves them; a published folder is never touched). Returns what was removed."""
    import shutil

    removed = []
    for d in Path(root).glob("*/seed*/.*"):
        m = _TMP.match(d.name)
        if not m or not d.is_dir():
            continue
        try:
            os.kill(int(m["pid"]), 0)
            continue  # its writer is alive
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(d, ignore_errors=True)
        removed.append(d)
    return removed


def _report(root: Path, spec: MatrixSpec, p: Params) -> None:
    from tasks.evaluate.matrix_report import write_report

    try:
        write_report(root, spec, p)
    except Exception:  # a report bug must not stop the matrix; the cells are what matter
        log.exception("matrix report failed (the cells are unaffected)")


@flow(name="espada-evaluate-matrix", persist_result=False, log_prints=False)
def matrix_flow(
    out: str, spec: dict[str, Any], params: dict[str, Any], project: str = ".", workers: int = 2
) -> dict[str, Any]:
    """Run (or resume) the matrix ``spec`` into ``out``; returns the state of every cell."""
    global _POOL_WORKERS
    root = Path(out).resolve()
    ms = MatrixSpec.model_validate(spec)
    p = Params.model_validate(params)
    store = CacheStore(Path(os.environ.get("ESPADA_CACHE", Path(project).resolve() / CACHE_DIR)))
    tasks = MatrixTasks(store)
    cells = plan_cells(ms, p)
    nodes = build_nodes(cells, ms)
    by_id = {n.id: n for n in nodes}
    started = time.time()
    _POOL_WORKERS = max(1, workers)
    root.mkdir(parents=True, exist_ok=True)
    for d in sweep_leftovers(root):
        log.info("removed %s (left by a killed run)", d)
    n_cells = len(cells)
    log.info("matrix: %d cells (%d nodes) into %s, %d workers", n_cells, len(nodes), root, workers)
    inflight: dict[PrefectFuture[Any], Node] = {}
    t_start: dict[str, float] = {}

    def submit(n: Node) -> PrefectFuture[Any]:
        sp = sample_params(p, ms, n.task, n.seed)
        sdir = seed_dir(root, n.task, n.seed)
        if n.kind == "sample":
            return tasks.sample.submit({"sample": sp.sample}, sdir / "sample")
        if n.kind == "labels":
            sections = {"relations": sp.relations, "seed_labels": sp.seed_labels, "propagate": sp.propagate}
            return tasks.labels.submit(sdir / "sample", sections, sdir / "labels")
        assert n.cell is not None
        c = n.cell
        cp = cell_params(p, ms, c)
        labels = sdir / "labels" / "propagate" if c.condition in NEEDS_LABELS else None
        pc = proxy_cell(c, ms)
        proxy = pc.path(root) / "policy.pt" if pc is not None else None
        run = {"params": cp.model_dump(mode="json"), "spec": ms.model_dump(mode="json")}
        return tasks.cell.submit(
            c.as_dict(), sdir / "sample", labels, proxy, key_sections(c, cp, ms), run, c.path(root)
        )

    interrupted = True
    try:
        write_status(root, nodes, started)
        while True:
            for n in nodes:
                if n.state != "pending" or len(inflight) >= workers:
                    continue
                dep_states = [by_id[d].state for d in n.deps]
                if any(s in ("failed", "skipped") for s in dep_states):
                    n.state, n.reason = (
                        "skipped",
                        "an input failed: "
                        + ", ".join(d for d in n.deps if by_id[d].state in ("failed", "skipped")),
                    )
                    continue
                if all(s in ("done", "cached") for s in dep_states):
                    n.state = "running"
                    t_start[n.id] = time.perf_counter()
                    inflight[submit(n)] = n
                    log.info("start %s", n.id)
            write_status(root, nodes, started)
            if not inflight:
                break
            fut = next(as_completed(list(inflight)))
            n = inflight.pop(fut)
            n.seconds = round(time.perf_counter() - t_start[n.id], 1)
            try:
                n.result = fut.result()
                n.state = "cached" if getattr(fut.state, "name", "") == "Cached" else "done"
            except Exception as exc:  # one failed cell does not stop the others
                n.state, n.reason = "failed", f"{type(exc).__name__}: {exc}"[:500]
                log.error("%s failed: %s", n.id, n.reason)
            if n.kind == "cell":
                finished = sum(m.kind == "cell" and m.state in ("done", "cached", "failed") for m in nodes)
                ok = n.result if n.state in ("done", "cached") else None
                log.info(
                    "cell %d/%d %s: %s%s in %.0f s",
                    finished,
                    n_cells,
                    n.id,
                    n.state,
                    f" ({ok['successes']}/{ok['rollouts']} successes, K'={ok['chunk_size']})" if ok else "",
                    n.seconds,
                )
                write_status(root, nodes, started)
                _report(root, ms, p)
        interrupted = False
    finally:
        _shutdown_pool(kill=interrupted)
        for n in nodes:
            if interrupted and n.state == "running":
                n.state, n.reason = "pending", "interrupted"
        write_status(root, nodes, started)
    _report(root, ms, p)
    return {
        n.id: {"state": n.state, "reason": n.reason, "seconds": n.seconds} for n in nodes if n.kind == "cell"
    }


def run_matrix(
    out: Path, spec: MatrixSpec, params: Params, workers: int = 2, project: Path = Path(".")
) -> dict[str, Any]:
    """Hold ``out``'s lock and run :func:`matrix_flow` (the CLI's entry point) under this process's own
    temporary Prefect server when no ``PREFECT_API_URL`` is set: it dies with the matrix even when that
    is SIGKILLed (Prefect's own is stopped at a clean exit only, and stayed listening after a kill)."""
    from flows.commands import start_temporary_server, stop_temporary_server
    from tasks.errors import InputError
    from tasks.locks import data_lock

    if params.evaluate.profile != "cpu":
        raise InputError(
            "espada evaluate matrix trains the state ACT (evaluate.profile: cpu); on a machine with a GPU it "
            f"trains there. Got evaluate.profile: {params.evaluate.profile}"
        )
    with data_lock(Path(out), 0.0):
        server = start_temporary_server()
        try:
            return dict(
                matrix_flow(
                    str(out),
                    spec.model_dump(mode="json"),
                    params.model_dump(mode="json"),
                    str(project),
                    workers,
                )
            )
        finally:
            stop_temporary_server(server)


__all__ = ["CELL_FILES", "MatrixTasks", "build_nodes", "matrix_flow", "run_matrix"]
