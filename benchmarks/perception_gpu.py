"""Perception on real video: Grounded-SAM2 tracking + Depth Anything V2 on the G1 episodes (1, 2, 4, 5), on a GPU.

    .venv/bin/python benchmarks/perception_gpu.py \\
        --grounding-dino /models/grounding-dino-base --sam2 /models/sam2.1-hiera-large \\
        --depth /models/Depth-Anything-V2-Small-hf [--vlm /models/InternVL3_5-8B-HF] [--out data/bench/perception]

(folders may also come from ESPADA_GROUNDING_DINO / ESPADA_SAM2 / ESPADA_DEPTH / ESPADA_VLM). Prints, per
episode and in total: frames, frames/s of the whole per-frame loop (detection, propagation of every
track, depth, RLE), peak GPU memory, and the fraction of rows tracked automatically (the paper reports
about 89%), keep-alive and lost fractions. Then back-projects the tracks (pinhole K from ``--fov``),
segments each episode with the ``rules`` backend and scores it against the hand labels
(benchmarks/data/g1_hand_labels.csv), and, with ``--vlm``, times one InternVL summary of episode 1.

Sized for < 5 minutes on one H100 (about 1,460 frames, three tracked entities): ``--budget-s`` (default
240) stops before an episode that would not finish in time; ``--max-frames`` caps every episode.
Without a GPU it refuses to run unless ``--allow-cpu`` (for a smoke test with tiny models).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

G1 = ROOT.parent / "shared" / "datasets" / "g1_pick_bottle"
CAMERA = "observation.images.cam_high"
ENTITIES = [
    {"name": "left_gripper", "prompt": "left robot hand", "role": "gripper"},
    {"name": "right_gripper", "prompt": "right robot hand", "role": "gripper"},
    {"name": "bottle", "prompt": "yellow bottle", "role": "object"},
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, default=G1)
    ap.add_argument("--grounding-dino", default=None)
    ap.add_argument("--sam2", default=None)
    ap.add_argument("--depth", default=None)
    ap.add_argument("--vlm", default=None, help="InternVL folder: also time one episode summary")
    ap.add_argument("--episodes", default="1,2,4,5")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--budget-s", type=float, default=240.0)
    ap.add_argument("--dtype", default="bfloat16", choices=["float32", "bfloat16", "float16"])
    ap.add_argument(
        "--fov", type=float, default=90.0, help="horizontal field of view of the head camera, degrees"
    )
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "bench" / "perception")
    ap.add_argument("--allow-cpu", action="store_true")
    args = ap.parse_args()

    import torch

    if not torch.cuda.is_available() and not args.allow_cpu:
        print(
            "no CUDA device: this benchmark is for a GPU (use --allow-cpu for a smoke test)", file=sys.stderr
        )
        return 2
    from tasks.contract import run_stage
    from tasks.dataset.reader import DatasetReader
    from tasks.params import Params, RelationsParams, SeedLabelsParams, TracksParams
    from tasks.schemas import TableWriter
    from tasks.tracks.grounded_sam2 import load_models, track_episode
    from tasks.tracks.keyframes import Keyframes

    params = TracksParams.model_validate(
        {
            "backend": "grounded_sam2",
            "entities": ENTITIES,
            "cameras": [CAMERA],
            "max_frames": args.max_frames,
            "grounded_sam2": {
                "detector": args.grounding_dino,
                "segmenter": args.sam2,
                "dtype": args.dtype,
                "device": "auto",
            },
            "depth": {"model": args.depth},
        }
    )
    episodes = [int(e) for e in args.episodes.split(",")]
    reader = DatasetReader(args.dataset)
    t0 = time.perf_counter()
    models = load_models(params)
    load_s = time.perf_counter() - t0
    device = models.device
    print(
        f"models loaded in {load_s:.1f} s on {device}"
        + (f" ({torch.cuda.get_device_name(0)})" if device.startswith("cuda") else "")
    )
    for k, v in models.identities.items():
        print(f"  {k}: {v['path']} {v.get('architectures')}")

    args.out.mkdir(parents=True, exist_ok=True)
    tracks_dir = args.out / "tracks"
    results: dict[str, dict] = {}
    started = time.perf_counter()
    per_frame_s = None
    with TableWriter(tracks_dir / "tracks.parquet", "tracks") as w:
        for ep in episodes:
            length = reader.episode(ep).length
            n = min(length, args.max_frames or length)
            spent = time.perf_counter() - started
            if per_frame_s is not None and spent + per_frame_s * n > args.budget_s:
                print(f"episode {ep}: skipped, {n} frames would exceed the {args.budget_s:.0f} s budget")
                continue
            if device.startswith("cuda"):
                torch.cuda.reset_peak_memory_stats()
            t = time.perf_counter()
            table, stats = track_episode(reader, ep, CAMERA, models, params, Keyframes([]))
            wall = time.perf_counter() - t
            w.write(table)
            per_frame_s = wall / max(stats["frames"], 1)
            stats["wall_s"] = wall
            stats["gpu_peak_gib"] = (
                torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None
            )
            results[str(ep)] = stats
            gpu = f"{stats['gpu_peak_gib']:.1f} GiB" if stats["gpu_peak_gib"] is not None else "-"
            print(
                f"episode {ep}: {stats['frames']} frames in {wall:.1f} s = {stats['frames'] / wall:.1f} frames/s, "
                f"GPU peak {gpu}; tracked {stats['tracked_fraction']:.1%}, keep-alive "
                f"{stats['keep_alive_fraction']:.1%}, lost {stats['lost_fraction']:.1%}; "
                f"never found: {stats['never_found'] or 'none'}"
            )
    if not results:
        print("no episode tracked", file=sys.stderr)
        return 1
    frames = sum(r["frames"] for r in results.values())
    rows = sum(r["rows"] for r in results.values())
    wall = sum(r["wall_s"] for r in results.values())
    total = {
        "frames": frames,
        "frames_per_second": frames / wall,
        "tracked_fraction": sum(r["tracked_fraction"] * r["rows"] for r in results.values()) / rows,
        "keep_alive_fraction": sum(r["keep_alive_fraction"] * r["rows"] for r in results.values()) / rows,
        "lost_fraction": sum(r["lost_fraction"] * r["rows"] for r in results.values()) / rows,
        "gpu_peak_gib": max((r["gpu_peak_gib"] or 0) for r in results.values())
        if device.startswith("cuda")
        else None,
        "model_load_s": load_s,
    }
    print(
        f"total: {frames} frames, {total['frames_per_second']:.1f} frames/s, tracked {total['tracked_fraction']:.1%} "
        f"(paper: ~89%), keep-alive {total['keep_alive_fraction']:.1%}, lost {total['lost_fraction']:.1%}"
    )

    # r_t from the tracks, rules seed labels, against the hand labels
    quality: dict[str, dict] = {}
    try:
        run_stage(
            "relations",
            {"dataset": args.dataset, "tracks": tracks_dir},
            Params(relations=RelationsParams(source="camera", fov_deg=args.fov)),
            args.out / "relations",
            force=True,
        )
        from benchmarks.g1_propagation import hand_labels
        from tasks.evaluate.segments import episode_metrics
        from tasks.params import GripperParams
        from tasks.seed_labels.stage import RelationsTables, label_episode, load_evidence

        truth = hand_labels()
        tables = RelationsTables(args.out / "relations")
        for ep in results:
            e = int(ep)
            ev = load_evidence(args.dataset, tables, e, GripperParams(), reader)
            seg, _ = label_episode(ev, SeedLabelsParams(), GripperParams(), e)
            if e in truth and args.max_frames is None:
                quality[ep] = episode_metrics(seg.segments, truth[e], ev.length)
                print(
                    f"episode {ep}: rules on tracked r_t vs hand labels: frame accuracy "
                    f"{quality[ep]['frame_accuracy']:.3f}, segments {len(seg.segments)}"
                )
    except (ValueError, FileNotFoundError) as exc:
        print(f"relations / seed labels from the tracks: {exc}")

    vlm: dict | None = None
    if args.vlm:
        from tasks.params import GripperParams
        from tasks.seed_labels.chat import ExchangeLog
        from tasks.seed_labels.stage import RelationsTables, load_evidence
        from tasks.seed_labels.vlm import summarise_episode

        sp = SeedLabelsParams.model_validate(
            {"backend": "llm", "vlm": {"backend": "internvl", "model": args.vlm, "max_attempts": 1}}
        )
        ep = int(next(iter(results)))
        ev = load_evidence(args.dataset, RelationsTables(args.out / "relations"), ep, GripperParams(), reader)
        if device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        t = time.perf_counter()
        try:
            summary, info = summarise_episode(
                reader, ep, ev, CAMERA, reader.episode(ep).tasks[0], sp, ExchangeLog()
            )
            vlm = {"valid": True, "summary": summary.model_dump(), "frames": info["frames"]}
        except RuntimeError as exc:
            vlm = {"valid": False, "error": str(exc)}
        vlm["wall_s"] = time.perf_counter() - t
        vlm["gpu_peak_gib"] = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else None
        print(f"VLM summary of episode {ep}: {vlm['wall_s']:.1f} s, valid {vlm['valid']}")

    out = {
        "device": device,
        "dtype": args.dtype,
        "episodes": results,
        "total": total,
        "rules_vs_hand_labels": quality,
        "vlm": vlm,
        "models": models.identities,
    }
    for r in out["episodes"].values():
        r.pop("label_map", None)
    (args.out / "perception_gpu.json").write_text(json.dumps(out, indent=2, default=str))
    print(f"-> {args.out / 'perception_gpu.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
