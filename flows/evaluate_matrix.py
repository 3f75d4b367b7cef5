"""``espada evaluate matrix``: the policy evaluation matrix as a Prefect flow of cached, resumable cells.

    from flows.evaluate_matrix import run_matrix
    run_matrix(Path("data/eval/matrix"), MatrixSpec(seeds=(0, 1, 2)), params, workers=2)

Three kinds of Prefect task, each a step on the stage contract (:mod:`tasks.evaluate.matrix`) cached
with the one fingerprint policy of :mod:`flows.cache` (key = the step's contract fingerprint and its
destination):

* ``evaluate-sample``: data seed ``k`` of a task, the ``sample`` stage (``<out>/<task>/seed<k>/sample``);
* ``evaluate-labels``: ESPADA's labels of that sample (``.../labels``: relations -> rules seed -> propagate);
* ``evaluate-cell``: one cell (``.../<cell>``): its fingerprint covers its code (the import closure of
  :mod:`tasks.evaluate.matrix` and the compile stage's code), the parameters it depends on
  (:func:`~tasks.evaluate.matrix_plan.key_sections`) and its inputs by content: the sample, the labels,
  and ``original``'s policy (``entropy``) or the base cell's folder (an execution-only variant).

A finished cell is never trained again: Prefect returns its cached result, and should the Prefect record
be gone, a folder whose manifest carries the same fingerprint and whose files still match it is taken
as is. Leftovers of a killed run are removed by the contract's own sweep. An interrupted matrix (killed, rebooted) therefore resumes where it stopped; a cell folder
is published whole or not at all. Cells run in ``workers`` spawned processes (one torch thread each, or
the GPU when there is one), in plan order as their inputs become ready (``entropy`` after its seed's
``original``, an execution-only variant after its base cell); a failed cell is reported and skipped, with
what depends on it, and the rest go on.
After every cell ``status.json`` and the report (:mod:`tasks.evaluate.matrix_report`) are rewritten.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from prefect import Task, flow, task
from prefect.futures import PrefectFuture, as_completed

from flows.cache import FingerprintCachePolicy, published
from tasks.atomic import write_json
from tasks.contract import cache_db, leftovers, prepare, sweep, tidy
from tasks.evaluate.matrix import (
    CELL_FILES,
    CELL_STEP,
    LABELS_STEP,
    Cell,
    MatrixSpec,
    cell_fingerprint,
    cell_params,
    labels_fingerprint,
    make_labels,
    make_sample,
    plan_cells,
    proxy_cell,
    read_cell,
    reused_cell,
    run_cell,
    sample_params,
    step_inputs,
)
from tasks.hashing import hasher
from tasks.locks import output_lock
from tasks.manifest import InputRef, StageManifest, read_manifest
from tasks.params import Params

log = logging.getLogger("espada.evaluate.matrix")

CACHE_DIR = ".espada-cache"
NEEDS_LABELS = ("espada", "uniform2x")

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


def _labels_job(dataset: str, out_dir: str, pjson: dict[str, Any], key: str, refs: list[InputRef]) -> str:
    _worker_logging()
    with output_lock(Path(out_dir)):
        sweep(Path(out_dir))
        return str(make_labels(Path(dataset), Path(out_dir), Params.model_validate(pjson), key, refs))


def _cell_job(
    cell: dict[str, Any],
    dataset: str,
    labels: str | None,
    proxy: str | None,
    out_dir: str,
    pjson: dict[str, Any],
    sjson: dict[str, Any],
    key: str,
    refs: list[InputRef],
) -> dict[str, Any]:
    _worker_logging()
    with output_lock(Path(out_dir)):
        sweep(Path(out_dir))
        return run_cell(
            Cell.from_dict(cell),
            Path(dataset),
            Path(labels) if labels else None,
            Path(proxy) if proxy else None,
            Path(out_dir),
            Params.model_validate(pjson),
            MatrixSpec.model_validate(sjson),
            key,
            refs,
        )


# -- Prefect tasks ------------------------------------------------------------------------------------
def _options(results: Path, name: str, stage: str) -> dict[str, Any]:
    return {
        "name": name,
        "cache_policy": FingerprintCachePolicy(stage=stage),
        "persist_result": True,
        "result_storage": results,
        "result_serializer": "pickle",
    }


def evaluate_sample(name: str, fingerprint: str, out_dir: Path, pjson: dict[str, Any]) -> StageManifest:
    """The ``sample`` stage of one data seed (the contract decides whether it is up to date)."""
    if not published(out_dir, "sample", fingerprint):
        _in_worker(_sample_job, str(out_dir), pjson)
    return read_manifest(out_dir)


def evaluate_labels(
    name: str, fingerprint: str, out_dir: Path, dataset: Path, pjson: dict[str, Any], refs: list[InputRef]
) -> StageManifest:
    if not published(out_dir, LABELS_STEP.name, fingerprint):
        _in_worker(_labels_job, str(dataset), str(out_dir), pjson, fingerprint, refs)
    return read_manifest(out_dir)


def evaluate_cell(
    name: str,
    fingerprint: str,
    out_dir: Path,
    cell: dict[str, Any],
    dataset: Path,
    labels: Path | None,
    proxy: Path | None,
    run: dict[str, Any],
    refs: list[InputRef],
) -> dict[str, Any]:
    """One cell: its published folder when it is current under ``fingerprint``, else trained now. The
    same cell planned by another matrix (other seeds, another frontier grid, the one-cell command of
    ``cells.csv``) has the same fingerprint, so it is not trained again."""
    info = read_cell(out_dir) if published(out_dir, CELL_STEP.name, fingerprint) else None
    if info is not None:
        log.info("cell %s: already published under this key, not trained again", out_dir)
        return info
    args = (str(labels) if labels else None, str(proxy) if proxy else None, str(out_dir))
    return dict(
        _in_worker(_cell_job, cell, str(dataset), *args, run["params"], run["spec"], fingerprint, refs)
    )


@dataclass
class MatrixTasks:
    """The three Prefect tasks of one run (built per run: the result store is only known then)."""

    results: Path
    sample: Task[..., StageManifest] = field(init=False)
    labels: Task[..., StageManifest] = field(init=False)
    cell: Task[..., dict[str, Any]] = field(init=False)

    def __post_init__(self) -> None:
        self.sample = task(**_options(self.results, "evaluate-sample", "sample"))(evaluate_sample)
        self.labels = task(**_options(self.results, "evaluate-labels", LABELS_STEP.name))(evaluate_labels)
        self.cell = task(**_options(self.results, "evaluate-cell", CELL_STEP.name))(evaluate_cell)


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


def cell_inputs(c: Cell, spec: MatrixSpec, root: Path) -> dict[str, Path]:
    """What a cell reads (its manifest's inputs): its seed's sample, the labels (``espada``,
    ``uniform2x``), and ``original``'s policy (``entropy``'s proxy) or, for an execution-only variant,
    its base cell's whole folder (policy, compiled data and loss curve)."""
    sdir = seed_dir(root, c.task, c.seed)
    out = {"sample": sdir / "sample"}
    if c.condition in NEEDS_LABELS:
        out["labels"] = sdir / "labels" / "propagate"
    pc = proxy_cell(c, spec)
    if pc is not None and reused_cell(c, spec) is not None:
        out["base"] = pc.path(root)
    elif pc is not None:
        out["proxy"] = pc.path(root) / "policy.pt"
    return out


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
    write_json(Path(root) / "status.json", doc, indent=1)


def node_dir(root: Path, n: Node) -> Path:
    """The folder a node publishes."""
    if n.cell is not None:
        return n.cell.path(root)
    return seed_dir(root, n.task, n.seed) / n.kind


def sweep_leftovers(root: Path, nodes: list[Node]) -> list[Path]:
    """The contract's sweep (:func:`tasks.contract.tidy`, under each output's lock) of the staging and
    set-aside folders a killed run left beside the nodes' folders; a published folder is never
    touched (one a killed run had set aside is put back). Returns what was swept away or put back."""
    removed = []
    for n in nodes:
        out = node_dir(root, n)
        found = leftovers(out)
        if found:
            tidy(out)
            removed += [p for p in found if not p.exists()]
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
    results = Path(os.environ.get("ESPADA_CACHE", Path(project).resolve() / CACHE_DIR)) / "results"
    tasks = MatrixTasks(results)
    files = hasher(cache_db(root))
    cells = plan_cells(ms, p)
    nodes = build_nodes(cells, ms)
    by_id = {n.id: n for n in nodes}
    started = time.time()
    _POOL_WORKERS = max(1, workers)
    root.mkdir(parents=True, exist_ok=True)
    for d in sweep_leftovers(root, nodes):
        log.info("swept %s (left by a killed run)", d)
    n_cells = len(cells)
    log.info("matrix: %d cells (%d nodes) into %s, %d workers", n_cells, len(nodes), root, workers)
    inflight: dict[PrefectFuture[Any], Node] = {}
    t_start: dict[str, float] = {}

    def submit(n: Node) -> PrefectFuture[Any]:
        sp = sample_params(p, ms, n.task, n.seed)
        sdir = seed_dir(root, n.task, n.seed)
        pjson = sp.model_dump(mode="json")
        if n.kind == "sample":
            fp = prepare("sample", {}, sp, sdir / "sample", files=files).fingerprint
            return tasks.sample.submit("sample", fp, sdir / "sample", pjson)
        if n.kind == "labels":
            refs = step_inputs(LABELS_STEP, {"sample": sdir / "sample"}, root, files)
            fp = labels_fingerprint(sp, refs)
            return tasks.labels.submit(LABELS_STEP.name, fp, sdir / "labels", sdir / "sample", pjson, refs)
        assert n.cell is not None
        c = n.cell
        cp = cell_params(p, ms, c)
        reads = cell_inputs(c, ms, root)
        labels = reads.get("labels")
        pc = proxy_cell(c, ms)
        proxy = pc.path(root) / "policy.pt" if pc is not None else None
        refs = step_inputs(CELL_STEP, reads, root, files)
        fp = cell_fingerprint(c, cp, ms, refs)
        run = {"params": cp.model_dump(mode="json"), "spec": ms.model_dump(mode="json")}
        return tasks.cell.submit(
            CELL_STEP.name, fp, c.path(root), c.as_dict(), sdir / "sample", labels, proxy, run, refs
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
