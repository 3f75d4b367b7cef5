"""Progress for long stage work: a rich bar on an interactive command, log lines inside a flow.

    with progress_bar("propagate", total=len(episodes)) as bar:
        for ep in episodes:
            ...
            bar.advance()

Whether a bar is drawn comes from :func:`tasks.execution.current` (``progress``); otherwise progress is
logged at most every 10 % (Prefect shows those log lines on the task run).
"""

from __future__ import annotations

import contextvars
import logging
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from tasks.execution import current

log = logging.getLogger("espada.progress")

Sink = Callable[[int, "int | None", str], None]
_SINK: contextvars.ContextVar[Sink | None] = contextvars.ContextVar("espada_progress_sink", default=None)


@contextmanager
def sink(fn: Sink) -> Iterator[None]:
    """Also report every bar's progress to ``fn(done, total, description)`` (a flow's progress artifact)."""
    token = _SINK.set(fn)
    try:
        yield
    finally:
        _SINK.reset(token)


class Bar:
    def __init__(self, description: str, total: int | None, rich: Any = None) -> None:
        self.description, self.total, self.done = description, total, 0
        self._rich = rich
        self._sink = _SINK.get()
        self._id = rich.add_task(description, total=total) if rich is not None else None
        self._next_log = 0.1
        self._t0 = time.perf_counter()

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self._sink is not None:
            self._sink(self.done, self.total, self.description)
        if self._rich is not None:
            self._rich.advance(self._id, n)
        elif self.total and self.done / self.total >= self._next_log:
            log.info(
                "%s: %d/%d (%.0f%%) after %.1f s",
                self.description,
                self.done,
                self.total,
                100 * self.done / self.total,
                time.perf_counter() - self._t0,
            )
            while self._next_log <= self.done / self.total:
                self._next_log += 0.1

    def describe(self, description: str) -> None:
        if self._rich is not None:
            self._rich.update(self._id, description=description)


@contextmanager
def progress_bar(description: str, total: int | None) -> Iterator[Bar]:
    if not current().progress:
        yield Bar(description, total)
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as rich:
        yield Bar(description, total, rich)
