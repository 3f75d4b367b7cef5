"""Label propagation on real teleoperation: the G1 dataset against hand labels.

    .venv/bin/python benchmarks/g1_propagation.py [--dataset ../shared/datasets/g1_pick_bottle] [--out data/bench/g1]

Ground truth: benchmarks/data/g1_hand_labels.csv (episodes 1, 2, 4, 5; see benchmarks/data/README.md).
For every way of choosing seeds among the labelled episodes it propagates from the seeds to the other
labelled episodes and scores the result with the segmentation metrics:

- one seed, fixed band (rho = 0.08, the paper's default) vs ``rho: auto``;
- two seeds (each target takes the labels of the seed it aligns with best) vs one seed, on the same
  targets;

then propagates one seed to all 100 episodes end to end (timed) and writes the timelines PNG.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np
import polars as pl

from tasks.contract import run_stage
from tasks.dataset.reader import DatasetReader
from tasks.evaluate.segments import episode_metrics
from tasks.params import Params, PropagateParams
from tasks.schemas import read_table
from tasks.segments import Segment, table_segments

ROOT = Path(__file__).resolve().parents[1]
LABELS = ROOT / "benchmarks" / "data" / "g1_hand_labels.csv"


def hand_labels() -> dict[int, list[Segment]]:
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in pl.read_csv(LABELS).iter_rows():
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    return out


def run(
    dataset: Path, work: Path, seeds: tuple[int, ...], targets: list[int], params: PropagateParams
) -> dict[int, dict]:
    truth = hand_labels()
    work.mkdir(parents=True, exist_ok=True)
    seed_file = work / f"seed_{'_'.join(map(str, seeds))}.csv"
    pl.read_csv(LABELS).filter(pl.col("episode_index").is_in(list(seeds))).write_csv(seed_file)
    out = work / f"out_{'_'.join(map(str, seeds))}_{params.rho}"
    run_stage(
        "propagate", {"dataset": dataset, "seed_labels": seed_file}, Params(propagate=params), out, targets
    )
    pred = table_segments(read_table(out / "segments.parquet", "segments"))
    return {ep: episode_metrics(pred[ep], truth[ep], max(s.end for s in truth[ep])) for ep in targets}


def summarise(results: list[dict[int, dict]]) -> dict[str, float]:
    rows = [m for r in results for m in r.values()]
    return {
        "frame_accuracy": float(np.mean([m["frame_accuracy"] for m in rows])),
        "segment_iou": float(np.mean([m["segment_iou"] for m in rows])),
        "boundary_mae": float(np.mean([m["boundary_mae"] for m in rows])),
        "pairs": len(rows),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=ROOT.parent / "shared/datasets/g1_pick_bottle")
    ap.add_argument("--out", type=Path, default=ROOT / "data/bench/g1")
    args = ap.parse_args()
    labelled = sorted(hand_labels())
    table: dict[str, dict[str, float]] = {}

    for name, params in (
        ("one seed, rho=0.08", PropagateParams(rho=0.08)),
        ("one seed, rho=auto", PropagateParams(rho="auto")),
    ):
        res = [run(args.dataset, args.out, (s,), [t for t in labelled if t != s], params) for s in labelled]
        table[name] = summarise(res)

    # Same targets for one and two seeds: for each pair of seeds, the other two episodes.
    for rho in (0.08, "auto"):
        params = PropagateParams(rho=rho)
        single, double = [], []
        for pair in itertools.combinations(labelled, 2):
            targets = [t for t in labelled if t not in pair]
            double.append(run(args.dataset, args.out, pair, targets, params))
            single.extend(run(args.dataset, args.out, (s,), targets, params) for s in pair)
        table[f"two seeds, rho={rho}"] = summarise(double)
        table[f"one seed (same targets), rho={rho}"] = summarise(single)

    print(
        f"\nG1 propagation against hand labels ({LABELS.name}); targets are labelled episodes other than the seeds"
    )
    print(f"{'setting':<36} {'frame acc':>9} {'seg IoU':>8} {'bnd MAE':>8} {'pairs':>6}")
    for name, s in table.items():
        print(
            f"{name:<36} {s['frame_accuracy']:9.3f} {s['segment_iou']:8.3f} {s['boundary_mae']:8.1f} {s['pairs']:6d}"
        )

    # End to end: one hand-labelled seed to all 100 episodes.
    seed_file = args.out / "seed_1.csv"
    t = time.perf_counter()
    man = run_stage(
        "propagate",
        {"dataset": args.dataset, "seed_labels": seed_file},
        Params(propagate=PropagateParams(rho="auto")),
        args.out / "all_from_1",
        force=True,
    ).manifest
    dt = time.perf_counter() - t
    n = DatasetReader(args.dataset).summary()["episodes"]
    print(
        f"\nseed episode 1 -> all {n} episodes (rho=auto): {dt:.2f} s, precision fraction "
        f"{man.metrics['precision_fraction']:.3f}, mean normalised DTW cost {man.metrics['dtw_cost_mean']:.4f}"
    )
    if True:
        from tasks.evaluate.segments_plot import plot_segments
        from tasks.schemas import write_table
        from tasks.segments import segments_table

        truth_pq = args.out / "g1_hand_labels.parquet"
        import pyarrow as pa

        write_table(
            pa.concat_tables([segments_table(ep, segs, "manual") for ep, segs in hand_labels().items()]),
            truth_pq,
            "segments",
        )
        png = args.out / "g1_timelines.png"
        plot_segments(
            args.out / "all_from_1" / "segments.parquet", png, truth=truth_pq, episodes=[1, 2, 4, 5]
        )
        print(f"timelines: {png}")
    (args.out / "g1_propagation.json").write_text(json.dumps(table, indent=2))


if __name__ == "__main__":
    main()
