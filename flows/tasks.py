"""Thin Prefect tasks around the stage functions: run a stage into a staging folder, publish it whole.

Every task takes paths, the stage's params sections (small frozen models) and an episode shard, and
returns the stage's :class:`~tasks.manifest.StageManifest` (paths, content hashes, row counts): nothing
large crosses a task boundary. Tasks are built per run by :func:`stage_task` / :func:`merge_task`,
because the cache store (``.espada-cache/`` of the project being run) is only known then.

    run = stage_task(SPECS["tracks"], store)
    manifest = run(inputs={"dataset": raw}, out_dir=data / "02_tracks", sections=sections)
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
from prefect import Task, task
from pydantic import BaseModel

from flows.cache import CacheStore, StageCachePolicy
from flows.publish import retarget_manifest, staging
from flows.stages import SRC, StageSpec
from tasks.manifest import StageManifest, read_manifest, write_manifest
from tasks.schemas import SCHEMAS, TableWriter

MERGE_CODE = (str(SRC / "flows" / "tasks.py"),)


def _task_options(store: CacheStore, policy: StageCachePolicy, name: str) -> dict[str, Any]:
    return {
        "name": name,
        "cache_policy": policy,
        "persist_result": True,
        "result_storage": store.results,
        "result_serializer": "pickle",
    }


def run_stage(
    spec: StageSpec,
    policy: StageCachePolicy,
    inputs: Mapping[str, Path | None],
    out_dir: Path,
    sections: Mapping[str, BaseModel],
    episodes: Sequence[int] | None,
) -> StageManifest:
    """Run ``spec`` so that ``out_dir`` is published whole, and register what it published.

    A stage that does not publish atomically itself runs into a staging folder that replaces
    ``out_dir`` once complete; either way the manifest ends up naming ``out_dir``. The returned
    manifest carries ``metrics["call_seconds"]`` (in memory only, not in ``manifest.json``): the time
    inside the stage function, lazy imports included, from which the flow derives its overhead.
    """
    t0 = time.perf_counter()
    if spec.atomic:
        spec.call(inputs, out_dir, sections, episodes)
        retarget_manifest(out_dir)
    else:
        with staging(out_dir) as tmp:
            spec.call(inputs, tmp, sections, episodes)
    call_seconds = time.perf_counter() - t0
    manifest = read_manifest(out_dir)
    assert policy.store is not None
    key = policy.key_for(
        {
            "inputs": dict(inputs),
            "out_dir": out_dir,
            "sections": dict(sections),
            "episodes": tuple(episodes) if episodes is not None else None,
        }
    )
    policy.store.registry.record(key, manifest)
    manifest.metrics["call_seconds"] = call_seconds
    return manifest


def stage_task(spec: StageSpec, store: CacheStore, name: str | None = None) -> Task[..., StageManifest]:
    """The Prefect task of one stage (or, with ``name``, of one shard of it)."""
    policy = StageCachePolicy(
        store=store, stage=name or spec.name, code=tuple(str(p) for p in spec.code_paths())
    )

    def body(
        inputs: dict[str, Path | None],
        out_dir: Path,
        sections: dict[str, BaseModel],
        episodes: tuple[int, ...] | None = None,
    ) -> StageManifest:
        return run_stage(spec, policy, inputs, out_dir, sections, episodes)

    body.__name__ = (name or spec.name).replace("-", "_")
    body.__qualname__ = body.__name__
    return task(**_task_options(store, policy, name or spec.name))(body)


def merge_parts(spec: StageSpec, parts: Sequence[StageManifest], out_dir: Path) -> StageManifest:
    """Publish the union of shard outputs as ``out_dir``: tables concatenated row group by row group.

    ``parts`` come in episode order: shards cover disjoint, increasing episode ranges and each writes one row group per episode, so
    copying row groups in shard order gives the table an unsharded run writes. The manifest keeps the
    shards' params, code, inputs and backend (identical across shards) and combines their metrics.
    """
    if not parts:
        raise ValueError(f"{spec.name}: nothing to merge (no shards)")
    first = parts[0]
    started = min(p.started for p in parts)
    t0 = time.perf_counter()
    with staging(out_dir) as tmp:
        files = []
        for name in spec.outputs:
            schema = _schema_of(name)
            target = tmp / name
            with TableWriter(target, schema) as w:
                for part in parts:
                    pf = pq.ParquetFile(Path(part.out_dir) / name)
                    for rg in range(pf.num_row_groups):
                        w.write(pf.read_row_group(rg))
            files.append(target)
        metrics = combine_metrics([p.metrics for p in parts]) | {"merge_seconds": time.perf_counter() - t0}
        metrics.pop("call_seconds", None)
        write_manifest(
            tmp,
            spec.name,
            files,
            first.params,
            first.code_sha256,
            inputs=first.inputs,
            backend=first.backend,
            metrics=metrics,
            started=started,
        )
    return read_manifest(out_dir)


def merge_task(spec: StageSpec, store: CacheStore) -> Task[..., StageManifest]:
    """The Prefect task that merges a sharded stage's parts (cached on the parts' contents)."""
    name = f"{spec.name}-merge"
    policy = StageCachePolicy(store=store, stage=name, code=MERGE_CODE)

    def body(parts: list[StageManifest], part_dirs: list[Path], out_dir: Path) -> StageManifest:
        t0 = time.perf_counter()
        manifest = merge_parts(spec, parts, out_dir)
        assert policy.store is not None
        key = policy.key_for({"parts": parts, "part_dirs": part_dirs, "out_dir": out_dir})
        policy.store.registry.record(key, manifest)
        manifest.metrics["call_seconds"] = time.perf_counter() - t0
        return manifest

    body.__name__ = name.replace("-", "_")
    body.__qualname__ = body.__name__
    return task(**_task_options(store, policy, name))(body)


def _schema_of(filename: str) -> str:
    stem = Path(filename).stem
    if stem not in SCHEMAS:
        raise ValueError(f"{filename}: no declared table schema named {stem!r}; cannot merge shards")
    return stem


def combine_metrics(metrics: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Shard metrics as one: counts and seconds summed, fractions and means weighted, the rest per shard.

    Weights are ``frames`` when every shard reports it, else ``episodes``, else equal.
    """
    if not metrics:
        return {}
    weight_key = next(
        (k for k in ("frames", "episodes") if all(isinstance(m.get(k), int) for m in metrics)), None
    )
    weights = np.array([float(m[weight_key]) if weight_key else 1.0 for m in metrics])
    out: dict[str, Any] = {"shards": len(metrics)}
    for key in metrics[0]:
        values = [m.get(key) for m in metrics]
        if all(isinstance(v, bool) for v in values):
            out[key] = all(values)
        elif all(isinstance(v, int) for v in values) or key == "seconds":
            out[key] = sum(v for v in values if isinstance(v, int | float))
        elif all(isinstance(v, int | float) for v in values):
            out[key] = (
                float(np.average(np.asarray(values, dtype=float), weights=weights)) if weights.sum() else None
            )
        else:
            out[key] = values
    return out
