"""Ctrl+C stops the studio at once: a background job still running is abandoned, not waited for."""

from __future__ import annotations

import threading
import time

from flows.studio.command import abandon_running_job
from flows.studio.jobs import JobQueue


def _wait_for(cond, timeout: float = 30.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def test_a_running_job_is_abandoned_and_an_idle_queue_exits_normally() -> None:
    jobs = JobQueue()
    release = threading.Event()
    exits: list[int] = []
    job = jobs.submit("coverage", lambda j: {"message": "scored"} if release.wait(30) else {})
    _wait_for(lambda: job.state == "running")
    assert jobs.running() is job
    assert abandon_running_job(jobs, exit_now=exits.append) is True
    assert exits == [0]  # the process leaves now, with the job's worker threads still busy
    release.set()
    _wait_for(lambda: job.state == "done")
    assert jobs.running() is None
    assert abandon_running_job(jobs, exit_now=exits.append) is False
    assert exits == [0]  # nothing running: the normal exit path
