"""Keeping two runs off one output: ``filelock`` locks with the holder named in the refusal.

* :func:`data_lock`: ``DATA/.espada.lock``, held by a pipeline run for its whole length (the CLI takes
  it before Prefect starts, so a refusal costs nothing; the flow body takes it again: the lock is
  re-entrant within a process).
* :func:`output_lock`: ``PARENT/.runs/locks/NAME.lock`` beside one stage's output folder (with the run
  records), held while a stage builds and publishes it (also by ``espada stage``, which runs outside
  any data folder lock).

Both are ``flock`` locks: the kernel drops them when the holder dies, so a SIGKILLed run never leaves
a stale lock. The holder's pid, host and command are written to ``<lock>.json`` for the message.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

from tasks.errors import EspadaError

LOCK = ".espada.lock"


class Busy(EspadaError, RuntimeError):
    """Another espada run holds the lock; the message names it."""


def _holder_file(lock: Path) -> Path:
    return lock.with_name(lock.name + ".json")


@contextmanager
def hold(lock_path: Path, what: str, wait: float | None = 0.0) -> Iterator[Path]:
    """Hold ``lock_path`` for the block; ``wait`` seconds for another holder (``None``: forever).

    Raises :class:`Busy` naming the holder when it gives up.
    """
    lock_path = Path(lock_path)
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(lock_path, is_singleton=True, thread_local=False, mode=0o644)
    reentered = lock.is_locked
    try:
        lock.acquire(timeout=-1 if wait is None else wait, poll_interval=0.2)
    except Timeout:
        raise Busy(_busy_message(lock_path, what, wait)) from None
    try:
        if not reentered:
            info = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                "command": " ".join(sys.argv),
            }
            _holder_file(lock_path).write_text(json.dumps(info))
        yield lock_path
    finally:
        if not reentered:
            _holder_file(lock_path).unlink(missing_ok=True)
        lock.release()


def _busy_message(path: Path, what: str, wait: float | None) -> str:
    try:
        holder = json.loads(_holder_file(path).read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        holder = {}
    who = f"pid {holder.get('pid', '?')}"
    if holder.get("command"):
        who += f" ({holder['command']!r}, started {holder.get('started', '?')})"
    waited = f" after waiting {wait:g} s" if wait else ""
    return (
        f"{what} is in use by another espada run, {who}{waited}; wait for it to finish, or pass "
        f"--wait SECONDS to queue behind it (lock file {path})"
    )


@contextmanager
def data_lock(data_dir: Path, wait: float | None = 0.0) -> Iterator[Path]:
    """Hold the data folder's lock (see the module docstring)."""
    data_dir = Path(data_dir).resolve()
    with hold(data_dir / LOCK, f"{data_dir}: data folder", wait) as p:
        yield p


def output_lock_path(out_dir: Path) -> Path:
    out_dir = Path(out_dir).resolve()
    return out_dir.parent / ".runs" / "locks" / f"{out_dir.name}.lock"


@contextmanager
def output_lock(out_dir: Path, wait: float | None = 0.0) -> Iterator[Path]:
    """Hold the lock of one stage output folder."""
    out_dir = Path(out_dir).resolve()
    with hold(output_lock_path(out_dir), f"{out_dir}: stage output", wait) as p:
        yield p
