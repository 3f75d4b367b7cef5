"""The task runner, chosen at run time: threads (default), processes, Dask or Ray.

    runner = make_task_runner("dask", workers=2)                       # a local Dask cluster
    runner = make_task_runner("dask", dask_address="tcp://10.0.0.5:8786")  # an existing scheduler
    pipeline_flow.with_options(task_runner=runner)

Process pools and Dask worker processes report to the Prefect API the parent uses, so give them a
real server (``PREFECT_API_URL``): against the per-process temporary server they are slow to start.
Ray support needs ``prefect-ray``, which is not a dependency; it is imported only when asked for.
"""

from __future__ import annotations

from typing import Any, Literal

from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner

from tasks.errors import EspadaError

RunnerKind = Literal["threads", "processes", "dask", "ray"]
RUNNERS: tuple[str, ...] = ("threads", "processes", "dask", "ray")


class RunnerUnavailable(EspadaError, RuntimeError):
    """The requested task runner needs a package that is not installed."""


def make_task_runner(
    kind: str = "threads",
    workers: int = 2,
    dask_address: str | None = None,
    dask_processes: bool = True,
    ray_address: str | None = None,
) -> TaskRunner[Any]:
    """Build the Prefect task runner ``kind`` with ``workers`` parallel slots."""
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "processes":
        return ProcessPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        try:
            from prefect_dask import DaskTaskRunner
        except ImportError as exc:  # a declared dependency, but say what is missing if it is not there
            raise RunnerUnavailable(
                "the Dask task runner needs prefect-dask: pip install prefect-dask"
            ) from exc
        if dask_address:
            return DaskTaskRunner(address=dask_address)
        return DaskTaskRunner(
            cluster_kwargs={
                "n_workers": workers,
                "threads_per_worker": 1,
                "processes": dask_processes,
                "dashboard_address": None,
                "host": "127.0.0.1",
            }
        )
    if kind == "ray":
        try:
            from prefect_ray import RayTaskRunner
        except ImportError as exc:
            raise RunnerUnavailable(
                "the Ray task runner needs prefect-ray, which is not installed: pip install prefect-ray "
                "(and ray); or choose --runner threads, processes or dask"
            ) from exc
        init = {"num_cpus": workers} if ray_address is None else None
        return RayTaskRunner(address=ray_address, init_kwargs=init)
    raise ValueError(f"unknown task runner {kind!r}; choose one of {', '.join(RUNNERS)}")
