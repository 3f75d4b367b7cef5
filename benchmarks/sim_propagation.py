"""Propagation accuracy on the simulated sample, against the simulator's ground truth.

    .venv/bin/python benchmarks/sim_propagation.py [--episodes 50] [--tasks transfer_cube,insertion]

For each task it generates (or reuses) `espada sample aloha --episodes N --seed 0 --jitter 0.3` under
data/bench/sim_<task>, then propagates from episode 0 to the other N-1 episodes, seeding episode 0
(a) with its ground truth (sim/phases.parquet) and (b) with the `rules` segmenter on world-frame
oracle relations, for the paper's fixed band (rho = 0.08) and for `rho: auto`, and reports the mean
frame accuracy and boundary MAE over the N-1 targets. Gripper-event forcing is on, as in the stage.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pyarrow.compute as pc

from tasks.contract import run_stage
from tasks.evaluate.segments import episode_metrics
from tasks.params import Params, PropagateParams, SampleParams
from tasks.schemas import read_table, write_table
from tasks.segments import table_segments

ROOT = Path(__file__).resolve().parents[1]


def sample(task: str, episodes: int) -> Path:
    out = ROOT / "data" / "bench" / f"sim_{task}_{episodes}"
    if not (out / "sim" / "phases.parquet").is_file():
        sp = SampleParams(task=task, episodes=episodes, seed=0, jitter=0.3)  # type: ignore[arg-type]
        run_stage("sample", {}, Params(sample=sp), out)
    return out


def rules_seed(dataset: Path, work: Path) -> Path:
    run_stage("relations", {"dataset": dataset}, Params(), work / "relations")
    run_stage(
        "seed_labels", {"dataset": dataset, "relations": work / "relations"}, Params(), work / "seed_labels"
    )
    return work / "seed_labels" / "segments.parquet"


def score(pred: Path, truth: Path, skip: int) -> tuple[float, float]:
    p = table_segments(read_table(pred, "segments"))
    t = table_segments(read_table(truth, "segments"))
    ms = [episode_metrics(p[e], t[e], max(s.end for s in t[e])) for e in sorted(p) if e != skip]
    return float(np.mean([m["frame_accuracy"] for m in ms])), float(np.mean([m["boundary_mae"] for m in ms]))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--tasks", default="transfer_cube,insertion")
    args = ap.parse_args()
    rows = []
    for task in args.tasks.split(","):
        ds = sample(task, args.episodes)
        work = ROOT / "data" / "bench" / f"prop_{task}_{args.episodes}"
        truth = ds / "sim" / "phases.parquet"
        gt_seed = work / "gt_seed.parquet"
        phases = read_table(truth, "segments")
        write_table(phases.filter(pc.equal(phases["episode_index"], 0)), gt_seed, "segments")
        seeds = {"ground truth": gt_seed, "rules": rules_seed(ds, work)}
        for seed_name, seed in seeds.items():
            acc0, _ = score(seed, truth, skip=-1)
            for rho in (0.08, "auto"):
                out = work / f"{seed_name.replace(' ', '_')}_{rho}"
                t = time.perf_counter()
                run_stage(
                    "propagate",
                    {"dataset": ds, "seed_labels": seed},
                    Params(propagate=PropagateParams(rho=rho)),
                    out,
                    force=True,
                )
                dt = time.perf_counter() - t
                acc, mae = score(out / "segments.parquet", truth, skip=0)
                rows.append((task, seed_name, acc0, rho, acc, mae, dt))
    print(
        f"\npropagation from episode 0 to the other {args.episodes - 1} (jitter 0.3), against sim/phases.parquet"
    )
    print(
        f"{'task':<14} {'seed':<13} {'seed acc':>8} {'rho':>5} {'frame acc':>9} {'bnd MAE':>8} {'seconds':>8}"
    )
    for task, seed_name, acc0, rho, acc, mae, dt in rows:
        print(f"{task:<14} {seed_name:<13} {acc0:8.3f} {rho!s:>5} {acc:9.3f} {mae:8.2f} {dt:8.2f}")


if __name__ == "__main__":
    main()
