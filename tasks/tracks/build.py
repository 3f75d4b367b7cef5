"""tracks stage: per-frame 2D detections of every task entity, per camera (paper §A, object tracking).

    espada stage tracks --dataset DIR --out DIR [--keyframes FILE] [--episodes 0,3-5]
    build_tracks(inputs, params, out_dir) -> StageResult   # writes OUT/tracks.parquet (tasks.contract)

The backend is chosen by ``params.backend``:

* ``oracle`` — the simulator's own masks: the camera rows of ``DATASET/sim/oracle.parquet`` (written
  by ``espada sample aloha --render top``) become tracks with ``score = 1`` and ``source = "oracle"``.
  Frames where an entity is not visible keep their row, with null bbox/centroid/area/depth/score.
* ``grounded_sam2`` — open-vocabulary tracking of the entity prompts in the camera videos (Grounding
  DINO + SAM2 video propagation, keyframe seeding, keep-alive, re-detection) with depth sampled at each
  mask (Depth Anything V2 or the dataset's depth stream); masks stored as COCO RLE. See
  :mod:`tasks.tracks.grounded_sam2`; the manifest reports ``tracked_fraction`` (paper: about 89%).

Oracle: entities are the ``params.entities`` present in the source; declared entities that are absent
are recorded in the manifest (``backend.missing_entities``), and an error is raised when none is found.
``grounded_sam2`` tracks every declared entity (one row per frame each; ``track_id = -1`` while it has
no track) and lists those never found in ``metrics.per_episode.*.never_found``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from tasks.contract import StageInputs, StageResult
from tasks.errors import InputError
from tasks.params import Params, TracksParams
from tasks.schemas import ORACLE_FILE, TRACKS, TRACKS_FILE, WORLD_CAMERA, TableWriter, read_table
from tasks.tracks.backend import BackendRun, select_cameras


def _oracle_backend(
    dataset: Path, params: TracksParams, episodes: Sequence[int] | None
) -> tuple[pa.Table, dict[str, Any]]:
    path = Path(dataset) / ORACLE_FILE
    oracle = read_table(path, "oracle")
    if episodes is not None:
        oracle = oracle.filter(pc.is_in(oracle.column("episode_index"), pa.array(list(episodes), pa.int64())))
    cams = oracle.column("camera")
    camera_rows = oracle.filter(pc.not_equal(cams, WORLD_CAMERA))
    if camera_rows.num_rows == 0:
        raise InputError(
            f"{path}: has only camera='world' rows, no per-camera masks; generate the sample with "
            "'--render top', or use relations.source: world (no tracks needed)"
        )
    available = sorted(set(camera_rows.column("camera").to_pylist()))
    chosen = select_cameras(available, params.cameras, str(path))
    camera_rows = camera_rows.filter(pc.is_in(camera_rows.column("camera"), pa.array(chosen)))
    present = set(camera_rows.column("entity").to_pylist())
    declared = [e.name for e in params.entities]
    found = [n for n in declared if n in present]
    if not found:
        raise InputError(
            f"{path}: none of the entities {declared} (tracks.entities in params.yaml) has camera rows; "
            f"entities present: {sorted(present)}"
        )
    rows = camera_rows.filter(pc.is_in(camera_rows.column("entity"), pa.array(found)))
    ids = {n: i for i, n in enumerate(declared)}
    entity = rows.column("entity").to_pylist()
    seen = pc.and_(pc.is_valid(rows.column("centroid_u")), pc.is_valid(rows.column("centroid_v")))
    score = pc.if_else(seen, pa.scalar(1.0, pa.float32()), pa.scalar(None, pa.float32()))
    table = pa.table(
        {
            "episode_index": rows.column("episode_index"),
            "frame_index": rows.column("frame_index"),
            "camera": rows.column("camera"),
            "entity": rows.column("entity"),
            "track_id": pa.array([ids[e] for e in entity], pa.int32()),
            **{
                c: rows.column(c)
                for c in (
                    "bbox_x0",
                    "bbox_y0",
                    "bbox_x1",
                    "bbox_y1",
                    "centroid_u",
                    "centroid_v",
                    "area",
                    "depth",
                )
            },
            "score": score,
            "source": pa.array(["oracle"] * rows.num_rows, pa.string()),
        }
    )
    info = {
        "name": "oracle",
        "source_file": ORACLE_FILE,
        "cameras": chosen,
        "entities": found,
        "missing_entities": [n for n in declared if n not in present],
    }
    return table, info


def _grounded_sam2_backend(
    dataset: Path, params: TracksParams, episodes: Sequence[int] | None, keyframes: Path | None
) -> BackendRun:
    from tasks.tracks.grounded_sam2 import grounded_sam2_backend

    return grounded_sam2_backend(dataset, params, episodes, keyframes)


def _oracle_run(
    dataset: Path, params: TracksParams, episodes: Sequence[int] | None, keyframes: Path | None
) -> BackendRun:
    if keyframes is not None:
        raise InputError(
            f"--keyframes {keyframes}: the oracle backend takes the simulator's masks; keyframes seed the "
            "grounded_sam2 backend (tracks.backend: grounded_sam2)"
        )
    table, info = _oracle_backend(dataset, params, episodes)
    order = pc.sort_indices(
        table,
        sort_keys=[
            ("episode_index", "ascending"),
            ("frame_index", "ascending"),
            ("camera", "ascending"),
            ("track_id", "ascending"),
        ],
    )
    table = table.take(order)
    eps = table.column("episode_index").to_numpy()
    bounds = np.flatnonzero(np.diff(eps)) + 1
    pieces = [
        table.slice(int(a), int(b - a))
        for a, b in zip(np.concatenate([[0], bounds]), np.concatenate([bounds, [eps.size]]), strict=True)
    ]
    return BackendRun(iter(pieces), info)


BACKENDS: dict[str, Callable[[Path, TracksParams, Sequence[int] | None, Path | None], BackendRun]] = {
    "oracle": _oracle_run,
    "grounded_sam2": _grounded_sam2_backend,
}


def build_tracks(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """The tracks stage: ``OUT/tracks.parquet`` (schema ``tracks``), one row group per episode."""
    tp = params.tracks
    backend = BACKENDS[tp.backend]
    run = backend(inputs["dataset"], tp, inputs.episodes, inputs.get("keyframes"))
    out = out_dir / TRACKS_FILE
    rows = valid = 0
    episodes: set[int] = set()
    with TableWriter(out, "tracks") as w:
        for table in run.episodes:
            w.write(table)
            rows += table.num_rows
            valid += pc.sum(pc.is_valid(table.column("score"))).as_py() or 0
            episodes.update(pc.unique(table.column("episode_index")).to_pylist())
    return StageResult(
        outputs=[TRACKS_FILE],
        backend=run.info,
        metrics={
            "rows": rows,
            "detected_rows": int(valid),
            "detected_fraction": float(valid / rows) if rows else 0.0,
            "episodes": len(episodes),
            **run.metrics,
        },
        timings=run.timings,
    )


__all__ = ["BACKENDS", "TRACKS", "build_tracks", "select_cameras"]
