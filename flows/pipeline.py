"""The Prefect flows: one per stage and ``espada-pipeline``, the whole chain in one flow.

    sample -> [tracks] -> [relations] -> seed_labels -> propagate -> compile

on the default simulated sample (``sample`` writes ``DATA/01_sample``) or on a user dataset
(``dataset=DIR``: no sample stage; outputs under ``data/<dataset name>/`` unless ``data`` says
otherwise). Stages whose inputs cannot exist are skipped with a reason: ``tracks`` runs only when
``relations.source: camera`` consumes it and a perception backend can produce it; ``relations`` only
when its source exists (simulator positions in ``sim/oracle.parquet``, or tracks).

Every stage is a cached task (:mod:`flows.cache`) that publishes its folder whole
(:mod:`flows.publish`); ``propagate`` fans out as mapped tasks over episode shards written in its temp
area, and a merge task publishes the tables. A run holds the data folder's lock, validates
``params.yaml`` before any stage, writes a run record (``DATA/.runs/*.json``: timings, cache hits,
Prefect overhead) that ``espada report`` renders, and, on the project's own data folder, records
the outputs with DVC (``dvc commit``) so ``dvc status`` agrees with what the flow produced.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
from prefect import flow
from prefect.futures import PrefectFuture
from prefect.utilities.annotations import unmapped

from flows.cache import CacheStore
from flows.dvc import already_recorded, dvc_commit, dvc_stage_names, remember_recorded
from flows.publish import data_lock, sweep, temp_area
from flows.stages import ORDER, SPECS
from flows.tasks import merge_task, stage_task
from tasks.manifest import StageManifest
from tasks.params import Params, load_params

log = logging.getLogger(__name__)

RUNS = ".runs"
CACHE_DIR = ".espada-cache"
DEFAULT_SHARDS = 2


@dataclass(frozen=True)
class RunConfig:
    """Where a run reads and writes. Relative paths are taken from ``project``."""

    project: Path
    data: Path
    params_path: Path | None
    dataset: Path | None = None
    """A user dataset; ``None`` runs the sample stage."""
    shards: int = DEFAULT_SHARDS
    record_dvc: bool = True
    wait: float | None = 0.0
    """Seconds to wait for another run holding the data folder (``None``: forever)."""

    @classmethod
    def make(
        cls,
        project: str | Path = ".",
        data: str | Path | None = None,
        params: str | Path | None = "params.yaml",
        dataset: str | Path | None = None,
        shards: int = DEFAULT_SHARDS,
        record_dvc: bool = True,
        wait: float | None = 0.0,
    ) -> RunConfig:
        root = Path(project).resolve()
        ds = _under(root, dataset) if dataset else None
        if data is None:
            data_dir = root / "data" if ds is None else root / "data" / ds.name
        else:
            data_dir = _under(root, data)
        params_path = _under(root, params) if params else None
        return cls(root, data_dir, params_path, ds, max(1, shards), record_dvc, wait)

    @property
    def cache(self) -> CacheStore:
        return CacheStore(Path(os.environ.get("ESPADA_CACHE", self.project / CACHE_DIR)))

    def out(self, stage: str) -> Path:
        return self.data / SPECS[stage].folder

    @property
    def is_dvc_pipeline(self) -> bool:
        """True when this run produces exactly what ``dvc.yaml`` describes (so DVC may record it)."""
        return (
            self.dataset is None
            and self.data == self.project / "data"
            and self.params_path == self.project / "params.yaml"
            and (self.project / "dvc.yaml").is_file()
        )


def _under(root: Path, p: str | Path) -> Path:
    p = Path(p).expanduser()
    return (p if p.is_absolute() else root / p).resolve()


@dataclass
class StageRun:
    """What one stage did in a run (the run record's rows)."""

    stage: str
    state: str
    """``Completed`` (ran), ``Cached`` (cache hit), ``Skipped`` (not applicable)."""
    out_dir: str | None = None
    reason: str | None = None
    seconds: float = 0.0
    """Wall time the flow waited for the stage (task submission to result)."""
    stage_seconds: float | None = None
    """Time inside the stage function(s) in this run (``None`` on a cache hit)."""
    sha256: str | None = None
    rows: dict[str, int | None] = field(default_factory=dict)
    tasks: list[dict[str, Any]] = field(default_factory=list)
    """Per task (shards, merge): name, state, seconds."""

    @property
    def overhead(self) -> float | None:
        """Orchestration time of the stage: waiting, caching, publishing, Prefect's bookkeeping."""
        return None if self.stage_seconds is None else max(0.0, self.seconds - self.stage_seconds)


# -- planning ---------------------------------------------------------------------------------------
def oracle_rows(dataset: Path | None, params: Params) -> tuple[bool, bool]:
    """Whether the dataset's ``sim/oracle.parquet`` has (world rows, camera rows).

    For the sample not yet generated the answer follows from ``params.sample`` (world positions
    always, camera rows when rendered).
    """
    if dataset is None:
        return True, params.sample.render != "none"
    path = Path(dataset) / "sim" / "oracle.parquet"
    if not path.is_file():
        return False, False
    cams = pq.read_table(path, columns=["camera"]).column("camera")
    world = pc.sum(pc.equal(cams, "world")).as_py() or 0
    return world > 0, world < len(cams)


def plan_stages(dataset: Path | None, params: Params) -> dict[str, str | None]:
    """Each stage in order, with ``None`` when it runs or the reason it is skipped."""
    world, camera = oracle_rows(dataset, params)
    need_tracks = params.relations.source == "camera"
    plan: dict[str, str | None] = {}
    plan["sample"] = None if dataset is None else "a user dataset was given"
    if not need_tracks:
        plan["tracks"] = "relations.source is 'world': simulator positions need no tracking"
    elif params.tracks.backend == "oracle" and not camera:
        plan["tracks"] = (
            "tracks.backend is 'oracle' but the dataset has no per-camera simulator masks "
            "(sim/oracle.parquet camera rows; sample with render: top) and no perception backend is set"
        )
    else:
        plan["tracks"] = None
    if params.relations.source == "world":
        plan["relations"] = None if world else "the dataset has no sim/oracle.parquet world positions"
    else:
        plan["relations"] = (
            None if plan["tracks"] is None else "relations.source is 'camera' and tracks are skipped"
        )
    plan["seed_labels"] = None
    plan["propagate"] = None
    plan["compile"] = None
    return plan


def shard_episodes(episodes: Sequence[int], shards: int) -> list[tuple[int, ...]]:
    """Contiguous, nearly equal episode shards in order (no empty shard)."""
    eps = sorted(episodes)
    n = max(1, min(shards, len(eps)))
    return [
        tuple(int(e) for e in part)
        for part in np.array_split(np.asarray(eps, dtype=np.int64), n)
        if len(part)
    ]


# -- running stages ---------------------------------------------------------------------------------
def _state(fut: PrefectFuture[Any]) -> str:
    state = fut.state
    return "Cached" if state.name == "Cached" else str(state.name)


def _seconds(m: StageManifest) -> float:
    return float(m.metrics.get("call_seconds", m.finished - m.started))


def _stage_seconds(
    shards: Sequence[tuple[StageManifest, str]], last: tuple[StageManifest, str]
) -> float | None:
    """Time spent inside stage code in this run: the slowest shard that ran (they run side by side)
    plus the merge (or the single task); ``None`` when everything came from the cache."""
    ran = [_seconds(m) for m, state in shards if state != "Cached"]
    total = max(ran) if ran else 0.0
    if last[1] != "Cached":
        total += _seconds(last[0])
    elif not ran:
        return None
    return total


def run_stage(
    cfg: RunConfig,
    stage: str,
    inputs: Mapping[str, Path | None],
    params: Params,
    out_dir: Path | None = None,
) -> tuple[StageManifest, StageRun]:
    """Submit one stage (fanned out over episode shards when it supports them) and wait for it."""
    spec = SPECS[stage]
    out_dir = Path(out_dir) if out_dir is not None else cfg.out(stage)
    sections = spec.sections(params)
    store = cfg.cache
    t0 = time.perf_counter()
    if spec.shardable and cfg.shards > 1:
        from tasks.dataset.reader import DatasetReader

        dataset = inputs["dataset"]
        assert dataset is not None
        shards = shard_episodes(DatasetReader(dataset).episode_indices, cfg.shards)
        shard_root = temp_area(out_dir) / "shards"
        dirs = [shard_root / f"{i:03d}-e{eps[0]}-{eps[-1]}" for i, eps in enumerate(shards)]
        part_task = stage_task(spec, store, name=f"{stage}-shard")
        futures = part_task.map(
            inputs=unmapped(dict(inputs)), out_dir=dirs, sections=unmapped(sections), episodes=shards
        )
        parts = [f.result() for f in futures]
        part_states = [_state(f) for f in futures]
        merge = merge_task(spec, store).submit(parts=parts, part_dirs=dirs, out_dir=out_dir)
        manifest = merge.result()
        merge_state = _state(merge)
        for stale in shard_root.iterdir():
            if stale not in dirs and stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
        tasks = [
            {"name": f"{stage}-shard[{i}]", "episodes": [s[0], s[-1]], "state": st}
            for i, (s, st) in enumerate(zip(shards, part_states, strict=True))
        ]
        tasks.append({"name": f"{stage}-merge", "state": merge_state})
        states = [*part_states, merge_state]
        state = "Cached" if all(s == "Cached" for s in states) else "Completed"
        stage_s = _stage_seconds(list(zip(parts, part_states, strict=True)), (manifest, merge_state))
    else:
        fut = stage_task(spec, store).submit(inputs=dict(inputs), out_dir=out_dir, sections=sections)
        manifest = fut.result()
        state = _state(fut)
        tasks = [{"name": stage, "state": state}]
        stage_s = _stage_seconds([], (manifest, state))
    seconds = time.perf_counter() - t0
    record = StageRun(
        stage,
        state,
        str(out_dir),
        seconds=seconds,
        stage_seconds=stage_s,
        sha256=manifest.sha256,
        rows={o.path: o.rows for o in manifest.outputs if o.rows is not None},
        tasks=tasks,
    )
    log.info("%s: %s in %.2f s -> %s", stage, state.lower(), seconds, out_dir)
    return manifest, record


def stage_inputs(stage: str, raw: Path, outs: Mapping[str, Path]) -> dict[str, Path | None]:
    """The input paths of ``stage``: the raw dataset and the folders of upstream stages that ran."""
    spec = SPECS[stage]
    inputs: dict[str, Path | None] = {}
    for name in spec.inputs:
        if name == "dataset":
            inputs[name] = raw
        elif name in outs:
            inputs[name] = outs[name]
        elif name in spec.optional:
            inputs[name] = None
        else:
            raise ValueError(f"stage {stage!r} needs the output of {name!r}, which did not run")
    return inputs


def _record_dvc(cfg: RunConfig, runs: Sequence[StageRun]) -> dict[str, Any]:
    ran = [r.stage for r in runs if r.state != "Skipped"]
    if not cfg.record_dvc:
        return {"recorded": False, "reason": "disabled (--no-dvc)"}
    if not cfg.is_dvc_pipeline:
        return {
            "recorded": False,
            "reason": "not the project's dvc.yaml pipeline (user dataset, data folder or params)",
        }
    declared = dvc_stage_names(cfg.project / "dvc.yaml")
    missing = [s for s in ran if s not in declared]
    if missing:
        return {
            "recorded": False,
            "reason": f"dvc.yaml has no stage(s) {missing}; regenerate it with 'espada dvc-yaml'",
        }
    hashes = {r.stage: r.sha256 for r in runs if r.state != "Skipped"}
    if all(r.state in ("Cached", "Skipped") for r in runs) and already_recorded(cfg.project, hashes):
        return {
            "recorded": True,
            "stages": ran,
            "seconds": 0.0,
            "note": "unchanged since the last dvc commit",
        }
    t0 = time.perf_counter()
    dvc_commit(cfg.project, ran)
    remember_recorded(cfg.project, hashes)
    return {"recorded": True, "stages": ran, "seconds": round(time.perf_counter() - t0, 3)}


def write_run_record(cfg: RunConfig, record: Mapping[str, Any]) -> Path:
    runs = cfg.data / RUNS
    runs.mkdir(parents=True, exist_ok=True)
    path = runs / f"{time.strftime('%Y%m%d-%H%M%S')}-{record['run_id'][:8]}.json"
    path.write_text(json.dumps(record, indent=2, default=str))
    return path


def _flow_run_id() -> str:
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    return str(ctx.flow_run.id) if ctx and ctx.flow_run else f"local-{os.getpid()}-{int(time.time())}"


def _process_started() -> float:
    try:
        import psutil

        return float(psutil.Process().create_time())
    except Exception:  # psutil is a dependency; timing is best effort only
        return time.time()


def execute_pipeline(cfg: RunConfig, params: Params) -> dict[str, Any]:
    """The body of ``espada-pipeline`` (inside a flow run, holding the data folder's lock)."""
    t_start = time.time()
    plan = plan_stages(cfg.dataset, params)
    removed = sweep(cfg.data, [s.folder for s in SPECS.values()])
    outs: dict[str, Path] = {}
    manifests: dict[str, StageManifest] = {}
    runs: list[StageRun] = []
    raw = cfg.dataset if cfg.dataset is not None else cfg.out("sample")
    for stage in ORDER:
        reason = plan[stage]
        if reason is not None:
            runs.append(StageRun(stage, "Skipped", reason=reason))
            log.info("%s: skipped (%s)", stage, reason)
            continue
        inputs = stage_inputs(stage, raw, outs)
        manifest, stage_run = run_stage(cfg, stage, inputs, params)
        outs[stage], manifests[stage] = cfg.out(stage), manifest
        runs.append(stage_run)
    dvc = _record_dvc(cfg, runs)
    finished = time.time()
    record: dict[str, Any] = {
        "run_id": _flow_run_id(),
        "flow": "espada-pipeline",
        "started": t_start,
        "finished": finished,
        "process_started": _process_started(),
        "project": str(cfg.project),
        "data": str(cfg.data),
        "dataset": str(raw),
        "params": str(cfg.params_path) if cfg.params_path else None,
        "shards": cfg.shards,
        "swept_leftovers": removed,
        "stages": [asdict(r) | {"overhead": r.overhead} for r in runs],
        "dvc": dvc,
        "final": str(outs["compile"]) if "compile" in outs else None,
    }
    record["record"] = str(write_run_record(cfg, record))
    return record


def load_run_params(cfg: RunConfig) -> Params:
    """``params.yaml`` parsed (and validated) before any stage runs; raises ``ParamsError`` naming the key."""
    return load_params(cfg.params_path)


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
) -> dict[str, Any]:
    """sample -> tracks -> relations -> seed_labels -> propagate -> compile, cached stage by stage."""
    cfg = RunConfig.make(project, data, params, dataset, shards, record_dvc, wait)
    p = load_run_params(cfg)
    with data_lock(cfg.data, cfg.wait):
        return execute_pipeline(cfg, p)


def _stage_flow(stage: str) -> Any:
    spec = SPECS[stage]

    def body(
        out: str,
        inputs: dict[str, str] | None = None,
        params: str | None = "params.yaml",
        project: str = ".",
        shards: int = DEFAULT_SHARDS,
        wait: float | None = 0.0,
    ) -> dict[str, Any]:
        out_dir = _under(Path(project).resolve(), out)
        cfg = RunConfig.make(project, out_dir.parent, params, None, shards, False, wait)
        p = load_run_params(cfg)
        given = {k: _under(cfg.project, v) for k, v in (inputs or {}).items() if v}
        unknown = sorted(set(given) - set(spec.inputs))
        if unknown:
            raise ValueError(f"stage {stage!r} takes inputs {list(spec.inputs)}; got unknown {unknown}")
        paths: dict[str, Path | None] = {}
        for name in spec.inputs:
            if name not in given and name not in spec.optional:
                raise ValueError(f"stage {stage!r} needs input {name!r} ({spec.option(name)} DIR)")
            paths[name] = given.get(name)
        with data_lock(cfg.data, cfg.wait):
            sweep(cfg.data, [spec.folder, out_dir.name])
            manifest, record = run_stage(cfg, stage, paths, p, out_dir)
        return asdict(record) | {"overhead": record.overhead, "manifest": manifest.to_json()}

    body.__name__ = f"{stage}_flow"
    body.__doc__ = f"The {stage} stage as a flow of its own ({spec.function})."
    return flow(name=f"espada-{stage.replace('_', '-')}", persist_result=False)(body)


STAGE_FLOWS: dict[str, Any] = {name: _stage_flow(name) for name in ORDER}
