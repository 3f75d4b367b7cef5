"""Add the top camera's mask rows to a copy of a state-only simulated sample (no video), for camera relations.

    python benchmarks/camera_masks.py SAMPLE OUT [--height 240 --width 320] [--every 3 --offset 0]  # in parallel
    python benchmarks/camera_masks.py SAMPLE OUT --merge [--episodes N]                             # then the dataset

``espada sample aloha --render top`` renders RGB, depth and segmentation and encodes the video; on a
loaded CPU the encoding and the colour images cost most of it. This script replays each episode's
recorded actions in the joint-space model from its initial state (the sample's own replay, which
:func:`tasks.evaluate.replay.check_reproduces` shows reproduces the recorded states), renders the top
camera at each frame with the sample's own camera (:class:`tasks.sample.camera.SceneCamera`) and writes
the same per-entity mask rows the sample writes with ``--render top`` (centroid, bbox, area, median
depth; :func:`tasks.sample.camera.entity_mask_stats`). ``OUT`` gets ``meta`` and ``data`` linked from
``SAMPLE``, ``sim/`` copied with the camera rows appended to ``oracle.parquet`` and ``cameras.json``
for the rendered size (``--every K --offset I`` renders every K-th episode from the I-th, each into its own
file under ``OUT.parts/``, so a few processes share the work; ``--merge`` writes ``OUT`` from the parts,
``--episodes N``: the first N episodes, which must all be rendered). Then ``espada stage tracks`` (oracle backend) and ``espada stage relations``
(``relations.source: camera``) give the camera's back-projected gripper centers, as on a rendered sample.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tasks.dataset.reader import DatasetReader
from tasks.sample.camera import MASK_FIELDS, entity_mask_stats
from tasks.sample.sim import CAMERA_KEY, _camera, _geom_ids, cameras_json, entities, joint_environment
from tasks.schemas import ORACLE_FILE, write_table


def episode_masks(task: str, pose: np.ndarray, actions: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(T, E, len(MASK_FIELDS))`` mask statistics per frame (NaN where an entity is not visible)."""
    env = joint_environment(task)  # type: ignore[arg-type]
    env.task.object_pose = np.asarray(pose, float)
    env.reset()
    physics = env.physics
    cam = _camera(task, height, width)  # type: ignore[arg-type]
    geoms = _geom_ids(physics, task)  # type: ignore[arg-type]
    T = actions.shape[0]
    out = np.full((T, len(geoms), len(MASK_FIELDS)), np.nan)
    for t in range(T):
        _rgb, depth, seg = cam.render(physics.data.ptr)
        for e, stats in enumerate(entity_mask_stats(seg, depth, geoms)):
            for j, f in enumerate(MASK_FIELDS):
                v = stats[f]
                if v is not None:
                    out[t, e, j] = v
        env.step(actions[t])
    return out


def render_part(sample: Path, parts: Path, every: int, offset: int, height: int, width: int) -> None:
    """Camera rows of every ``every``-th episode from the ``offset``-th, each into ``parts/rows_EPISODE.parquet``."""
    doc = json.loads((sample / "sim" / "episodes.json").read_text())
    task = str(doc["task"])
    poses = {int(e["episode_index"]): np.asarray(e["object_pose"], float) for e in doc["episodes"]}
    names = entities(task)  # type: ignore[arg-type]
    reader = DatasetReader(sample)
    parts.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    todo = [
        e for e in sorted(reader.episodes)[offset::every] if not (parts / f"rows_{e:05d}.parquet").is_file()
    ]
    for ep in reader.iter_episodes(todo):  # episodes rendered by an earlier run are kept
        m = episode_masks(task, poses[ep.index], ep.action.astype(np.float64), height, width)
        T, E = m.shape[:2]
        cols: dict[str, object] = {
            "episode_index": np.full(T * E, ep.index, np.int64),
            "frame_index": np.repeat(np.arange(T, dtype=np.int64), E),
            "camera": [CAMERA_KEY] * (T * E),
            "entity": list(names) * T,
        }
        for j, f in enumerate(MASK_FIELDS):
            v = m[:, :, j].ravel().astype(np.float32)
            cols[f] = pa.array(v, mask=np.isnan(v))
        tmp = parts / f".rows_{ep.index:05d}.tmp"
        pq.write_table(pa.table(cols), tmp)
        tmp.rename(parts / f"rows_{ep.index:05d}.parquet")
        print(f"episode {ep.index}: {T} frames rendered ({time.perf_counter() - t0:.0f} s)", flush=True)


def merge(sample: Path, out: Path, parts: Path, height: int, width: int, episodes: int | None) -> None:
    """``out``: the sample's ``meta``/``data`` linked, ``sim/`` copied, the parts' camera rows appended."""
    if out.exists():
        sys.exit(f"{out}: exists; refusing to replace it")
    task = str(json.loads((sample / "sim" / "episodes.json").read_text())["task"])
    world = pq.read_table(sample / ORACLE_FILE)
    wanted = sorted(DatasetReader(sample).episodes)[:episodes]
    missing = [e for e in wanted if not (parts / f"rows_{e:05d}.parquet").is_file()]
    if missing:
        sys.exit(f"{parts}: episodes {missing} are not rendered yet")
    cam = pa.concat_tables([pq.read_table(parts / f"rows_{e:05d}.parquet") for e in wanted])
    for c in ("x", "y", "z"):
        cam = cam.append_column(c, pa.nulls(cam.num_rows, pa.float64()))
    cam = cam.select(world.column_names).cast(world.schema)
    out.mkdir(parents=True)
    for part in ("meta", "data"):
        (out / part).symlink_to((sample / part).resolve())
    shutil.copytree(sample / "sim", out / "sim")
    write_table(pa.concat_tables([world, cam]), out / ORACLE_FILE, "oracle")
    cams = cameras_json(task, height, width)  # type: ignore[arg-type]
    (out / "sim" / "cameras.json").write_text(json.dumps(cams, indent=2) + "\n")
    n = len(set(cam.column("episode_index").to_pylist()))
    print(f"{n} episodes of camera rows ({height}x{width}) -> {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sample", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--height", type=int, default=240)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--every", type=int, default=1, help="render every K-th episode ...")
    ap.add_argument("--offset", type=int, default=0, help="... from the I-th")
    ap.add_argument("--merge", action="store_true", help="write OUT from OUT.parts/")
    ap.add_argument("--episodes", type=int, default=None, help="--merge: the first N episodes only")
    a = ap.parse_args()
    parts = a.out.parent / (a.out.name + ".parts")
    if a.merge:
        merge(a.sample, a.out, parts, a.height, a.width, a.episodes)
        return
    render_part(a.sample, parts, a.every, a.offset, a.height, a.width)


if __name__ == "__main__":
    main()
