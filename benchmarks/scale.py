"""Scale benchmark: a synthetic 1,000-episode, 1,500-frame LeRobot v3.0 dataset through propagate and compile.

    .venv/bin/python benchmarks/scale.py                       # 1000 x 1500, through the Prefect flows
    .venv/bin/python benchmarks/scale.py --episodes 100 --direct   # smaller, stage functions only

The dataset is written directly with pyarrow in lerobot's v3.0 layout (``meta/info.json``,
``meta/stats.json``, ``meta/tasks.parquet``, ``meta/episodes/chunk-000/file-000.parquet``,
``data/chunk-000/file-NNN.parquet``, 100 episodes per data file), which takes seconds where lerobot's
``add_frame`` loop would take minutes. Every episode is a time-warped, noisy copy of one bimanual
reach-grasp-transfer-place trajectory (14 joints, two grippers that close and open), so banded DTW has
real structure to align. Episode 0's phase boundaries are its seed labels.

Then propagate (``rho``, shards and workers from the command line) and compile with
``write_dataset: false`` (the replica index only) run through the same Prefect stage flows as
``espada flow``, on a fresh cache. Printed: the time of each step and the peak resident memory of this
process and of its largest child (the temporary Prefect API server), read from ``getrusage``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

JOINTS = [
    f"{side}_{j}"
    for side in ("left", "right")
    for j in ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")
]
FPS = 50
PHASES = (("casual", 0.30), ("precision", 0.15), ("casual", 0.25), ("precision", 0.15), ("casual", 0.15))
"""Nominal phase fractions of an episode: reach, grasp, transfer, place, retreat."""


def base_trajectory(n: int, rng: np.random.Generator) -> tuple[np.ndarray, list[int]]:
    """A smooth (n, 14) joint trajectory on a nominal phase clock, and its phase boundaries."""
    edges = np.concatenate([[0.0], np.cumsum([f for _, f in PHASES])])
    knots = rng.normal(scale=0.6, size=(len(edges), 14))
    t = np.linspace(0.0, 1.0, n)
    q = np.stack([np.interp(t, edges, knots[:, j]) for j in range(14)], axis=1)
    kernel = np.hanning(25)
    kernel /= kernel.sum()
    q = np.stack(
        [np.convolve(np.pad(q[:, j], 12, mode="edge"), kernel, mode="valid") for j in range(14)], axis=1
    )
    for g, (first, last) in ((6, (1, 3)), (13, (2, 3))):  # left closed grasp..place, right transfer..place
        closed = (t >= edges[first]) & (t < edges[last + 1])
        q[:, g] = np.where(closed, 0.1, 0.9)
    bounds = np.rint(edges * n).astype(int).tolist()
    return q.astype(np.float32), bounds


def warp(q: np.ndarray, bounds: list[int], n: int, rng: np.random.Generator) -> tuple[np.ndarray, list[int]]:
    """Re-time ``q`` to ``n`` frames with each phase stretched by its own factor, plus sensor noise."""
    durations = np.diff(bounds) * rng.uniform(0.7, 1.3, size=len(bounds) - 1)
    new_edges = np.concatenate([[0.0], np.cumsum(durations)])
    new_edges *= (n - 1) / new_edges[-1]
    src = np.interp(np.arange(n), new_edges, np.asarray(bounds, float) * (len(q) - 1) / bounds[-1])
    idx = np.clip(src, 0, len(q) - 1)
    lo = np.floor(idx).astype(int)
    hi = np.minimum(lo + 1, len(q) - 1)
    w = (idx - lo)[:, None]
    out = (1 - w) * q[lo] + w * q[hi] + rng.normal(scale=0.003, size=(n, q.shape[1]))
    return out.astype(np.float32), np.rint(new_edges).astype(int).tolist()


def _list_array(x: np.ndarray) -> pa.Array:
    return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1), pa.float32()), x.shape[1])


def write_dataset(
    root: Path, episodes: int, frames: int, per_file: int = 100, seed: int = 0
) -> list[list[int]]:
    """Write the synthetic dataset; return every episode's phase boundaries."""
    rng = np.random.default_rng(seed)
    base, bounds = base_trajectory(frames, rng)
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    all_bounds: list[list[int]] = []
    ep_rows: dict[str, list] = {
        k: []
        for k in (
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
            "meta/episodes/chunk_index",
            "meta/episodes/file_index",
        )
    }
    lo = np.full(14, np.inf)
    hi = np.full(14, -np.inf)
    index = 0
    for file_index, start in enumerate(range(0, episodes, per_file)):
        cols: dict[str, list[np.ndarray]] = {k: [] for k in ("state", "action", "ts", "fi", "ei", "ix")}
        for ep in range(start, min(start + per_file, episodes)):
            q, b = (base, bounds) if ep == 0 else warp(base, bounds, frames, rng)
            all_bounds.append(b)
            action = np.concatenate([q[1:], q[-1:]], axis=0)
            cols["state"].append(q)
            cols["action"].append(action)
            cols["ts"].append(np.arange(frames, dtype=np.float32) / FPS)
            cols["fi"].append(np.arange(frames, dtype=np.int64))
            cols["ei"].append(np.full(frames, ep, dtype=np.int64))
            cols["ix"].append(np.arange(index, index + frames, dtype=np.int64))
            lo, hi = np.minimum(lo, action.min(axis=0)), np.maximum(hi, action.max(axis=0))
            for k, v in (
                ("episode_index", ep),
                ("tasks", ["synthetic bimanual transfer"]),
                ("length", frames),
                ("data/chunk_index", 0),
                ("data/file_index", file_index),
                ("dataset_from_index", index),
                ("dataset_to_index", index + frames),
                ("meta/episodes/chunk_index", 0),
                ("meta/episodes/file_index", 0),
            ):
                ep_rows[k].append(v)
            index += frames
        n = sum(len(x) for x in cols["ei"])
        table = pa.table(
            {
                "observation.state": _list_array(np.concatenate(cols["state"])),
                "action": _list_array(np.concatenate(cols["action"])),
                "timestamp": pa.array(np.concatenate(cols["ts"])),
                "frame_index": pa.array(np.concatenate(cols["fi"])),
                "episode_index": pa.array(np.concatenate(cols["ei"])),
                "index": pa.array(np.concatenate(cols["ix"])),
                "task_index": pa.array(np.zeros(n, dtype=np.int64)),
            }
        )
        pq.write_table(table, root / "data" / "chunk-000" / f"file-{file_index:03d}.parquet")
    pq.write_table(pa.table(ep_rows), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(
        pa.table({"task_index": [0], "task": ["synthetic bimanual transfer"]}),
        root / "meta" / "tasks.parquet",
    )
    vec = {"dtype": "float32", "shape": [14], "names": JOINTS}
    info = {
        "codebase_version": "v3.0",
        "robot_type": "synthetic_aloha",
        "total_episodes": episodes,
        "total_frames": index,
        "total_tasks": 1,
        "chunks_size": 1000,
        "data_files_size_in_mb": 100,
        "video_files_size_in_mb": 500,
        "fps": FPS,
        "splits": {"train": f"0:{episodes}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": {
            "observation.state": vec,
            "action": vec,
            **{
                k: {"dtype": t, "shape": [1], "names": None}
                for k, t in (
                    ("timestamp", "float32"),
                    ("frame_index", "int64"),
                    ("episode_index", "int64"),
                    ("index", "int64"),
                    ("task_index", "int64"),
                )
            },
        },
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (root / "meta" / "stats.json").write_text(
        json.dumps({"action": {"min": lo.tolist(), "max": hi.tolist()}})
    )
    return all_bounds


def write_seed_labels(path: Path, bounds: list[int]) -> None:
    from tasks.schemas import write_table

    starts, ends = bounds[:-1], bounds[1:]
    write_table(
        {
            "episode_index": [0] * len(PHASES),
            "start": starts,
            "end": ends,
            "label": [p for p, _ in PHASES],
            "source": ["truth"] * len(PHASES),
        },
        path,
        "segments",
    )


class MemoryWatch:
    """Peak RSS of this process (the kernel's own high-water mark) and, sampled every 0.1 s, of this
    process plus its descendants (the temporary Prefect API server), MiB."""

    def __init__(self) -> None:
        import threading

        import psutil

        self.proc = psutil.Process()
        self.tree_peak = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import psutil

        while not self._stop.wait(0.1):
            total = 0
            for p in [self.proc, *self.proc.children(recursive=True)]:
                with contextlib.suppress(psutil.Error):
                    total += p.memory_info().rss
            self.tree_peak = max(self.tree_peak, total / 2**20)

    def stop(self) -> tuple[float, float]:
        self._stop.set()
        self._thread.join()
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, self.tree_peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--frames", type=int, default=1500)
    ap.add_argument(
        "--shards",
        type=int,
        default=1,
        help="propagate episode shards (mapped tasks); each shard re-fits the dataset's feature "
        "statistics, so on 2 cores one shard with 2 threads is fastest",
    )
    ap.add_argument("--workers", type=int, default=2, help="propagate worker threads (an execution option)")
    ap.add_argument("--rho", default=None, help="propagate.rho (default: params.yaml's)")
    ap.add_argument("--direct", action="store_true", help="call the stage functions without Prefect")
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    args = ap.parse_args()

    work = args.keep or Path(tempfile.mkdtemp(prefix="espada-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("PREFECT_HOME", str(work / ".prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ["ESPADA_CACHE"] = str(work / ".espada-cache")
    import yaml

    from tasks.params import load_params

    doc = yaml.safe_load((ROOT / "params.yaml").read_text())
    if args.rho is not None:
        doc["propagate"]["rho"] = args.rho if args.rho == "auto" else float(args.rho)
    doc["compile"]["write_dataset"] = False
    params_path = work / "params.yaml"
    params_path.write_text(yaml.safe_dump(doc))
    params = load_params(params_path)

    watch = MemoryWatch()
    t0 = time.perf_counter()
    dataset = work / "dataset"
    if dataset.exists():
        shutil.rmtree(dataset)
    bounds = write_dataset(dataset, args.episodes, args.frames)
    seed = work / "seed" / "segments.parquet"
    write_seed_labels(seed, bounds[0])
    t_write = time.perf_counter() - t0
    size = sum(f.stat().st_size for f in dataset.rglob("*") if f.is_file()) / 2**20
    print(
        f"dataset: {args.episodes} episodes x {args.frames} frames ({args.episodes * args.frames:,} frames, "
        f"{size:.0f} MiB) written in {t_write:.1f} s -> {dataset}"
    )
    print(
        f"propagate.rho={params.propagate.rho} workers={args.workers} shards={args.shards}; "
        f"compile.write_dataset=false"
    )

    data = work / "data"
    for d in (data / "05_propagate", data / "06_compile"):
        shutil.rmtree(d, ignore_errors=True)
    times: dict[str, float] = {}
    if args.direct:
        from tasks.contract import run_stage
        from tasks.execution import execution

        with execution(workers=args.workers):
            t = time.perf_counter()
            run_stage(
                "propagate", {"dataset": dataset, "seed_labels": seed.parent}, params, data / "05_propagate"
            )
            times["propagate"] = time.perf_counter() - t
            t = time.perf_counter()
            compiled = run_stage(
                "compile", {"dataset": dataset, "labels": data / "05_propagate"}, params, data / "06_compile"
            )
            assert compiled.manifest is not None  # a stage that ran or was current has its manifest
            man = compiled.manifest
            times["compile"] = time.perf_counter() - t
    else:
        from flows.pipeline import STAGE_FLOWS

        t = time.perf_counter()
        r = STAGE_FLOWS["propagate"](
            out=str(data / "05_propagate"),
            inputs={"dataset": str(dataset), "seed_labels": str(seed.parent)},
            params=str(params_path),
            project=str(work),
            shards=args.shards,
            workers=args.workers,
        )
        times["propagate (flow, incl. Prefect start-up)"] = time.perf_counter() - t
        times["  of which in stage code"] = r["stage_seconds"] or 0.0
        t = time.perf_counter()
        r = STAGE_FLOWS["compile"](
            out=str(data / "06_compile"),
            inputs={"dataset": str(dataset), "labels": str(data / "05_propagate")},
            params=str(params_path),
            project=str(work),
        )
        times["compile (flow)"] = time.perf_counter() - t
        times["  of which in stage code "] = r["stage_seconds"] or 0.0
        from tasks.manifest import read_manifest

        man = read_manifest(data / "06_compile")
    summary = json.loads((data / "06_compile" / "compile.json").read_text())
    for k, v in times.items():
        print(f"{k:45s} {v:8.1f} s")
    rss, tree = watch.stop()
    print(
        f"compile: {summary['frames_in']:,} frames -> {summary['replicas']:,} replicas, "
        f"{summary['frames_out']:,} replica-index rows, mean speed-up {summary['mean_speedup']:.2f}x; "
        f"manifest {man.sha256[:12]}"
    )
    print(
        f"peak RSS: this process {rss:.0f} MiB; with its children (Prefect's API server) {tree:.0f} MiB "
        f"({'under' if rss < 2048 else 'OVER'} 2 GiB for the pipeline process)"
    )
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
