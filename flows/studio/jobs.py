"""The studio's job queue and its two jobs: scoring coverage and running the propagate flow.

Jobs run one at a time, in order, on one worker thread (the labels folder has one writer); the page
polls ``GET /api/jobs/ID`` for their progress. A job that fails on bad input (an
:class:`~tasks.errors.EspadaError`) shows its one-line message; anything else is a bug: its
traceback goes to the log and the page shows the exception's type and message.

    job = studio.jobs.start("coverage", lambda job: coverage_job(studio, job))
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from flows.studio import coverage as cov
from flows.studio.propagate import run_propagate_flow
from tasks.errors import EspadaError
from tasks.execution import current

if TYPE_CHECKING:
    from flows.studio.model import Studio

log = logging.getLogger(__name__)

JobFn = Callable[["Job"], "dict[str, Any] | None"]


class NoSeedError(EspadaError, ValueError):
    """Propagate was asked for before any seed labels exist."""


@dataclass
class Job:
    id: int
    kind: str
    state: str = "queued"
    """queued, running, done, failed"""
    done: int = 0
    total: int = 0
    message: str = ""
    error: str | None = None
    result: dict[str, Any] = field(default_factory=dict)
    queued: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None

    def progress(self, done: int, total: int, message: str = "") -> None:
        self.done, self.total = done, total
        if message:
            self.message = message


class JobQueue:
    """Jobs run one at a time, in order, on one worker thread (the data folder has one writer)."""

    def __init__(self) -> None:
        self.jobs: dict[int, Job] = {}
        self._fns: dict[int, JobFn] = {}
        self._queue: deque[int] = deque()
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        threading.Thread(target=self._run, name="studio-jobs", daemon=True).start()

    def submit(self, kind: str, fn: JobFn) -> Job:
        with self._cond:
            for job in self.jobs.values():  # the same work already waiting: share it
                if job.kind == kind and job.state == "queued":
                    return job
            job = Job(next(self._ids), kind, message=f"{kind}: queued")
            self.jobs[job.id] = job
            self._fns[job.id] = fn
            self._queue.append(job.id)
            self._cond.notify()
            return job

    def start(self, kind: str, fn: JobFn) -> Job:
        """The job of ``kind`` already queued or running, or a new one (work that reads the current
        tables, such as scoring coverage, needs no second run while one is under way)."""
        with self._cond:
            return self.active(kind) or self.submit(kind, fn)

    def active(self, kind: str) -> Job | None:
        return next(
            (j for j in self.jobs.values() if j.kind == kind and j.state in ("queued", "running")), None
        )

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: bool(self._queue))
                job_id = self._queue.popleft()
            job, fn = self.jobs[job_id], self._fns.pop(job_id)
            job.state, job.started = "running", time.time()
            try:
                job.result = fn(job) or {}
                job.state = "done"
                job.message = job.result.get("message", f"{job.kind}: done")
            except EspadaError as exc:
                job.state, job.error = "failed", str(exc)
            except Exception as exc:  # a bug: shown on the page, the traceback goes to the log
                log.error("job %s failed:\n%s", job.kind, traceback.format_exc())
                job.state, job.error = "failed", f"{type(exc).__name__}: {exc}"
            job.finished = time.time()


def coverage_job(studio: Studio, job: Job) -> dict[str, Any]:
    """Score every episode's alignment to its best seed and keep the costs (``.studio/coverage.json``)."""
    key = studio.current_key()
    if key is None:
        return {"message": "coverage: no seeds yet"}
    seeds = sorted(studio.seeds)
    job.progress(0, len(studio.lengths), "scoring alignment to the seeds")
    costs = cov.seed_coverage(
        studio.reader,
        seeds,
        studio.params.propagate,
        progress=lambda d, t: job.progress(d, t, f"scoring alignment to seed(s) {seeds}: {d}/{t}"),
        workers=current().workers,
    )
    cov.save_costs(studio.costs_path(), key, costs)
    studio.set_costs(costs, key)
    return {"message": f"coverage: {len(costs)} episodes scored against seed(s) {seeds}"}


def propagate_job(studio: Studio, job: Job) -> dict[str, Any]:
    """Run the propagate flow from the current seeds into ``LABELS/propagated``, then score coverage."""
    paths = studio.paths
    seed = paths.seed_source()
    if seed is None:
        raise NoSeedError(f"no seed labels: save an episode as the seed first (it goes to {paths.seed_dir})")
    record = run_propagate_flow(
        paths.dataset,
        seed,
        paths.propagated_dir,
        paths.params_path,
        paths.project,
        shards=max(1, min(studio.shards, len(studio.lengths))),
        progress=job.progress,
    )
    studio.reload()
    if studio.costs_current() is None:
        job.progress(0, len(studio.lengths), "scoring alignment to the seeds")
        coverage_job(studio, job)
    metrics = record.get("metrics", {})
    return {
        "message": (
            f"propagated from seed(s) {sorted(studio.seeds)} to {metrics.get('episodes')} episodes "
            f"({record['state'].lower()}, {record['seconds']:.1f} s) -> {paths.propagated_dir}"
        ),
        "state": record["state"],
        "seconds": record["seconds"],
        "out": str(paths.propagated_dir),
        "metrics": metrics,
    }
