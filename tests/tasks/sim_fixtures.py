"""Synthetic simulator outputs (``sim/oracle.parquet``, ``sim/cameras.json``) for perception-stage tests.

A gripper approaches a cube, grasps it, carries it away and lets go: world positions are scripted and
projected into one pinhole camera, so back-projection and distances have known answers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa

from tasks.schemas import write_table
from tests.factories import EPISODE_META_COLUMNS

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
CAMERA = "observation.images.top"


def scripted_world(length: int = 120) -> dict[str, np.ndarray]:
    """Positions (T, 3), in the camera frame (z forward, ~1 m away), of a gripper, a cube and a far box."""
    t = np.arange(length)
    a, b, c = int(0.35 * length), int(0.55 * length), int(0.8 * length)
    cube0 = np.array([0.0, 0.0, 1.0])
    gripper = np.zeros((length, 3))
    above = cube0 - np.array([0.0, 0.0, 0.10])
    start = above + np.array(
        [0.24, -0.12, -0.30]
    )  # mostly along the camera axis: r_t closes about as fast as it moves
    gripper[:a] = start + (above - start) * (t[:a, None] / a)  # long approach
    gripper[a:b] = above + np.array([0, 0, 0.09]) * ((t[a:b, None] - a) / (b - a))  # slow descent
    lift = (
        above + np.array([0, 0, 0.09]) + np.array([0.3, 0.1, -0.1]) * ((t[b:c, None] - b) / (c - b))
    )  # fast carry
    gripper[b:c] = lift
    gripper[c:] = lift[-1]
    cube = np.tile(cube0, (length, 1))
    cube[b:] = gripper[b:] + np.array([0, 0, 0.01])
    box = np.tile([-0.5, 0.3, 1.5], (length, 1))
    return {"right_gripper": gripper, "cube": cube, "box": box}


def project(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    uvw = (K @ p.T).T
    return uvw[:, 0] / uvw[:, 2], uvw[:, 1] / uvw[:, 2], p[:, 2]


def write_oracle(
    root: Path,
    episodes: int = 1,
    length: int = 120,
    hidden: dict[str, tuple[int, int]] | None = None,
    cameras_json: bool = True,
) -> dict[str, np.ndarray]:
    """Write ``root/sim/oracle.parquet`` (world and camera rows) and ``sim/cameras.json``.

    ``hidden`` maps an entity to a frame range ``[a, b)`` where its camera detection is missing.
    World rows hold the same (camera-frame) coordinates, so both sources must agree.
    """
    world = scripted_world(length)
    rows: dict[str, list] = {
        k: []
        for k in (
            "episode_index",
            "frame_index",
            "camera",
            "entity",
            "x",
            "y",
            "z",
            "centroid_u",
            "centroid_v",
            "bbox_x0",
            "bbox_y0",
            "bbox_x1",
            "bbox_y1",
            "area",
            "depth",
        )
    }
    for ep in range(episodes):
        for name, p in world.items():
            u, v, z = project(p)
            lo, hi = (hidden or {}).get(name, (0, 0))
            for f in range(length):
                for cam in ("world", CAMERA):
                    rows["episode_index"].append(ep)
                    rows["frame_index"].append(f)
                    rows["camera"].append(cam)
                    rows["entity"].append(name)
                    is_world = cam == "world"
                    seen = not (lo <= f < hi)
                    for k, val in zip("xyz", p[f], strict=True):
                        rows[k].append(float(val) if is_world else None)
                    cam_vals = {
                        "centroid_u": u[f],
                        "centroid_v": v[f],
                        "bbox_x0": u[f] - 5,
                        "bbox_y0": v[f] - 5,
                        "bbox_x1": u[f] + 5,
                        "bbox_y1": v[f] + 5,
                        "area": 100.0,
                        "depth": z[f],
                    }
                    for k, val in cam_vals.items():
                        rows[k].append(float(val) if (not is_world and seen) else None)
    write_table(pa.table(rows), root / "sim" / "oracle.parquet", "oracle")
    if cameras_json:
        (root / "sim" / "cameras.json").write_text(
            json.dumps({"cameras": {CAMERA: {"K": K.tolist(), "width": 320, "height": 240}}})
        )
    return world


def write_v3_dataset(
    root: Path,
    lengths: list[int],
    dim: int = 4,
    fps: int = 50,
    names: list[str] | None = None,
    seed: int = 0,
    stats: bool = True,
) -> Path:
    """A minimal LeRobot v3.0 layout written directly with pyarrow (state/action only; fast).

    Smooth random joint trajectories; the last dimension is named ``gripper`` and holds a command in
    ``[0, 1]`` that closes once mid-episode. ``meta/stats.json`` carries the action min/max when ``stats``.
    """
    import pyarrow.parquet as pq

    names = names or [f"joint_{i}" for i in range(dim - 1)] + ["gripper"]
    rng = np.random.default_rng(seed)
    feats = {
        "action": {"dtype": "float32", "shape": [dim], "names": names},
        "observation.state": {"dtype": "float32", "shape": [dim], "names": names},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v3.0",
        "robot_type": "synthetic",
        "fps": fps,
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "features": feats,
        "chunks_size": 1000,
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
    }
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "data" / "chunk-000").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    cols: dict[str, list] = {
        "episode_index": [],
        "frame_index": [],
        "timestamp": [],
        "index": [],
        "action": [],
        "observation.state": [],
    }
    eps: dict[str, list] = {k: [] for k in EPISODE_META_COLUMNS}
    start = 0
    all_actions = []
    for ep, n in enumerate(lengths):
        q = np.cumsum(rng.normal(scale=0.02, size=(n + 1, dim)), axis=0)
        q[:, -1] = np.clip(1.0 - (np.arange(n + 1) - n // 2) / 10.0, 0.0, 1.0)  # gripper closes mid-episode
        act = q[1:].astype(np.float32)
        all_actions.append(act)
        cols["episode_index"] += [ep] * n
        cols["frame_index"] += list(range(n))
        cols["timestamp"] += [f / fps for f in range(n)]
        cols["index"] += list(range(start, start + n))
        cols["action"] += act.tolist()
        cols["observation.state"] += q[:n].astype(np.float32).tolist()
        for k, v in (
            ("episode_index", ep),
            ("length", n),
            ("tasks", ["synthetic task"]),
            ("data/chunk_index", 0),
            ("data/file_index", 0),
            ("dataset_from_index", start),
            ("dataset_to_index", start + n),
        ):
            eps[k].append(v)
        start += n
    vec = pa.list_(pa.float32(), dim)
    table = pa.table(
        {
            "episode_index": pa.array(cols["episode_index"], pa.int64()),
            "frame_index": pa.array(cols["frame_index"], pa.int64()),
            "timestamp": pa.array(cols["timestamp"], pa.float32()),
            "index": pa.array(cols["index"], pa.int64()),
            "action": pa.array(cols["action"], vec),
            "observation.state": pa.array(cols["observation.state"], vec),
        }
    )
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table(eps), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    if stats:
        a = np.concatenate(all_actions)
        (root / "meta" / "stats.json").write_text(
            json.dumps({"action": {"min": a.min(0).tolist(), "max": a.max(0).tolist()}})
        )
    return root
