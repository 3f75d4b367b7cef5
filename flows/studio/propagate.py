"""The studio's one call into the propagate Prefect flow (what ``espada flow propagate`` runs).

:func:`run_propagate_flow` is the only place the studio touches the pipeline's flows: re-point it when
the flow's signature changes. Progress comes from Prefect's own task-run log records (one per episode
shard finished, then the merge), so the page shows what the flow is doing rather than a guess.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ProgressFn = Callable[[int, int, str], None]


class _TaskProgress(logging.Handler):
    """Counts Prefect task runs of this flow that reach a final state."""

    def __init__(self, total: int, report: ProgressFn) -> None:
        super().__init__(logging.INFO)
        self.total = total
        self.done = 0
        self.report = report

    def emit(self, record: logging.LogRecord) -> None:
        name = str(getattr(record, "task_run_name", "") or "")
        msg = record.getMessage()
        if name.startswith("propagate") and msg.startswith("Finished in state"):
            self.done += 1
            what = (
                "merged" if "merge" in name else f"shard {min(self.done, self.total - 1)} of {self.total - 1}"
            )
            self.report(min(self.done, self.total), self.total, f"propagate: {what}")


def prefect_environment(project: Path) -> None:
    """The same environment defaults the CLI sets before Prefect is imported."""
    from flows.commands import prefect_env

    prefect_env(project)


def run_propagate_flow(
    dataset: Path,
    seed_labels: Path,
    out: Path,
    params: Path | None,
    project: Path,
    shards: int = 4,
    progress: ProgressFn | None = None,
) -> dict[str, Any]:
    """Run the ``espada-propagate`` flow from ``seed_labels`` into ``out``; return its stage record."""
    prefect_environment(project)
    from flows.pipeline import STAGE_FLOWS

    handler = _TaskProgress(shards + 1, progress or (lambda *_: None))
    logger = logging.getLogger("prefect")  # task-run records propagate up to it
    logger.addHandler(handler)
    try:
        if progress is not None:
            progress(0, shards + 1, "propagate: starting the flow")
        with _api_settings():
            result: dict[str, Any] = STAGE_FLOWS["propagate"](
                out=str(Path(out).resolve()),
                inputs={
                    "dataset": str(Path(dataset).resolve()),
                    "seed_labels": str(Path(seed_labels).resolve()),
                },
                params=str(Path(params).resolve()) if params else None,
                project=str(Path(project).resolve()),
                shards=shards,
            )
    finally:
        logger.removeHandler(handler)
    return result


@contextlib.contextmanager
def _api_settings() -> Iterator[None]:
    """Point this thread's Prefect settings at ``PREFECT_API_URL`` when it was set after Prefect loaded.

    Prefect reads its settings once, at import; the studio may start the API server (or be handed one)
    later, and the flow runs on a worker thread, which does not inherit a caller's settings context.
    """
    url = os.environ.get("PREFECT_API_URL")
    if not url:
        yield
        return
    from prefect.settings import PREFECT_API_URL, temporary_settings

    with temporary_settings(updates={PREFECT_API_URL: url}):
        yield


def start_prefect_server() -> Callable[[], None] | None:
    """Start this process's temporary Prefect API server now (unless ``PREFECT_API_URL`` names one).

    The first flow run would otherwise pay its start-up (10-20 s) while the person waits. The server
    dies with the thread that starts it (:func:`flows.commands.start_temporary_server`), so call this
    from a thread that lives as long as the studio. Returns the function that stops it.
    """
    from flows.commands import start_temporary_server

    server = start_temporary_server()
    return server.stop if server is not None else None
