"""Compile with reference videos against re-encoding: wall time, video bytes and frame fidelity.

    .venv/bin/python benchmarks/compile_video.py [--episodes 2] [--g1 ../shared/datasets/g1_pick_bottle]

Datasets: a rendered simulated sample of each task (``--render top``, 480x640, 50 fps, v3.0: many
episodes per MP4) with its ground-truth phases as labels, and the real G1 episodes that have video
(v2.1, one AV1 MP4 per episode) with the hand labels. For each, the compile stage runs twice on the same
labels, ``compile.video: reference`` and ``reencode`` (libsvtav1), in this process, and reports:

* wall and CPU seconds of each (reference: the median of ``--repeat`` runs, each listed, as a
  0.1 s timing on a shared machine is noisy; reencode: one run of tens of seconds), and their ratio
  (target: reference at least 100x faster), both timed
  in a warm process: before them one untimed reference compile of the same dataset (into a scratch
  folder) pays what the first compile of a process pays once, whatever its mode: importing the
  compile modules and hashing the stage's code for its fingerprint (``tasks.code``: parsing the
  import closure, ~0.25 s). That first call's time is reported beside them (``first_call_wall_s``);
* video bytes of the compiled dataset over the source's (target: at most 1.01x for reference, links);
* frames: every frame stock ``LeRobotDataset`` (pyav backend) returns for the compiled dataset against
  the source frame (v3.0: stock ``LeRobotDataset`` on the source; v2.1, which lerobot 0.4.4 does not load:
  PyAV on the source file): the count of exact matches, and re-encoding's mean absolute error (0-255).

Results are printed and written to ``benchmarks/results/compile_video/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    c = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime + c.ru_utime + c.ru_stime


def video_bytes(root: Path) -> int:
    return (
        sum(f.stat().st_size for f in (root / "videos").rglob("*.mp4")) if (root / "videos").is_dir() else 0
    )


def compile_once(dataset: Path, labels: Path, out: Path, mode: str, episodes: list[int] | None) -> dict:
    from tasks.contract import run_stage
    from tasks.execution import execution
    from tasks.params import CompileParams, Params

    t0, c0 = time.perf_counter(), cpu_seconds()
    with execution(workers=2, progress=False), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        run_stage(
            "compile",
            {"dataset": dataset, "labels": labels},
            Params(compile=CompileParams(video=mode)),
            out,
            episodes,
        )
    return {"wall_s": time.perf_counter() - t0, "cpu_s": cpu_seconds() - c0, "video_bytes": video_bytes(out)}


def source_frames_v3(dataset: Path):  # type: ignore[no-untyped-def]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src = LeRobotDataset("bench/source", root=dataset, video_backend="pyav")
    starts = np.cumsum([0, *[src.meta.episodes[i]["length"] for i in range(src.meta.total_episodes)]])

    def frame(cam: str, ep: int, t: int) -> np.ndarray:
        return (src[int(starts[ep] + t)][cam].numpy() * 255).round().astype(np.uint8)

    return frame


def source_frames_v21(dataset: Path):  # type: ignore[no-untyped-def]
    from tasks.dataset.reader import DatasetReader
    from tasks.video import sample_frames

    reader = DatasetReader(dataset)
    cache: dict[tuple[str, int], dict[int, np.ndarray]] = {}

    def frame(cam: str, ep: int, t: int) -> np.ndarray:
        if (cam, ep) not in cache:
            n = reader.episode(ep).length
            cache[(cam, ep)] = sample_frames(reader.video(ep, cam), reader.info.fps, n, range(n))
        return cache[(cam, ep)][t].transpose(2, 0, 1)

    return frame


def compare(compiled: Path, frame_of, limit: int | None) -> dict:  # type: ignore[no-untyped-def]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasks.schemas import read_table

    ds = LeRobotDataset("bench/compiled", root=compiled, video_backend="pyav")
    rep = read_table(compiled / "replicas.parquet", "replicas").to_pandas()
    rows = (
        range(len(rep)) if limit is None else np.linspace(0, len(rep) - 1, min(limit, len(rep))).astype(int)
    )
    exact = total = 0
    err = []
    for i in rows:
        item = ds[int(i)]
        r = rep.iloc[int(i)]
        for cam in ds.meta.video_keys:
            got = (item[cam].numpy() * 255).round().astype(np.uint8)
            want = frame_of(cam, int(r.source_episode), int(r.source_frame))
            exact += int(np.array_equal(got, want))
            err.append(float(np.abs(got.astype(np.int16) - want.astype(np.int16)).mean()))
            total += 1
    return {"frames_checked": total, "exact": exact, "mae_255": float(np.mean(err)) if err else None}


def bench(
    name: str,
    dataset: Path,
    labels: Path,
    work: Path,
    episodes: list[int] | None,
    v21: bool,
    limit: int | None,
    repeat: int = 1,
) -> dict:
    print(f"\n== {name}: {dataset}", flush=True)
    res: dict = {"dataset": name, "source_video_bytes": None}
    from tasks.dataset.reader import DatasetReader

    reader = DatasetReader(dataset)
    eps = episodes or reader.episode_indices
    cams = reader.info.video_cameras
    res["source_video_bytes"] = (
        sum(reader.video(e, c).path.stat().st_size for e in eps for c in cams)
        if v21
        else video_bytes(dataset)
    )
    res["source_frames"] = sum(reader.episode(e).length for e in eps)
    frame_of = source_frames_v21(dataset) if v21 else source_frames_v3(dataset)
    warm = work / f"{name}_warmup"
    shutil.rmtree(warm, ignore_errors=True)
    res["first_call_wall_s"] = compile_once(dataset, labels, warm, "reference", episodes)["wall_s"]
    shutil.rmtree(warm, ignore_errors=True)
    print(f"  first call (untimed warm-up, reference) {res['first_call_wall_s']:.2f} s", flush=True)
    for mode in ("reference", "reencode"):
        out = work / f"{name}_{mode}"
        runs = []
        for _ in range(repeat if mode == "reference" else 1):
            shutil.rmtree(out, ignore_errors=True)
            runs.append(compile_once(dataset, labels, out, mode, episodes))
        timing = {
            "wall_s": float(np.median([r["wall_s"] for r in runs])),
            "cpu_s": float(np.median([r["cpu_s"] for r in runs])),
            "video_bytes": runs[-1]["video_bytes"],
            "runs": len(runs),
            "wall_s_runs": [round(r["wall_s"], 4) for r in runs],
        }
        check = compare(out, frame_of, limit)
        res[mode] = {
            **timing,
            **check,
            "video_bytes_ratio": timing["video_bytes"] / max(1, res["source_video_bytes"]),
        }
        print(
            f"  {mode:9s} wall {timing['wall_s']:8.2f} s  cpu {timing['cpu_s']:8.2f} s  video x{res[mode]['video_bytes_ratio']:.3f}"
            f"  frames exact {check['exact']}/{check['frames_checked']}  MAE {check['mae_255']:.3f}",
            flush=True,
        )
    res["speedup_wall"] = res["reencode"]["wall_s"] / res["reference"]["wall_s"]
    res["speedup_cpu"] = res["reencode"]["cpu_s"] / max(res["reference"]["cpu_s"], 1e-9)
    print(
        f"  reference is {res['speedup_wall']:.0f}x faster (wall), {res['speedup_cpu']:.0f}x less CPU",
        flush=True,
    )
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=2, help="rendered sample episodes per task")
    ap.add_argument("--g1", type=Path, default=ROOT.parent / "shared" / "datasets" / "g1_pick_bottle")
    ap.add_argument(
        "--limit", type=int, default=None, help="check at most this many frames per dataset (default all)"
    )
    ap.add_argument("--repeat", type=int, default=5, help="reference runs per dataset (median reported)")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument(
        "--out", type=Path, default=ROOT / "benchmarks" / "results" / "compile_video" / "results.json"
    )
    args = ap.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="espada-compile-video-"))
    from tasks.contract import run_stage
    from tasks.execution import execution
    from tasks.params import Params, SampleParams

    results = []
    for task in ("transfer_cube", "insertion"):
        sample = work / f"sample_{task}"
        sp = SampleParams(task=task, episodes=args.episodes, render="top")  # type: ignore[arg-type]
        print(f"rendering {args.episodes} {task} episodes (480x640) ...", flush=True)
        with execution(workers=2, progress=False):
            run_stage("sample", {}, Params(sample=sp), sample)
        results.append(
            bench(
                f"sim_{task}",
                sample,
                sample / "sim" / "phases.parquet",
                work,
                None,
                False,
                args.limit,
                args.repeat,
            )
        )
    if (args.g1 / "meta" / "info.json").is_file():
        from tasks.dataset.reader import DatasetReader

        with_video = [e for e, m in DatasetReader(args.g1).episodes.items() if not m.missing_videos]
        labels = ROOT / "benchmarks" / "data" / "g1_hand_labels.csv"
        results.append(bench("g1_real", args.g1, labels, work, with_video, True, args.limit, args.repeat))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"command": " ".join(sys.argv), "results": results}, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
