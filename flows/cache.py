"""Prefect caching where it helps: the per-shard parts of a fanned-out stage.

Whether a whole stage is up to date is decided from its output folder's manifest
(:mod:`tasks.contract`), whichever machine computed it; Prefect's result store is never the only record.
Inside a stage that a flow fans out over episode shards, each shard's part is a cached task keyed on
the stage's fingerprint (code + params + input contents) and the shard's episodes, so a stage killed
half-way resumes with the shards it had finished. A cached part is trusted only while its folder is
there and unchanged (its hash is kept in ``.part.json`` inside it); otherwise the record is dropped
and Prefect runs the shard again (a *refresh*).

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

from tasks.hashing import tree_sha256

PART_RECORD = ".part.json"


def part_dir(out_dir: Path, fingerprint: str, index: int) -> Path:
    """Where shard ``index`` of a fanned-out stage keeps its part (beside the output, hidden)."""
    return out_dir.parent / f".{out_dir.name}.parts" / f"{fingerprint[:16]}-{index:03d}"


def record_part(folder: Path) -> None:
    """Remember a finished part's content hash inside it (a dot-file: not part of the hash)."""
    (Path(folder) / PART_RECORD).write_text(json.dumps({"sha256": tree_sha256(folder)}))


def part_intact(folder: Path) -> bool:
    try:
        recorded = json.loads((Path(folder) / PART_RECORD).read_text())["sha256"]
    except (OSError, ValueError, KeyError):
        return False
    return bool(recorded == tree_sha256(folder))


@dataclass
class ShardCachePolicy(CachePolicy):
    """Key: stage, fingerprint, shard index and episodes. Refresh when the part folder is gone or edited."""

    def compute_key(
        self,
        task_ctx: TaskRunContext,
        inputs: dict[str, Any],
        flow_parameters: dict[str, Any],
        **kwargs: Any,
    ) -> str | None:
        doc = [inputs["name"], inputs["fingerprint"], inputs["index"], list(inputs["episodes"])]
        key = f"{inputs['name']}-shard-" + hashlib.sha256(json.dumps(doc).encode()).hexdigest()[:40]
        folder = part_dir(Path(inputs["out_dir"]).resolve(), inputs["fingerprint"], inputs["index"])
        storage = getattr(task_ctx.task, "result_storage", None) if task_ctx else None
        base = storage if isinstance(storage, str | Path) else getattr(storage, "basepath", None)
        if base is not None and not part_intact(folder):
            (Path(base) / key).unlink(missing_ok=True)
        return key
