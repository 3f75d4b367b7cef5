"""Publishing stage outputs whole, and keeping two runs off one data folder.

A stage writes several files; if it is killed half-way (SIGKILL, power loss) a reader must never see a
folder that mixes new and old tables. Flows therefore run every stage into a staging folder in the
data folder's temp area (``DATA/.tmp/<stage folder>/staging-*``) and *publish* it with two renames:
the old folder moves aside, the staging folder takes its place, the old one is deleted. A reader sees
the old complete folder, nothing, or the new complete folder. Leftover staging folders from a killed
run are swept by the next run, which holds the data folder's lock.

The lock is ``DATA/.espada.lock``: an ``flock`` held for the whole run (the kernel drops it when the
process dies, so a SIGKILLed run never leaves a stale lock) with the holder's pid and command line
written inside for the message the second run prints. It is re-entrant within a process: the CLI
takes it before Prefect starts (a refusal costs nothing) and the flow body takes it again.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from tasks.manifest import MANIFEST

TMP = ".tmp"
LOCK = ".espada.lock"


def temp_area(out_dir: Path) -> Path:
    """The temp area of a stage folder: ``DATA/.tmp/<folder name>/`` (outside the published folder)."""
    out_dir = Path(out_dir)
    return out_dir.parent / TMP / out_dir.name


@contextmanager
def staging(out_dir: Path) -> Iterator[Path]:
    """Yield an empty staging folder; on success publish it as ``out_dir``, on failure delete it."""
    out_dir = Path(out_dir)
    area = temp_area(out_dir)
    area.mkdir(parents=True, exist_ok=True)
    tmp = area / f"staging-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        yield tmp
        publish(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def publish(src: Path, out_dir: Path) -> None:
    """Replace ``out_dir`` by the complete folder ``src`` (same file system) and fix its manifest path."""
    src, out_dir = Path(src), Path(out_dir)
    retarget_manifest(src, out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    if out_dir.exists():
        old = temp_area(out_dir) / f"old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        os.replace(out_dir, old)
        os.replace(src, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(src, out_dir)


def retarget_manifest(folder: Path, out_dir: Path | None = None) -> None:
    """A manifest written in a staging folder names it; make it name the published folder."""
    man = Path(folder) / MANIFEST
    target = str(out_dir if out_dir is not None else folder)
    if not man.is_file():
        return
    doc = json.loads(man.read_text())
    if doc.get("out_dir") == target:
        return
    doc["out_dir"] = target
    tmp = man.with_name(f".{MANIFEST}.retarget")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    os.replace(tmp, man)


def sweep(data_dir: Path, folders: Iterable[str] = ()) -> int:
    """Delete what killed runs left: staging/old folders in the temp area, and the hidden build folders
    stages make beside their output (``DATA/.<folder>.*``) for the given stage ``folders``.

    Call it holding the data folder's lock: nobody else is writing there then.
    """
    data_dir = Path(data_dir)
    tmp_root = data_dir / TMP
    leftovers: list[Path] = []
    if tmp_root.is_dir():
        leftovers += sorted(
            p for p in tmp_root.rglob("*") if p.is_dir() and p.name.startswith(("staging-", "old-", "."))
        )
    for name in folders:
        leftovers += sorted(p for p in data_dir.glob(f".{name}.*") if p.is_dir())
    removed = 0
    for p in leftovers:
        if p.exists():
            shutil.rmtree(p, ignore_errors=True)
            removed += 1
    return removed


_HELD: set[Path] = set()


class DataFolderBusy(RuntimeError):
    """Another espada run holds the data folder's lock."""


@contextmanager
def data_lock(data_dir: Path, wait: float | None = 0.0) -> Iterator[Path]:
    """Hold ``DATA/.espada.lock`` for the block.

    ``wait`` is how long to wait for another run to finish: ``0`` refuses at once, ``None`` waits
    forever. Raises :class:`DataFolderBusy` naming the holder's pid and command when it gives up.
    """
    data_dir = Path(data_dir).resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / LOCK
    if path in _HELD:  # this process already holds it (the CLI locks before starting the flow)
        yield path
        return
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = None if wait is None else time.monotonic() + wait
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                if deadline is not None and time.monotonic() >= deadline:
                    raise DataFolderBusy(_busy_message(path, wait)) from None
                time.sleep(0.2)
        holder = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": " ".join(sys.argv),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(holder).encode(), 0)
        _HELD.add(path)
        try:
            yield path
        finally:
            _HELD.discard(path)
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def _busy_message(path: Path, wait: float | None) -> str:
    try:
        holder = json.loads(path.read_text() or "{}")
    except (OSError, json.JSONDecodeError):
        holder = {}
    who = f"pid {holder.get('pid', '?')}"
    if holder.get("command"):
        who += f" ({holder['command']!r}, started {holder.get('started', '?')})"
    waited = f" after waiting {wait:g} s" if wait else ""
    return (
        f"{path.parent}: data folder is in use by another espada run, {who}{waited}; "
        f"wait for it to finish, or pass --wait SECONDS to queue behind it (lock file {path})"
    )
