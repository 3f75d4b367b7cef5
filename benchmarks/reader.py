"""Time the episode reader against lerobot's own LeRobotDataset on the real G1 dataset.

    .venv/bin/python benchmarks/reader.py [--dataset ../shared/datasets/g1_pick_bottle] [--frames-sample 2000]

Reads `action` and `observation.state` of every episode:
- ours on the v2.1 original, and on a v3.0 copy written through lerobot's API (state and action only,
  cached under data/bench/);
- lerobot on the same v3.0 copy: whole-episode slices of `hf_dataset` (the fastest lerobot path) and
  `dataset[i]` frame by frame (what training code does; timed on a sample of frames and scaled).
Prints seconds and ratios measured in the same run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from tasks.dataset.reader import DatasetReader

ROOT = Path(__file__).resolve().parents[1]


def build_v3_copy(src: Path, dst: Path) -> Path:
    """Write src's state and action as a v3.0 dataset through lerobot's API (once; cached)."""
    if (dst / "meta" / "info.json").is_file():
        return dst
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    reader = DatasetReader(src)
    feats = {
        k: {
            "dtype": "float32",
            "shape": reader.info.features[k].shape,
            "names": list(reader.info.names(k) or []),
        }
        for k in ("observation.state", "action")
    }
    tmp = dst.with_name(dst.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    ds = LeRobotDataset.create(
        "bench/g1_v3", fps=int(reader.info.fps), features=feats, root=tmp, use_videos=False
    )
    for ep in reader.iter_episodes():
        for t in range(len(ep)):
            ds.add_frame({"observation.state": ep.state[t], "action": ep.action[t], "task": ep.meta.tasks[0]})
        ds.save_episode()
    ds.finalize()
    tmp.rename(dst)
    return dst


def time_ours(root: Path) -> tuple[float, int]:
    t = time.perf_counter()
    n = 0
    for ep in DatasetReader(root).iter_episodes():
        n += int(ep.action.shape[0] + ep.state.shape[0] * 0)
    return time.perf_counter() - t, n


def time_lerobot_slices(root: Path) -> tuple[float, int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    t = time.perf_counter()
    ds = LeRobotDataset("bench/g1_v3", root=root, video_backend="pyav")
    hf = ds.hf_dataset.with_format("numpy", columns=["action", "observation.state"])
    n = 0
    for ep in range(ds.meta.total_episodes):
        lo = int(ds.meta.episodes["dataset_from_index"][ep])
        hi = int(ds.meta.episodes["dataset_to_index"][ep])
        rows = hf[lo:hi]
        n += int(np.asarray(rows["action"]).shape[0] + np.asarray(rows["observation.state"]).shape[0] * 0)
    return time.perf_counter() - t, n


def time_lerobot_frames(root: Path, sample: int) -> tuple[float, int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("bench/g1_v3", root=root, video_backend="pyav")
    t = time.perf_counter()
    for i in range(sample):
        item = ds[i]
        _ = item["action"], item["observation.state"]
    per_frame = (time.perf_counter() - t) / sample
    return per_frame * len(ds), len(ds)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=ROOT.parent / "shared/datasets/g1_pick_bottle")
    ap.add_argument("--cache", type=Path, default=ROOT / "data/bench/g1_v3")
    ap.add_argument("--frames-sample", type=int, default=2000)
    args = ap.parse_args()

    t0 = time.perf_counter()
    v3 = build_v3_copy(args.dataset, args.cache)
    print(f"v3.0 copy: {v3} ({time.perf_counter() - t0:.1f} s, cached after the first run)")

    rows = []
    ours_v21, n = time_ours(args.dataset)
    rows.append(("espada reader, v2.1 original", ours_v21, n))
    ours_v3, n3 = time_ours(v3)
    rows.append(("espada reader, v3.0 copy", ours_v3, n3))
    lr_slices, n4 = time_lerobot_slices(v3)
    rows.append(("lerobot hf_dataset episode slices, v3.0", lr_slices, n4))
    lr_frames, n5 = time_lerobot_frames(v3, args.frames_sample)
    rows.append((f"lerobot dataset[i] per frame, v3.0 (est. from {args.frames_sample})", lr_frames, n5))
    assert n == n3 == n4 == n5, (n, n3, n4, n5)

    print(f"\nread action + observation.state of {n} frames, {args.dataset.name}")
    print(f"{'reader':<58} {'seconds':>8} {'frames/s':>12} {'vs espada v3':>13}")
    for name, sec, frames in rows:
        print(f"{name:<58} {sec:8.3f} {frames / sec:12,.0f} {sec / ours_v3:12.1f}x")


if __name__ == "__main__":
    main()
