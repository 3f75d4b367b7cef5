"""Content hashes of files and folders: the one definition every manifest, cache key and audit uses.

A folder's hash is over its files' paths (relative, POSIX) and contents, in sorted order, leaving out
dot-files (temporary files, lock files) and, at its top, the stage's own ``manifest.json`` (a stage
folder's identity is what it produced, not the description of it). :class:`FileHasher` gives the same
values with file hashes memoised in SQLite on ``(path, size, mtime_ns, inode)``, the trick DVC's state
database uses, so re-hashing a large unchanged dataset costs a ``stat`` per file.

    tree_sha256(Path("data/01_sample"))                 # uncached
    FileHasher(Path(".espada-cache/hashes.sqlite")).tree(Path("data/01_sample"))  # same value, memoised
"""

from __future__ import annotations

import hashlib
import sqlite3
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

MANIFEST = "manifest.json"
CHUNK = 1 << 20


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


def tree_files(path: Path) -> Iterator[Path]:
    """The files a folder's hash covers, sorted by relative path."""
    path = Path(path)
    found = []
    for f in path.rglob("*"):
        rel = f.relative_to(path)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if rel.as_posix() == MANIFEST or not f.is_file():
            continue
        found.append(f)
    yield from sorted(found, key=lambda f: f.relative_to(path).as_posix())


def tree_sha256(path: Path, file_hash: Callable[[Path], str] = file_sha256) -> str:
    """SHA-256 of a file, or of a folder's files (see the module docstring)."""
    path = Path(path)
    if path.is_file():
        return file_hash(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: expected a file or folder to hash, found nothing")
    h = hashlib.sha256()
    for f in tree_files(path):
        h.update(f.relative_to(path).as_posix().encode())
        h.update(b"\0")
        h.update(file_hash(f).encode())
    return h.hexdigest()


def parts_sha256(root: Path, parts: tuple[str, ...], file_hash: Callable[[Path], str] = file_sha256) -> str:
    """Hash of the named sub-paths of ``root`` (absent ones count as absent, so appearing changes it)."""
    if not parts:
        return tree_sha256(root, file_hash)
    h = hashlib.sha256()
    for part in sorted(parts):
        p = Path(root) / part
        h.update(part.encode())
        h.update(b"\0")
        h.update((tree_sha256(p, file_hash) if p.exists() else "absent").encode())
    return h.hexdigest()


class FileHasher:
    """SHA-256 of files and folders, memoised on ``(path, size, mtime_ns, inode)`` in SQLite.

    Safe to share between threads and processes (each thread opens its own connection; SQLite's locking
    serialises writers). ``db=None`` hashes without a memo. Values equal :func:`tree_sha256`'s.
    """

    def __init__(self, db: Path | None) -> None:
        self.db = Path(db) if db is not None else None
        self._local = threading.local()
        if self.db is not None:
            self.db.parent.mkdir(parents=True, exist_ok=True)
            self._connect().execute(
                "CREATE TABLE IF NOT EXISTS hashes (path TEXT PRIMARY KEY, size INTEGER, "
                "mtime_ns INTEGER, inode INTEGER, sha256 TEXT)"
            )

    def _connect(self) -> sqlite3.Connection:
        con = getattr(self._local, "con", None)
        if con is None:
            assert self.db is not None
            con = sqlite3.connect(self.db, timeout=30, isolation_level=None)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=NORMAL")
            self._local.con = con
        return con

    def file(self, path: Path) -> str:
        if self.db is None:
            return file_sha256(path)
        path = Path(path).resolve()
        st = path.stat()
        con = self._connect()
        row = con.execute(
            "SELECT size, mtime_ns, inode, sha256 FROM hashes WHERE path = ?", (str(path),)
        ).fetchone()
        if row is not None and tuple(row[:3]) == (st.st_size, st.st_mtime_ns, st.st_ino):
            return str(row[3])
        sha = file_sha256(path)
        con.execute(
            "INSERT OR REPLACE INTO hashes VALUES (?, ?, ?, ?, ?)",
            (str(path), st.st_size, st.st_mtime_ns, st.st_ino, sha),
        )
        return sha

    def tree(self, path: Path) -> str:
        return tree_sha256(path, self.file)

    def parts(self, root: Path, parts: tuple[str, ...]) -> str:
        return parts_sha256(root, parts, self.file)


_HASHERS: dict[Path | None, FileHasher] = {}
_LOCK = threading.Lock()


def hasher(db: Path | None) -> FileHasher:
    """One :class:`FileHasher` per memo database in this process."""
    key = Path(db).resolve() if db is not None else None
    with _LOCK:
        if key not in _HASHERS:
            _HASHERS[key] = FileHasher(key)
        return _HASHERS[key]
