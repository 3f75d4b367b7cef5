"""The simulator's ground truth as tables: ``sim/phases.parquet`` (casual/precision segments from the
jittered waypoint times) and ``sim/oracle.parquet`` (world positions of the grippers' tool points and
objects, and with rendering mask centroid / bbox / area / median depth per camera), plus the LeRobot
feature spec of the sample data set.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from tasks.params import SampleParams
from tasks.sample import policies
from tasks.sample.camera import MASK_FIELDS
from tasks.sample.policies import Task
from tasks.sample.sim import CAMERA_KEY, JOINT_NAMES, EpisodeRecord, entities, env_state_names
from tasks.schemas import WORLD_CAMERA


def segment_rows(rec: EpisodeRecord, episode_index: int, task: Task) -> dict[str, list[Any]]:
    ph = policies.phases(task, rec.key_times)
    return {
        "episode_index": [episode_index] * len(ph),
        "start": [p.start for p in ph],
        "end": [p.end for p in ph],
        "label": [p.label for p in ph],
        "source": ["truth"] * len(ph),
        "note": [p.name for p in ph],
    }


def oracle_table(rec: EpisodeRecord, episode_index: int, task: Task) -> pa.Table:
    assert rec.world is not None
    names = entities(task)
    T, E, _ = rec.world.shape
    frame = np.repeat(np.arange(T), E)
    ent = np.tile(np.array(names, dtype=object), T)
    cols: dict[str, Any] = {
        "episode_index": np.full(T * E, episode_index),
        "frame_index": frame,
        "camera": [WORLD_CAMERA] * (T * E),
        "entity": ent.tolist(),
        "x": rec.world[:, :, 0].ravel(),
        "y": rec.world[:, :, 1].ravel(),
        "z": rec.world[:, :, 2].ravel(),
    }
    table = pa.table(cols)
    if rec.masks is None:
        return table
    cam: dict[str, Any] = {
        "episode_index": np.full(T * E, episode_index),
        "frame_index": frame,
        "camera": [CAMERA_KEY] * (T * E),
        "entity": ent.tolist(),
    }
    for f in MASK_FIELDS:
        v = rec.masks[f].ravel().astype(np.float32)
        cam[f] = pa.array(v, mask=np.isnan(v))
    cam_table = pa.table(cam)
    # Same columns in both parts: fill the other part's columns with nulls before concatenating.
    full = [c for c in (*cols, *MASK_FIELDS)]

    def pad(t: pa.Table) -> pa.Table:
        for c in full:
            if c not in t.column_names:
                typ = pa.float64() if c in ("x", "y", "z") else pa.float32()
                t = t.append_column(c, pa.nulls(t.num_rows, typ))
        return t.select(full)

    return pa.concat_tables([pad(table), pad(cam_table)])


def dataset_features(task: Task, params: SampleParams) -> dict[str, dict[str, Any]]:
    joints = {"dtype": "float32", "shape": (14,), "names": list(JOINT_NAMES)}
    names = env_state_names(task)
    features: dict[str, dict[str, Any]] = {
        "observation.state": dict(joints),
        "action": dict(joints),
        "observation.environment_state": {"dtype": "float32", "shape": (len(names),), "names": names},
    }
    if params.render == "top":
        features[CAMERA_KEY] = {
            "dtype": "video",
            "shape": (params.image_height, params.image_width, 3),
            "names": ["height", "width", "channels"],
        }
    return features
