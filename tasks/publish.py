"""Publishing a stage's output folder whole: staged beside it, swapped in, a killed run's leftovers swept.

    with staging(out_dir) as tmp:   # an empty ``.NAME.tmp-*`` folder beside ``out_dir``
        write_files(tmp)            # published as ``out_dir`` when the block succeeds, else removed

:func:`publish` exchanges the two folders in one atomic ``renameat2(RENAME_EXCHANGE)`` where the kernel
can, else two renames; :func:`sweep` (under the output's lock, :mod:`tasks.locks`) puts back a
set-aside output and deletes the rest. :mod:`tasks.contract` runs every stage through these.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from tasks.hashing import MANIFEST
from tasks.locks import output_lock

RUNS = ".runs"
"""The folder beside the outputs that holds run records and a failed run's audit files."""


def _tmp_name(out_dir: Path, kind: str) -> Path:
    return out_dir.parent / f".{out_dir.name}.{kind}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


@contextmanager
def staging(out_dir: Path) -> Iterator[Path]:
    """An empty folder beside ``out_dir``; published as ``out_dir`` when the block succeeds, else removed."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_name(out_dir, "tmp")
    tmp.mkdir()
    try:
        yield tmp
        if not tmp.is_dir():
            raise RuntimeError(f"{tmp}: the stage removed its staging folder and wrote nothing")
        publish(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); ``False`` where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes
    import ctypes.util

    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: the file system cannot exchange
        return False
    raise OSError(err, os.strerror(err), str(b))


def publish(src: Path, out_dir: Path) -> None:
    """Replace ``out_dir`` by the complete folder ``src`` (same file system).

    Where the kernel can, the two folders are exchanged in one atomic rename, so a reader sees the old
    complete folder or the new complete one and nothing in between; elsewhere the old one moves aside
    first (for that instant ``out_dir`` is absent, and :func:`sweep` restores the old folder if the
    process dies right then). The old folder is then deleted.
    """
    src, out_dir = Path(src), Path(out_dir)
    if not out_dir.exists():
        os.replace(src, out_dir)
        return
    old = _tmp_name(out_dir, "old")
    if _exchange(src, out_dir):
        os.replace(src, old)  # src now holds the previous output
    else:
        os.replace(out_dir, old)
        os.replace(src, out_dir)
    fault = os.environ.get("ESPADA_FAULT_PUBLISH_DELAY", "")  # "NAME:SECONDS", for the kill tests
    if fault.partition(":")[0] == out_dir.name:
        time.sleep(float(fault.partition(":")[2]))  # die between publishing and cleaning up
    shutil.rmtree(old, ignore_errors=True)


def failure_dir(staging_dir: Path) -> Path:
    """Where a stage running in ``staging_dir`` keeps files for the audit of a failed run (the LLM
    exchanges of a segmentation that failed): ``PARENT/.runs/NAME/failed/``, outside any output."""
    staging_dir = Path(staging_dir)
    name = staging_dir.name.removeprefix(".").rsplit(".tmp-", 1)[0]
    return staging_dir.parent / RUNS / name / "failed"


def tidy(out_dir: Path) -> int:
    """Sweep ``out_dir``'s leftovers holding its lock (for a stage that is up to date and does not run)."""
    if not leftovers(out_dir):
        return 0
    with output_lock(out_dir):
        return sweep(out_dir)


def leftovers(out_dir: Path) -> list[Path]:
    """Staging and set-aside folders a killed run left beside ``out_dir``."""
    out_dir = Path(out_dir)
    if not out_dir.parent.is_dir():
        return []
    found = []
    for kind in ("tmp", "old"):
        found += sorted(out_dir.parent.glob(f".{out_dir.name}.{kind}-*"))
    return found


def sweep(out_dir: Path) -> int:
    """Delete the leftovers of killed runs beside ``out_dir`` (call it holding the output's lock).

    A run killed between the two renames of a non-atomic publish leaves no ``out_dir`` and the previous
    output set aside as ``.NAME.old-*``: that folder is complete, so it is put back first.
    """
    out_dir = Path(out_dir)
    if not out_dir.exists():
        aside = [p for p in leftovers(out_dir) if ".old-" in p.name and (p / MANIFEST).is_file()]
        if aside:
            os.replace(max(aside, key=lambda p: p.stat().st_mtime_ns), out_dir)
    removed = 0
    for p in leftovers(out_dir):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed += 1
    return removed
