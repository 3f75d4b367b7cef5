"""Run records: what each stage did in one ``espada run`` (``DATA/.runs/<time>-<run id>.json``).

Kept free of Prefect so that a run with nothing to do records itself without importing it.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from flows.dvc_record import record_outputs
from flows.plan import RunConfig
from tasks.contract import StageRun

RUNS = ".runs"


def finish_run(
    cfg: RunConfig, runs: Sequence[StageRun], t_start: float, flow_name: str, run_id: str
) -> dict[str, Any]:
    """Write the metrics (``DATA/metrics.json``, ``DATA/plots/``), record the outputs with DVC when this
    is the project's pipeline, and write the run record."""
    from flows.project import METRICS_MEMO, write_metrics

    if {"propagate", "compile"} <= {r.stage for r in runs if r.out_dir}:  # a whole pipeline's run
        write_metrics(cfg.data, cfg.raw if cfg.dataset is None else None, cfg.cache / METRICS_MEMO)
    dvc = record_outputs(cfg, runs)
    finished = time.time()
    final = next((r.out_dir for r in runs if r.stage == "compile" and r.out_dir), None)
    record: dict[str, Any] = {
        "run_id": run_id,
        "flow": flow_name,
        "started": t_start,
        "finished": finished,
        "process_started": _process_started(),
        "project": str(cfg.project),
        "data": str(cfg.data),
        "dataset": str(cfg.raw),
        "origin": dict(cfg.origin),
        "episodes": list(cfg.episodes) if cfg.episodes is not None else None,
        "overrides": list(cfg.overrides),
        "params": str(cfg.params_path) if cfg.params_path else None,
        "shards": cfg.shards,
        "workers": cfg.workers,
        "stages": [r.to_json() for r in runs],
        "dvc": dvc,
        "final": final,
    }
    record["record"] = str(write_run_record(cfg, record))
    return record


def write_run_record(cfg: RunConfig, record: Mapping[str, Any]) -> Path:
    runs = cfg.data / RUNS
    runs.mkdir(parents=True, exist_ok=True)
    path = runs / f"{time.strftime('%Y%m%d-%H%M%S')}-{record['run_id'][:8]}.json"
    path.write_text(json.dumps(record, indent=2, default=str))
    return path


def _process_started() -> float:
    try:
        import psutil

        return float(psutil.Process().create_time())
    except Exception:  # psutil is a dependency; timing is best effort only
        return time.time()
