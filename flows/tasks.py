"""Thin Prefect tasks around :func:`tasks.contract.run_prepared`: every argument and result is plain data.

Tasks take the stage name, input paths, the parameters as JSON, the output folder, the episode subset
and the execution options, and return small dicts (the manifest and how long it took): nothing large
crosses a task boundary, and every runner (threads, processes, Dask, Ray) can ship them. Whether a
stage is up to date is the contract's decision, read from the output folder's manifest; Prefect's
result store only caches the per-shard parts of a fanned-out stage (:mod:`flows.cache`), an
accelerator that lets an interrupted stage resume.

    stage_task.submit(name="compile", inputs={...}, params=params_json, out_dir=str(out), ...)
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

from prefect import task

from flows.cache import ShardCachePolicy, part_dir, record_part
from tasks.contract import Prepared, StageResult, StageRun, prepare, publish, run_prepared
from tasks.execution import execution
from tasks.params import Params, parse_params


def _prepare(
    name: str,
    inputs: dict[str, str | None],
    params: dict[str, Any],
    out_dir: str,
    episodes: list[int] | None,
    origins: dict[str, dict[str, str]] | None,
) -> Prepared:
    return prepare(
        name,
        {k: Path(v) if v else None for k, v in inputs.items()},
        parse_params(params, "params"),
        Path(out_dir),
        episodes,
        origins,
    )


def _finished(run: StageRun, t0: float) -> StageRun:
    """``run`` with the task's own time (preparing included) as the stage's time when it ran."""
    assert run.manifest is not None
    return replace(run, stage_seconds=time.perf_counter() - t0 if run.ran else None)


@task(name="stage", task_run_name="{name}", persist_result=False)
def stage_task(
    name: str,
    inputs: dict[str, str | None],
    params: dict[str, Any],
    out_dir: str,
    episodes: list[int] | None = None,
    origins: dict[str, dict[str, str]] | None = None,
    workers: int = 2,
) -> StageRun:
    """Run one stage through the contract (up-to-date check, staging, manifest, publish)."""
    from flows.artifacts import progress_sink, publish_stage

    t0 = time.perf_counter()
    with execution(workers=workers, progress=False), progress_sink(name):
        run = _finished(run_prepared(_prepare(name, inputs, params, out_dir, episodes, origins)), t0)
    publish_stage(name, run.manifest.to_json() if run.manifest else {}, run.state, out_dir)
    return run


@task(name="stage-shard", task_run_name="{name}-shard-{index}", persist_result=True, result_serializer="json")
def shard_task(
    name: str,
    inputs: dict[str, str | None],
    params: dict[str, Any],
    out_dir: str,
    fingerprint: str,
    index: int,
    episodes: list[int],
    origins: dict[str, dict[str, str]] | None = None,
    workers: int = 1,
    stage_episodes: list[int] | None = None,
) -> dict[str, Any]:
    """One shard's part of a stage: the stage's shard function on ``episodes`` (``stage_episodes``: the
    whole stage's ``--episodes``), into a part folder."""
    t0 = time.perf_counter()
    p = _prepare(name, inputs, params, out_dir, None, origins)
    target = part_dir(p.out_dir, fingerprint, index)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.{os.getpid()}-{uuid.uuid4().hex[:6]}")
    tmp.mkdir()
    from flows.artifacts import progress_sink

    try:
        _fault_delay(name, index, tmp)
        with execution(workers=workers, progress=False), progress_sink(f"{name}-shard-{index}"):
            result: StageResult = p.stage.resolve_shard()(
                type(p.inputs)(p.inputs.paths, tuple(episodes), p.inputs.origins),
                p.params,
                tmp,
                stage_episodes,
            )
        publish(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    record_part(target)
    return {"dir": str(target), "backend": result.backend, "seconds": time.perf_counter() - t0}


def _fault_delay(name: str, index: int, tmp: Path) -> None:
    """``ESPADA_FAULT_SHARD_DELAY=NAME:INDEX:SECONDS`` (the killed-worker tests): shard ``INDEX`` of stage
    ``NAME`` waits in its staging folder (named with its pid), unless an earlier try of it left one."""
    stage, _, rest = os.environ.get("ESPADA_FAULT_SHARD_DELAY", "").partition(":")
    shard, _, seconds = rest.partition(":")
    if stage != name or shard != str(index):
        return
    prefix = tmp.name.rsplit(".", 1)[0]  # .<part name>
    if not any(p != tmp for p in tmp.parent.glob(f"{prefix}.*")):
        time.sleep(float(seconds))


def shard_task_with_cache(store: Path) -> Any:
    """:func:`shard_task` cached in ``store`` on (fingerprint, shard episodes); refreshed when its part
    folder is gone or changed."""
    return shard_task.with_options(
        cache_policy=ShardCachePolicy(),
        result_storage=Path(store) / "results",
    )


@task(name="stage-merge", task_run_name="{name}-merge", persist_result=False)
def merge_task(
    name: str,
    inputs: dict[str, str | None],
    params: dict[str, Any],
    out_dir: str,
    parts: list[dict[str, Any]],
    episodes: list[int] | None = None,
    origins: dict[str, dict[str, str]] | None = None,
) -> StageRun:
    """Merge the shard parts into the stage's staging folder and publish it through the contract."""
    t0 = time.perf_counter()
    p = _prepare(name, inputs, params, out_dir, episodes, origins)
    merge = p.stage.resolve_merge()
    dirs = [Path(part["dir"]) for part in parts]

    def produce(_inputs: Any, view: Params, staging: Path) -> StageResult:
        return merge(dirs, view, staging, parts[0]["backend"] if parts else {})

    run = _finished(run_prepared(p, produce=produce, force=True), t0)
    shutil.rmtree(p.out_dir.parent / f".{p.out_dir.name}.parts", ignore_errors=True)
    from flows.artifacts import publish_stage

    publish_stage(name, run.manifest.to_json() if run.manifest else {}, run.state, out_dir)
    return run
