"""Prefect caching where it helps: the per-shard parts of a fanned-out stage, and the evaluation
matrix's steps (its samples, labels and cells, :mod:`flows.evaluate_matrix`).

Whether a whole stage is up to date is decided from its output folder's manifest
(:mod:`tasks.contract`), whichever machine computed it; Prefect's result store is never the only record.
Inside a stage that a flow fans out over episode shards, each shard's part is a cached task keyed on
the stage's fingerprint (code + params + input contents) and the shard's episodes, so a stage killed
half-way resumes with the shards it had finished. A cached part is trusted only while its folder is
there and unchanged (its hash is kept in ``.part.json`` inside it); otherwise the record is dropped
and Prefect runs the shard again (a *refresh*).

The matrix's steps are keyed the same way, on their contract fingerprint (:func:`tasks.contract.prepare`
for the sample, :func:`tasks.evaluate.matrix.cell_fingerprint` for a cell) and their destination; a
record is trusted only while that folder's manifest carries the fingerprint and its files are intact.
One policy, :class:`FingerprintCachePolicy`, serves both.

Prefect's stock policies would not do: the default includes the flow run id (nothing is reused across
runs), ``INPUTS`` hashes a ``Path`` as its string and ``TASK_SOURCE`` sees only the task's own body.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from prefect.cache_policies import CachePolicy
from prefect.context import TaskRunContext

from tasks.atomic import write_json
from tasks.contract import current
from tasks.hashing import tree_sha256

PART_RECORD = ".part.json"


def part_dir(out_dir: Path, fingerprint: str, index: int) -> Path:
    """Where shard ``index`` of a fanned-out stage keeps its part (beside the output, hidden)."""
    return out_dir.parent / f".{out_dir.name}.parts" / f"{fingerprint[:16]}-{index:03d}"


def record_part(folder: Path) -> None:
    """Remember a finished part's content hash inside it (a dot-file: not part of the hash)."""
    write_json(Path(folder) / PART_RECORD, {"sha256": tree_sha256(folder)}, indent=None)


def part_intact(folder: Path) -> bool:
    try:
        recorded = json.loads((Path(folder) / PART_RECORD).read_text())["sha256"]
    except (OSError, ValueError, KeyError):
        return False
    return bool(recorded == tree_sha256(folder))


def published(out_dir: Path, stage: str, fingerprint: str) -> bool:
    """``out_dir`` is the output of ``stage`` under ``fingerprint`` and its files are intact."""
    return current(out_dir, stage, fingerprint) is not None


@dataclass
class FingerprintCachePolicy(CachePolicy):
    """Key: a stage's name and fingerprint, with (a shard's part) its index and episodes or (a whole
    output) its destination. The task's arguments ``name``, ``fingerprint`` and ``out_dir`` (and, for a
    part, ``index`` and ``episodes``) name them; its other arguments are how to run it, not what it
    makes. Refresh (Prefect's record dropped, the task runs) when the folder is gone or edited.

    A whole output's manifest names its stage as ``stage`` when that differs from the task's ``name``."""

    stage: str | None = None

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        name, fp = inputs["name"], inputs["fingerprint"]
        out = Path(inputs["out_dir"]).resolve()
        if "index" in inputs:
            doc = [name, fp, inputs["index"], list(inputs["episodes"])]
            key = f"{name}-shard-" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()[:40]
            intact = part_intact(part_dir(out, fp, inputs["index"]))
        else:
            doc = [name, fp, str(out)]
            key = f"{name}-" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()[:40]
            intact = published(out, self.stage or name, fp)
        storage = getattr(task_ctx.task, "result_storage", None) if task_ctx else None
        base = storage if isinstance(storage, str | Path) else getattr(storage, "basepath", None)
        if base is not None and not intact:
            (Path(base) / key).unlink(missing_ok=True)
        return key


ShardCachePolicy = FingerprintCachePolicy
"""The name :mod:`flows.tasks` knows it by (its shards' parts)."""
