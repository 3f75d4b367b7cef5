"""Caching you can trust: a Prefect cache policy keyed on what a stage's result depends on.

Prefect's stock policies do not fit file-based stages: the default includes the flow run id (nothing is
reused across runs), ``INPUTS`` hashes a ``Path`` as its string (an edited file keeps its key) and
``TASK_SOURCE`` sees only the thin wrapper's body. :class:`StageCachePolicy` keys a stage task on

* the *content* of every ``Path`` argument (file, or folder as :func:`tasks.manifest.tree_sha256`
  hashes it: relative paths and file hashes, ``manifest.json`` and dot-files left out, so re-running
  an upstream stage that writes identical tables does not invalidate its consumers),
* every other argument by value (the stage's own params section as JSON, the episode shard),
* a hash of the stage's code folders (``code``) and an explicit ``version``,
* the destination folder (``out_param``), so two data folders never share a record.

A cached result is only trusted while the files it describes are still there and unchanged: every
task registers its published outputs (``OutputRegistry``); when they are missing or edited the policy
drops the stale Prefect record, so Prefect runs the task again and rewrites it (a *refresh*).

Hashing a large dataset on every run would be slow, so file hashes are memoised in a small SQLite
table keyed on ``(path, size, mtime_ns, inode)``, the same trick DVC's state database uses.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext
from pydantic import BaseModel

from tasks.manifest import MANIFEST, StageManifest, code_sha256, file_sha256
from tasks.schemas import atomic_path

HASHES_DB = "hashes.sqlite"
RESULTS_DIR = "results"
REGISTRY_DIR = "outputs"


class FileHasher:
    """SHA-256 of files and folders, memoised on ``(path, size, mtime_ns, inode)`` in SQLite.

    Safe to share between threads and processes (each thread opens its own connection; SQLite's
    locking serialises the writers). A folder hash equals :func:`tasks.manifest.tree_sha256`.
    """

    def __init__(self, db: Path | None) -> None:
        self.db = Path(db) if db is not None else None
        self._local = threading.local()
        if self.db is not None:
            self.db.parent.mkdir(parents=True, exist_ok=True)
            with self._connect() as con:
                con.execute(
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
        path = Path(path).resolve()
        st = path.stat()
        if self.db is None:
            return file_sha256(path)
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
        """Like :func:`tasks.manifest.tree_sha256` (the same value), with memoised file hashes."""
        path = Path(path)
        if path.is_file():
            return self.file(path)
        if not path.is_dir():
            raise FileNotFoundError(f"{path}: expected a file or folder to hash, found nothing")
        h = hashlib.sha256()
        for f in sorted(
            p for p in path.rglob("*") if p.is_file() and p.name != MANIFEST and not p.name.startswith(".")
        ):
            h.update(str(f.relative_to(path)).encode())
            h.update(self.file(f).encode())
        return h.hexdigest()


@dataclass(frozen=True)
class CacheStore:
    """Where a project keeps its Prefect results, output registry and hash memo (``.espada-cache/``)."""

    root: Path

    @property
    def results(self) -> Path:
        return self.root / RESULTS_DIR

    @property
    def registry(self) -> OutputRegistry:
        return OutputRegistry(self.root / REGISTRY_DIR, self.hasher)

    @property
    def hasher(self) -> FileHasher:
        return _hasher(self.root / HASHES_DB)


_HASHERS: dict[Path, FileHasher] = {}
_HASHERS_LOCK = threading.Lock()


def _hasher(db: Path) -> FileHasher:
    with _HASHERS_LOCK:
        if db not in _HASHERS:
            _HASHERS[db] = FileHasher(db)
        return _HASHERS[db]


class OutputRegistry:
    """What each cache key published: output files with their hashes and stat, one JSON per key.

    Written by a task once its outputs are in place; read by the policy to decide whether a cached
    record still describes the files on disk.
    """

    def __init__(self, root: Path, hasher: FileHasher) -> None:
        self.root = Path(root)
        self.hasher = hasher

    def _entry(self, key: str) -> Path:
        return self.root / f"{key}.json"

    def record(self, key: str, manifest: StageManifest) -> None:
        out_dir = Path(manifest.out_dir)
        files = [{"path": o.path, "sha256": o.sha256} for o in manifest.outputs]
        entry = {"out_dir": str(out_dir.resolve()), "outputs": files}
        with atomic_path(self._entry(key)) as tmp:
            tmp.write_text(json.dumps(entry, indent=1))

    def stale_reason(self, key: str, out_dir: Path) -> str | None:
        """``None`` when ``out_dir`` still holds what ``key`` published; else why not."""
        entry_path = self._entry(key)
        if not entry_path.is_file():
            return "no record of published outputs"
        entry = json.loads(entry_path.read_text())
        out_dir = Path(out_dir)
        if entry["out_dir"] != str(out_dir.resolve()):
            return f"outputs were published to {entry['out_dir']}"
        if not (out_dir / MANIFEST).is_file():
            return f"{out_dir / MANIFEST} is missing"
        for o in entry["outputs"]:
            p = out_dir / o["path"]
            if not p.exists():
                return f"expected output {p} is missing"
            if self.hasher.tree(p) != o["sha256"]:
                return f"output {p} changed since it was written"
        return None


def value_hash(value: Any, hasher: FileHasher) -> Any:
    """A JSON-able fingerprint of a task argument: file contents for paths, values for the rest."""
    if isinstance(value, Path):
        return {"sha256": hasher.tree(value)}
    if isinstance(value, BaseModel):
        return {type(value).__name__: value.model_dump(mode="json")}
    if isinstance(value, StageManifest):
        return {"manifest": value.sha256}
    if isinstance(value, Mapping):
        return {str(k): value_hash(v, hasher) for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))}
    if isinstance(value, list | tuple):
        return [value_hash(v, hasher) for v in value]
    if value is None or isinstance(value, str | int | float | bool):
        return value
    raise TypeError(
        f"cannot key a stage task on an argument of type {type(value).__name__}; pass paths, params "
        "models, manifests or plain values (nothing large crosses a task boundary)"
    )


@dataclass
class StageCachePolicy(CachePolicy):
    """Cache key = input contents + params + stage code + destination; refresh when outputs are gone.

    ``code`` names the files or folders whose source is the stage's code version (hashed once per
    process), ``version`` is an explicit stage version to bump by hand, ``out_param`` the argument that
    names the destination folder and ``ignore`` arguments left out of the key (e.g. a progress flag).
    """

    store: CacheStore | None = None
    stage: str = ""
    code: tuple[str, ...] = ()
    version: str = "1"
    out_param: str = "out_dir"
    ignore: tuple[str, ...] = ()
    _code_hash: str | None = field(default=None, repr=False)

    def code_hash(self) -> str:
        if self._code_hash is None:
            self._code_hash = code_sha256(*self.code) if self.code else ""
        return self._code_hash

    def key_for(self, inputs: Mapping[str, Any]) -> str:
        """The key for a call with these arguments (what :meth:`compute_key` returns, minus refresh)."""
        assert self.store is not None, "StageCachePolicy needs a CacheStore"
        hasher = self.store.hasher
        doc = {
            "stage": self.stage,
            "version": self.version,
            "code": self.code_hash(),
            "inputs": {
                name: (str(Path(v).resolve()) if name == self.out_param else value_hash(v, hasher))
                for name, v in sorted(inputs.items())
                if name not in self.ignore
            },
        }
        digest = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
        return f"{self.stage or 'stage'}-{digest}"

    def stale_reason(self, key: str, inputs: Mapping[str, Any]) -> str | None:
        assert self.store is not None
        return self.store.registry.stale_reason(key, Path(inputs[self.out_param]))

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        key = self.key_for(inputs)
        record = self.store.results / key if self.store is not None else None
        if record is not None and record.exists() and self.stale_reason(key, inputs) is not None:
            # Refresh: Prefect re-runs a task whose key has no record, and writes a new one.
            record.unlink(missing_ok=True)
        return key
