"""The Prefect flows: ``espada-pipeline`` (the whole chain) and one flow per stage.

    sample -> [tracks] -> [relations] -> seed_labels -> propagate -> compile

on the default simulated sample (``sample`` writes ``DATA/01_sample``) or on a user dataset
(``dataset=DIR``: no sample stage; outputs under ``data/<dataset name>/`` unless ``data`` says
otherwise). Stages whose inputs cannot exist are skipped with a reason (:func:`tasks.stages.plan_stages`).

Every stage goes through :func:`tasks.contract.run_prepared` inside a Prefect task (:mod:`flows.tasks`):
up to date by its output folder's manifest (then nothing runs, whoever computed it), else run into a
staging folder and published whole. ``propagate`` and ``compile`` fan out as mapped shard tasks and
a merge task publishes the output (byte-identical to an unsharded run; :mod:`tasks.compile.shards`). A run holds the data folder's lock, writes
a run record (``DATA/.runs/*.json``: timings, states, Prefect overhead) that ``espada report``
renders, and, on the project's own data folder, records the outputs with DVC so ``dvc status`` agrees
with what the flow produced.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from prefect import flow
from prefect.utilities.annotations import unmapped

from flows.plan import DEFAULT_SHARDS, PlannedStage, RunConfig, plan_run, stage_episodes, stage_inputs
from flows.records import finish_run
from flows.tasks import merge_task, shard_task_with_cache, stage_task
from tasks.contract import CACHED, COMPLETED, SKIPPED, Prepared, StageRun, prepare, tidy
from tasks.locks import data_lock
from tasks.params import Params, load_params
from tasks.stages import STAGES

log = logging.getLogger(__name__)


def shard_episodes(episodes: Sequence[int], shards: int) -> list[list[int]]:
    """Contiguous, nearly equal episode shards in order (no empty shard)."""
    eps = sorted(episodes)
    n = max(1, min(shards, len(eps)))
    return [
        [int(e) for e in part] for part in np.array_split(np.asarray(eps, dtype=np.int64), n) if len(part)
    ]


def _call(p: Prepared, params: Params, cfg: RunConfig) -> dict[str, Any]:
    return {
        "name": p.stage.name,
        "inputs": {k: str(v) for k, v in p.inputs.paths.items()},
        "params": params.model_dump(mode="json"),
        "out_dir": str(p.out_dir),
        "episodes": list(p.inputs.episodes) if p.inputs.episodes is not None else None,
        "origins": {k: dict(v) for k, v in p.inputs.origins.items()} or None,
    }


def run_stage_tasks(cfg: RunConfig, p: Prepared, params: Params) -> StageRun:
    """Submit one prepared stage (fanned out over episode shards when it supports them) and wait."""
    name = p.stage.name
    t0 = time.perf_counter()
    call = _call(p, params, cfg)
    tasks: list[dict[str, Any]]
    if p.up_to_date:
        assert p.current is not None
        tidy(p.out_dir)
        done = StageRun(name, CACHED, p.out_dir, manifest=p.current)
        tasks = [{"name": name, "state": CACHED}]
        from flows.artifacts import publish_stage

        publish_stage(name, p.current.to_json(), CACHED, str(p.out_dir))
    elif p.stage.shardable and cfg.shards > 1 and _shard_refusal(p, params) is None:
        from tasks.dataset.reader import DatasetReader

        eps = (
            list(p.inputs.episodes)
            if p.inputs.episodes is not None
            else DatasetReader(p.inputs["dataset"]).episode_indices
        )
        shards = shard_episodes(eps, cfg.shards)
        part = shard_task_with_cache(cfg.cache)
        futures = part.map(
            name=unmapped(name),
            inputs=unmapped(call["inputs"]),
            params=unmapped(call["params"]),
            out_dir=unmapped(call["out_dir"]),
            fingerprint=unmapped(p.fingerprint),
            index=list(range(len(shards))),
            episodes=shards,
            origins=unmapped(call["origins"]),
            workers=unmapped(max(1, cfg.workers // len(shards))),
            stage_episodes=unmapped(call["episodes"]),
        )
        parts = [f.result() for f in futures]
        part_states = [CACHED if f.state.name == "Cached" else COMPLETED for f in futures]
        done = merge_task.submit(parts=parts, **call).result()
        tasks = [
            {"name": f"{name}-shard[{i}]", "episodes": [s[0], s[-1]], "state": st}
            for i, (s, st) in enumerate(zip(shards, part_states, strict=True))
        ]
        tasks.append({"name": f"{name}-merge", "state": COMPLETED})
        ran = [pt["seconds"] for pt, st in zip(parts, part_states, strict=True) if st != CACHED]
        done = replace(done, stage_seconds=(max(ran) if ran else 0.0) + float(done.stage_seconds or 0.0))
    else:
        done = stage_task.submit(**call, workers=cfg.workers).result()
        tasks = [{"name": name, "state": done.state}]
    seconds = time.perf_counter() - t0
    log.info("%s: %s in %.2f s -> %s", name, done.state.lower(), seconds, p.out_dir)
    return replace(done, seconds=seconds, tasks=tasks)


def _shard_refusal(p: Prepared, params: Params) -> str | None:
    """Why this shardable stage runs whole with these parameters (logged), else ``None``."""
    refusal = p.stage.shard_refusal(params)
    if refusal is not None:
        log.info("%s: not sharded (%s)", p.stage.name, refusal)
    return refusal


def execute_pipeline(cfg: RunConfig, params: Params) -> dict[str, Any]:
    """The body of ``espada-pipeline`` (inside a flow run, holding the data folder's lock)."""
    t_start = time.time()
    plan = plan_run(cfg, params)
    runs: list[StageRun] = []
    ran: list[str] = []
    for step in plan.stages:
        if step.reason is not None:
            runs.append(StageRun(step.stage, SKIPPED, reason=step.reason))
            log.info("%s: skipped (%s)", step.stage, step.reason)
            continue
        p = step.prepared or _prepare_now(cfg, params, step, ran)
        runs.append(run_stage_tasks(cfg, p, params))
        ran.append(step.stage)
    record = finish_run(cfg, runs, t_start, "espada-pipeline", _flow_run_id())
    from flows.artifacts import publish_run

    publish_run(record)
    return record


def _prepare_now(cfg: RunConfig, params: Params, step: PlannedStage, ran: list[str]) -> Prepared:
    """Prepare a stage whose inputs did not exist when the run was planned (upstream has run since)."""
    return prepare(
        step.stage,
        stage_inputs(cfg, params, step.stage, ran),
        params,
        cfg.out(step.stage),
        stage_episodes(cfg, params, step.stage),
        origins={"dataset": dict(cfg.origin)} if cfg.origin else None,
    )


def _flow_run_id() -> str:
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    return str(ctx.flow_run.id) if ctx and ctx.flow_run else f"local-{os.getpid()}-{int(time.time())}"


def runner_from_env() -> Any:
    """The task runner named by ``ESPADA_TASK_RUNNER`` (+ ``ESPADA_WORKERS``, ``ESPADA_DASK_ADDRESS``).

    ``espada serve`` sets these: a served deployment's runs load this module afresh in a subprocess,
    so the runner chosen on the command line has to travel through the environment.
    """
    from flows.runners import make_task_runner

    return make_task_runner(
        os.environ.get("ESPADA_TASK_RUNNER", "threads"),
        workers=int(os.environ.get("ESPADA_WORKERS", "2")),
        dask_address=os.environ.get("ESPADA_DASK_ADDRESS") or None,
    )


@flow(name="espada-pipeline", log_prints=False, persist_result=False, task_runner=runner_from_env())
def pipeline_flow(
    project: str = ".",
    dataset: str | None = None,
    data: str | None = None,
    params: str | None = "params.yaml",
    shards: int = DEFAULT_SHARDS,
    record_dvc: bool = True,
    wait: float | None = 0.0,
    episodes: list[int] | None = None,
    overrides: list[str] | None = None,
    workers: int = 2,
    origin: dict[str, str] | None = None,
    project_dataset: bool = False,
) -> dict[str, Any]:
    """sample -> tracks -> relations -> seed_labels -> propagate -> compile, each stage up to date or run."""
    cfg = RunConfig.make(
        project,
        data,
        params,
        dataset,
        shards,
        record_dvc,
        wait,
        episodes,
        overrides or (),
        workers,
        origin,
        project_dataset,
    )
    p = load_params(cfg.params_path, cfg.overrides)
    with data_lock(cfg.data, cfg.wait):
        return execute_pipeline(cfg, p)


def _stage_flow(stage: str) -> Any:
    spec = STAGES[stage]

    def body(
        out: str,
        inputs: dict[str, str] | None = None,
        params: str | None = "params.yaml",
        project: str = ".",
        shards: int = DEFAULT_SHARDS,
        wait: float | None = 0.0,
        episodes: list[int] | None = None,
        overrides: list[str] | None = None,
        workers: int = 2,
    ) -> dict[str, Any]:
        root = Path(project).resolve()
        out_dir = Path(out) if Path(out).is_absolute() else root / out
        cfg = RunConfig.make(
            project, out_dir.parent, params, None, shards, False, wait, episodes, overrides or (), workers
        )
        p = load_params(cfg.params_path, cfg.overrides)
        given = {k: Path(v) if Path(v).is_absolute() else root / v for k, v in (inputs or {}).items() if v}
        t0 = time.time()
        with data_lock(cfg.data, cfg.wait):
            prepared = prepare(stage, given, p, out_dir, episodes)
            run = run_stage_tasks(cfg, prepared, p)
            record = finish_run(cfg, [run], t0, f"espada-{stage}", _flow_run_id())
        from flows.artifacts import publish_run

        publish_run(record)
        return record["stages"][0] | {"record": record["record"]}

    body.__name__ = f"{stage}_flow"
    body.__doc__ = f"The {stage} stage as a flow of its own ({spec.entry})."
    return flow(name=f"espada-{stage.replace('_', '-')}", persist_result=False)(body)


STAGE_FLOWS: dict[str, Any] = {name: _stage_flow(name) for name in STAGES}
