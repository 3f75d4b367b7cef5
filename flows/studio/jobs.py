"""The studio's job queue: jobs run in order on one worker thread (the studio's two jobs, scoring
coverage and running the propagate flow, are :func:`flows.studio.model.coverage_job` and
:func:`flows.studio.model.propagate_job`, beside the model they work on).

Jobs run one at a time (the labels folder has one writer); the page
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
from typing import Any

from tasks.errors import EspadaError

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

    def running(self) -> Job | None:
        """The job the worker thread is running now, if any."""
        return next((j for j in self.jobs.values() if j.state == "running"), None)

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
