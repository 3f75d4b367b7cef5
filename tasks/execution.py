"""Execution options: how a stage runs, never what it computes.

Worker threads or processes and progress bars change neither a stage's outputs nor its cache key, so
they are not parameters (``params.yaml``); they travel in a context variable that the CLI and the flows
set and stage code reads::

    with execution(workers=4, progress=True):
        run_stage("propagate", ...)

    current().workers
"""

from __future__ import annotations

import contextvars
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class Execution:
    workers: int = 2
    """Worker threads (propagate) or simulation processes (sample) inside one stage."""
    progress: bool = False
    """Show rich progress bars (interactive commands); flows log instead."""


_DEFAULT = Execution(workers=max(1, min(2, os.cpu_count() or 1)))
_CURRENT: contextvars.ContextVar[Execution | None] = contextvars.ContextVar("espada_execution", default=None)


def current() -> Execution:
    return _CURRENT.get() or _DEFAULT


@contextmanager
def execution(**changes: object) -> Iterator[Execution]:
    """Run the block with these execution options changed (the rest inherited)."""
    new = replace(current(), **changes)  # type: ignore[arg-type]
    if new.workers < 1:
        raise ValueError(f"workers must be >= 1, got {new.workers}")
    token = _CURRENT.set(new)
    try:
        yield new
    finally:
        _CURRENT.reset(token)
