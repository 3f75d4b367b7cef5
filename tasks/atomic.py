"""The one way the project writes a file so that a reader never sees it half-written.

:func:`atomic_path` hands out a temporary path beside the target (same folder, so same file system) and
renames it onto the target only when the block succeeds; on failure the temporary file is removed and
the target is untouched. :func:`write_text`, :func:`write_bytes` and :func:`write_json` are the common
cases. Folders are published by :func:`tasks.publish.publish` (a whole staging folder, renamed).

    with atomic_path(out / "tracks.parquet") as tmp:
        pq.write_table(table, tmp)
    write_json(out / "compile.json", {"factors": {...}})
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a published file gets the user's umask
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text(path: Path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding=encoding)
    return Path(path)


def write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: Path, doc: Any, indent: int | None = 2, **dumps: Any) -> Path:
    """Write ``doc`` as JSON (a trailing newline) to ``path`` atomically; returns ``path``."""
    return write_text(path, json.dumps(doc, indent=indent, **dumps) + "\n")
