"""``espada serve``: the pipeline as a scheduled Prefect deployment (``flow.serve``).

    prefect server start --host 127.0.0.1 --port 4200 &
    export PREFECT_API_URL=http://127.0.0.1:4200/api
    espada serve --cron "0 3 * * *"          # or --interval 3600

The serving process registers the deployment ``espada-pipeline/<name>`` with its schedule and runs
each scheduled flow run in a subprocess, one at a time (a run still going when the next is due makes
the next wait on the data folder's lock). The per-process temporary API server cannot schedule runs,
so a real server is required. The task runner chosen here reaches the runs through the environment
(``ESPADA_TASK_RUNNER``, ``ESPADA_WORKERS``, ``ESPADA_DASK_ADDRESS``; see
:func:`flows.pipeline.runner_from_env`).
"""

from __future__ import annotations

import os
from datetime import timedelta
from typing import Any


def serve_pipeline(
    name: str,
    cron: str | None = None,
    interval: float | None = None,
    parameters: dict[str, Any] | None = None,
    runner: str = "threads",
    workers: int = 2,
    dask_address: str | None = None,
) -> None:
    """Register the deployment and serve its scheduled runs until interrupted."""
    os.environ["ESPADA_TASK_RUNNER"] = runner
    os.environ["ESPADA_WORKERS"] = str(workers)
    if dask_address:
        os.environ["ESPADA_DASK_ADDRESS"] = dask_address
    from flows.pipeline import pipeline_flow

    pipeline_flow.serve(
        name=name,
        cron=cron,
        interval=timedelta(seconds=interval) if interval is not None else None,
        parameters=parameters or {},
        description="ESPADA pipeline: sample -> tracks -> relations -> seed_labels -> propagate -> compile",
        tags=["espada"],
        limit=1,
        pause_on_shutdown=False,
    )
