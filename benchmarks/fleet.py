"""Fleet benchmark: N episodes x T frames with 4 cameras, propagated and compiled by reference.

    .venv/bin/python benchmarks/fleet.py --episodes 100 1000 --frames 1000      # the curve
    .venv/bin/python benchmarks/fleet.py --episodes 20 --frames 200 --out /tmp/f  # a quick look
    .venv/bin/python benchmarks/fleet.py --episodes 1000 --runner dask --dask-address tcp://127.0.0.1:8786

The synthetic LeRobot v3.0 dataset is :func:`benchmarks.scale.write_dataset`'s (time-warped copies of
one bimanual trajectory, episode 0's phase boundaries as the seed labels) plus four camera features.
Each camera has one small real MP4 of T frames (``videos/<cam>/chunk-000/file-000.mp4``) that every
episode points at (``from_timestamp`` 0), so the videos are shared by reference and the disk stays
small however large N is. Then, the way a user runs it, each stage is its own ``espada stage``
process: ``propagate`` (from the seed labels file) and ``compile`` with ``compile.video: reference``
writing the whole LeRobot dataset. Wall time, CPU time (user + system) and peak RSS of each stage
process come from ``wait4``. The output is loaded in stock ``LeRobotDataset`` and 100 random frames of
each camera are compared with their source frames (through ``replicas.parquet``).

With ``--runner threads|dask`` the stages run instead as one ``espada run`` (seed labels, propagate and
compile in one Prefect flow, propagate and compile in ``--shards`` shards on that task runner; with
``dask``, on the cluster at ``--dask-address``, whose workers need the data on a shared file system
and the Prefect server the run reports to, ``PREFECT_API_URL``). Its wall time is the ``espada run``
process's and each stage's comes from the run record; the result is ``nN_tT_RUNNER.json``.

Results (one JSON per N, and ``fleet.png`` plotting time and memory against N) go to ``--results``
(default ``benchmarks/results/fleet/``), with the machine's load average beside every figure.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.scale import FPS, write_dataset, write_seed_labels  # noqa: E402

CAMERAS = tuple(
    f"observation.images.{c}" for c in ("cam_high", "cam_low", "cam_left_wrist", "cam_right_wrist")
)
HEIGHT, WIDTH = 48, 64
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STAT_KEYS = ("min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99")
RESULTS = ROOT / "benchmarks" / "results" / "fleet"


def write_camera_video(path: Path, frames: int, camera: int) -> dict[str, Any]:
    """An H.264 MP4 of ``frames`` distinct small frames; returns lerobot's ``info`` of the feature."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(camera)
    base = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=FPS)
        stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
        stream.options = {"g": "2", "crf": "30"}  # a short GOP: random access stays cheap
        for t in range(frames):
            img = np.roll(base, t, axis=1)  # every frame differs from its neighbours
            img[:4, : (t % WIDTH) + 1] = 255
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return {
        "video.height": HEIGHT,
        "video.width": WIDTH,
        "video.codec": "h264",
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": FPS,
        "video.channels": 3,
        "has_audio": False,
    }


def camera_stats(camera: int) -> dict[str, list[Any]]:
    """Per-channel statistics of a camera's frames in lerobot's layout ((3, 1, 1), values in [0, 1])."""
    rng = np.random.default_rng(camera)
    x = rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8).reshape(-1, 3) / 255.0
    stats = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
    stats |= {f"q{int(q * 100):02d}": np.quantile(x, q, axis=0) for q in (0.01, 0.10, 0.50, 0.90, 0.99)}
    return {k: v.reshape(3, 1, 1).tolist() for k, v in stats.items()}


def write_fleet_dataset(root: Path, episodes: int, frames: int) -> list[list[int]]:
    """:func:`benchmarks.scale.write_dataset` plus four cameras whose one MP4 each all episodes share."""
    bounds = write_dataset(root, episodes, frames)
    info = json.loads((root / "meta" / "info.json").read_text())
    stats = json.loads((root / "meta" / "stats.json").read_text())
    meta = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(meta)
    for c, cam in enumerate(CAMERAS):
        video_info = write_camera_video(
            root / VIDEO_PATH.format(video_key=cam, chunk_index=0, file_index=0), frames, c
        )
        info["features"][cam] = {
            "dtype": "video",
            "shape": [HEIGHT, WIDTH, 3],
            "names": ["height", "width", "channels"],
            "info": video_info,
        }
        for key, value in (("chunk_index", 0), ("file_index", 0)):
            table = table.append_column(f"videos/{cam}/{key}", pa.array([value] * episodes, pa.int64()))
        for key, seconds in (("from_timestamp", 0.0), ("to_timestamp", frames / FPS)):
            table = table.append_column(f"videos/{cam}/{key}", pa.array([seconds] * episodes, pa.float64()))
        cs = camera_stats(c)
        for key in STAT_KEYS:
            table = table.append_column(f"stats/{cam}/{key}", pa.array([cs[key]] * episodes))
        table = table.append_column(
            f"stats/{cam}/count", pa.array([[HEIGHT * WIDTH]] * episodes, pa.list_(pa.int64()))
        )
        stats[cam] = cs | {"count": [HEIGHT * WIDTH * episodes]}
    pq.write_table(table, meta)
    info["video_path"] = VIDEO_PATH
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
    return bounds


def load_average() -> float:
    return round(os.getloadavg()[0], 1)


def run_stage_process(args: list[str], cwd: Path) -> dict[str, Any]:
    """``espada stage ...`` as its own process: wall s, CPU s (user + system) and peak RSS (MiB)."""
    espada = Path(sys.executable).with_name("espada")
    t = time.perf_counter()
    proc = subprocess.Popen([str(espada), "stage", *args], cwd=cwd)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"espada stage {' '.join(args)} exited {proc.returncode}")
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
        "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
        "parent_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_average_1m": load_average(),
    }


def check_frames(source: Path, compiled: Path, samples: int = 100, seed: int = 0) -> dict[str, Any]:
    """Load the output in stock ``LeRobotDataset``; ``samples`` random rows' frames (every camera) must
    equal their source frames. Returns the number of frames compared."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasks.compile.stage import REPLICAS_FILE
    from tasks.schemas import read_table

    src = LeRobotDataset("fleet/source", root=source, video_backend="pyav")
    out = LeRobotDataset("fleet/compiled", root=compiled, video_backend="pyav")
    rep = read_table(compiled / REPLICAS_FILE, "replicas").to_pandas()
    if out.num_frames != len(rep) or sorted(out.meta.video_keys) != sorted(CAMERAS):
        raise SystemExit(
            f"{compiled}: {out.num_frames} rows and cameras {out.meta.video_keys}; expected "
            f"{len(rep)} rows and {sorted(CAMERAS)}"
        )
    starts = np.asarray(src.meta.episodes["dataset_from_index"])
    rows = np.random.default_rng(seed).choice(len(rep), size=min(samples, len(rep)), replace=False)
    for i in rows:
        r = rep.iloc[int(i)]
        got, want = out[int(i)], src[int(starts[r.source_episode] + r.source_frame)]
        for cam in CAMERAS:
            if not np.array_equal(got[cam].numpy(), want[cam].numpy()):
                raise SystemExit(
                    f"{compiled}: row {i} camera {cam} is not source episode "
                    f"{r.source_episode} frame {r.source_frame}"
                )
    return {"rows_checked": len(rows), "frames_checked": len(rows) * len(CAMERAS)}


def run_pipeline(
    dataset: Path, seed: Path, params: Path, data: Path, runner: str, shards: int, address: str | None
) -> dict[str, Any]:
    """``espada run`` on the fleet set with ``runner`` (the seed as a person's seed labels): wall time of
    the process and, from its run record, each stage's seconds and output hash."""
    target = data / "labels" / "seed" / "segments.parquet"
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(seed, target)
    args = ["run", "--dataset", str(dataset), "--data", str(data), "--params", str(params), "--no-dvc"]
    args += ["--json", "--runner", runner, "--shards", str(shards)]
    args += ["--dask-address", address] if address else []
    espada = Path(sys.executable).with_name("espada")
    t = time.perf_counter()
    proc = subprocess.run([str(espada), *args], cwd=data.parent, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"espada {' '.join(args)} exited {proc.returncode}\n{proc.stderr[-4000:]}")
    record = json.loads(proc.stdout)
    stages = {
        s["stage"]: {
            "state": s["state"],
            "seconds": round(s["seconds"], 2),
            "stage_seconds": s["stage_seconds"],
            "sha256": s["sha256"],
            "tasks": [t["name"] for t in s["tasks"]],
        }
        for s in record["stages"]
        if s["state"] != "Skipped"
    }
    return {
        "runner": runner,
        "shards": shards,
        "dask_address": address,
        "wall_s": round(wall, 2),
        "timing": record["timing"],
        "stages": stages,
        "load_average_1m": load_average(),
    }


def run_fleet(
    episodes: int,
    frames: int,
    work: Path,
    check: bool = True,
    runner: str = "stages",
    shards: int = 2,
    address: str | None = None,
) -> dict[str, Any]:
    """Write the fleet dataset in ``work`` and run propagate and compile on it; the figures of one N
    (``runner``: ``stages``, each stage its own ``espada stage`` process, or an ``espada run`` runner)."""
    import yaml

    work.mkdir(parents=True, exist_ok=True)
    dataset = work / "dataset"
    shutil.rmtree(dataset, ignore_errors=True)
    t = time.perf_counter()
    # written in a child process: a stage process forked from a parent that held the dataset's arrays
    # would report that parent's RSS as its own peak (ru_maxrss counts the pages it had at fork)
    spawn = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=spawn) as pool:
        bounds = pool.submit(write_fleet_dataset, dataset, episodes, frames).result()
    seed = work / "seed" / "segments.parquet"
    write_seed_labels(seed, bounds[0])
    write_s = time.perf_counter() - t
    doc = yaml.safe_load((ROOT / "params.yaml").read_text())
    doc["compile"]["video"] = "reference"
    params = work / "params.yaml"
    params.write_text(yaml.safe_dump(doc))
    data = work / "data"
    for d in ("05_propagate", "06_compile"):
        shutil.rmtree(data / d, ignore_errors=True)
    if runner != "stages":
        shutil.rmtree(data, ignore_errors=True)
        run = run_pipeline(dataset, seed, params, data, runner, shards, address)
        ran: dict[str, Any] = {"episodes": episodes, "frames": frames, "cameras": len(CAMERAS), **run}
        ran["cpu_count"] = os.cpu_count()
        if check:
            spawn_check = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(1, mp_context=spawn_check) as pool:
                ran["frames_equal_source"] = pool.submit(check_frames, dataset, data / "06_compile").result()
        return ran
    common = ["--params", str(params), "--force"]
    stages = {
        "propagate": run_stage_process(
            ["propagate", "--dataset", str(dataset), "--seed-labels", str(seed), "--out",
             str(data / "05_propagate"), *common],
            work,
        ),
        "compile": run_stage_process(
            ["compile", "--dataset", str(dataset), "--labels", str(data / "05_propagate"), "--out",
             str(data / "06_compile"), *common],
            work,
        ),
    }  # fmt: skip
    summary = json.loads((data / "06_compile" / "compile.json").read_text())
    # compile's own breakdown (its run record): wall seconds by step, the direct writer's CPU seconds
    records = sorted((data / ".runs" / "06_compile").glob("*.json"), key=lambda p: p.stat().st_mtime)
    timings = json.loads(records[-1].read_text())["timings"] if records else {}
    size = sum(f.stat().st_size for f in dataset.rglob("*") if f.is_file())
    result: dict[str, Any] = {
        "episodes": episodes,
        "frames": frames,
        "cameras": len(CAMERAS),
        "source_frames": episodes * frames,
        "dataset_mib": round(size / 2**20, 1),
        "dataset_write_s": round(write_s, 2),
        "stages": stages,
        "propagate_plus_compile_wall_s": round(sum(s["wall_s"] for s in stages.values()), 2),
        "compiled": {k: summary[k] for k in ("frames_out", "replicas", "mean_speedup")},
        "compile_steps_wall_s": timings.get("seconds"),
        "compile_writer_cpu_s": timings.get("dataset_writer_cpu_s"),
        "cpu_count": os.cpu_count(),
    }
    if check:  # in a child as well: this process stays small for the next N's stage processes
        with concurrent.futures.ProcessPoolExecutor(1, mp_context=spawn) as pool:
            result["frames_equal_source"] = pool.submit(check_frames, dataset, data / "06_compile").result()
    return result


def plot(results: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = sorted(results, key=lambda r: r["episodes"])
    n = [r["episodes"] for r in results]
    fig, (ax_t, ax_m) = plt.subplots(1, 2, figsize=(10, 4))
    for stage in ("propagate", "compile"):
        ax_t.plot(n, [r["stages"][stage]["wall_s"] for r in results], "o-", label=f"{stage} wall")
        ax_t.plot(n, [r["stages"][stage]["cpu_s"] for r in results], "x--", label=f"{stage} CPU")
        ax_m.plot(n, [r["stages"][stage]["peak_rss_mib"] for r in results], "o-", label=stage)
    for ax, label in ((ax_t, "seconds"), (ax_m, "peak RSS, MiB")):
        ax.set_xscale("log")
        ax.set_xlabel(f"episodes N (T = {results[0]['frames']} frames, 4 cameras)")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend()
    loads = ", ".join(f"N={r['episodes']}: {r['stages']['propagate']['load_average_1m']}" for r in results)
    fig.suptitle(
        f"espada stage propagate / compile (video: reference); 1-min load average {loads}", fontsize=9
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--out", type=Path, default=None, help="work here and keep it (default: a temp folder)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    ap.add_argument("--no-check", action="store_true", help="skip the LeRobotDataset frame check")
    ap.add_argument(
        "--runner",
        default="stages",
        choices=["stages", "threads", "processes", "dask"],
        help="stages: one espada stage process per stage (default); else one espada run on that task runner",
    )
    ap.add_argument("--shards", type=int, default=2, help="espada run --shards (with --runner)")
    ap.add_argument("--dask-address", default=None, help="the Dask scheduler (with --runner dask)")
    args = ap.parse_args()
    if args.runner == "dask" and not args.dask_address:
        ap.error("--runner dask needs --dask-address tcp://HOST:PORT (a running scheduler and workers)")
    args.results.mkdir(parents=True, exist_ok=True)
    for n in args.episodes:
        work = (args.out or Path(tempfile.mkdtemp(prefix="espada-fleet-"))) / f"n{n}"
        print(f"fleet: N={n} x T={args.frames}, 4 cameras, load {load_average()} -> {work}", flush=True)
        result = run_fleet(
            n, args.frames, work, not args.no_check, args.runner, args.shards, args.dask_address
        )
        print(json.dumps(result, indent=2), flush=True)
        suffix = "" if args.runner == "stages" else f"_{args.runner}"
        (args.results / f"n{n}_t{args.frames}{suffix}.json").write_text(json.dumps(result, indent=2) + "\n")
        if args.out is None:
            shutil.rmtree(work.parent, ignore_errors=True)
    if args.runner != "stages":
        return
    done = [json.loads(p.read_text()) for p in sorted(args.results.glob(f"n*_t{args.frames}.json"))]
    plot(done, args.results / "fleet.png")
    print(f"plot -> {args.results / 'fleet.png'}")


if __name__ == "__main__":
    main()
