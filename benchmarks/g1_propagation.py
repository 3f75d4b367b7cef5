"""Label propagation on real teleoperation: the G1 dataset against hand labels (issue 30's protocol).

    nice -n 10 .venv/bin/python benchmarks/g1_propagation.py [--dataset ../shared/datasets/g1_pick_bottle]
        [--out data/bench/g1] [--results benchmarks/results/labels] [--settings NAME,NAME]

Ground truth: benchmarks/data/g1_hand_labels.csv (episodes 1, 2, 4, 5; see benchmarks/data/README.md).
Every setting (today's default, each option of items 1-4 alone, the new default) is run through the
propagate stage's own code (:class:`tasks.propagate.stage.Propagator`) under one protocol:

- ``one seed``: each labelled episode seeds the other three (12 seed/target pairs);
- ``two seeds``: each pair of labelled episodes seeds the other two (12 pairs);
- ``three seeds``: each three labelled episodes seed the fourth (4 pairs): with two seeds a vote
  takes the locally cheaper seed's label whatever the weighting, so ``vote_temperature`` acts here;
- ``one + suggested``: each seed plus the second seed the studio suggests from the one-seed run (the
  other labelled episode with the lowest mean confidence, the studio's own rule
  :func:`flows.studio.coverage.suggest_by_confidence`), scored on the remaining two (8 pairs);
  ``one + lowest q10`` the same by the lowest 10th-percentile confidence; ``one + costliest`` the same
  with the studio's fallback (the highest alignment cost).

Reported per protocol: frame accuracy, macro segment IoU, boundary MAE (frames), slivers (predicted
segments shorter than 0.2 s) and the shortest predicted segment. Then the new default propagates
seed episode 1 to all 100 episodes through the stage itself (timed), checks that the seed's labels come
back byte for byte and that no target segment is shorter than ``min_segment_s``, and draws the
timelines.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from flows.studio.coverage import mean_confidence, suggest_by_confidence
from tasks.contract import run_stage
from tasks.dataset.reader import DatasetReader
from tasks.evaluate.propagation import (
    NEW_DEFAULT,
    SETTINGS,
    RunCache,
    RunLog,
    params_of,
    propagate_targets,
    score_targets,
    summarise,
    write_results,
)
from tasks.params import Params, PropagateParams
from tasks.propagate.stage import fit_stats
from tasks.schemas import read_table
from tasks.segments import Segment, merge_adjacent, table_segments

ROOT = Path(__file__).resolve().parents[1]
LABELS = ROOT / "benchmarks" / "data" / "g1_hand_labels.csv"


def hand_labels() -> dict[int, list[Segment]]:
    out: dict[int, list[Segment]] = {}
    for ep, a, b, lab in pl.read_csv(LABELS).iter_rows():
        out.setdefault(int(ep), []).append(Segment(int(a), int(b), str(lab)))
    return out


def evaluate(
    reader: DatasetReader,
    stats: Any,
    truth: dict[int, list[Segment]],
    params: Params,
    cache: RunCache | None = None,
) -> dict:
    labelled = sorted(truth)
    fps = float(reader.info.fps)
    one, by_conf, by_q10, by_cost = [], {}, {}, {}
    for s in labelled:
        others = [t for t in labelled if t != s]
        labels = propagate_targets(reader, {s: truth[s]}, params, others, stats, cache=cache)
        one += score_targets(labels, truth, fps)
        conf = {
            t: np.ones(labels[t].length) if labels[t].confidence is None else labels[t].confidence
            for t in others
        }
        pick = suggest_by_confidence({t: mean_confidence(c) for t, c in conf.items()}, [s])
        assert pick is not None
        by_conf[s] = pick[0]
        by_q10[s] = min(others, key=lambda t: (float(np.quantile(conf[t], 0.1)), t))
        by_cost[s] = max(others, key=lambda t: (labels[t].cost, -t))
    two = []
    for pair in itertools.combinations(labelled, 2):
        targets = [t for t in labelled if t not in pair]
        labels = propagate_targets(reader, {p: truth[p] for p in pair}, params, targets, stats, cache=cache)
        two += score_targets(labels, truth, fps)
    three = []  # with three seeds the vote's weighting matters (with two, the locally cheaper seed wins)
    for triple in itertools.combinations(labelled, 3):
        targets = [t for t in labelled if t not in triple]
        labels = propagate_targets(reader, {p: truth[p] for p in triple}, params, targets, stats, cache=cache)
        three += score_targets(labels, truth, fps)
    suggested: dict[str, list] = {"one + suggested": [], "one + lowest q10": [], "one + costliest": []}
    for name, pick in (
        ("one + suggested", by_conf),
        ("one + lowest q10", by_q10),
        ("one + costliest", by_cost),
    ):
        for s in labelled:
            pair = (s, pick[s])
            targets = [t for t in labelled if t not in pair]
            labels = propagate_targets(
                reader, {p: truth[p] for p in pair}, params, targets, stats, cache=cache
            )
            suggested[name] += score_targets(labels, truth, fps)
    return {
        "one seed": summarise(one),
        "two seeds": summarise(two),
        "three seeds": summarise(three),
        **{k: summarise(v) for k, v in suggested.items()},
        "suggestions": {"confidence": by_conf, "q10": by_q10, "cost": by_cost},
    }


PROTOCOLS = ("one seed", "two seeds", "one + suggested", "one + lowest q10", "one + costliest", "three seeds")


def print_table(table: dict[str, dict]) -> None:
    print(
        f"{'setting':<30} {'protocol':<16} {'frame acc':>9} {'seg IoU':>8} {'bnd MAE':>8} {'sliv':>5} {'short':>5}"
    )
    for name, res in table.items():
        for proto in PROTOCOLS:
            if proto in res:
                r = res[proto]
                print(
                    f"{name:<30} {proto:<16} {r['frame_accuracy']:9.3f} {r['segment_iou']:8.3f} "
                    f"{r['boundary_mae']:8.1f} {r['slivers']:5d} {r['shortest']:5d}"
                )


def end_to_end(dataset: Path, out: Path, truth: dict[int, list[Segment]]) -> dict[str, Any]:
    """Seed episode 1 -> all episodes through the stage with the current defaults; the checks."""
    out.mkdir(parents=True, exist_ok=True)
    seed_file = out / "seed_1.csv"
    pl.read_csv(LABELS).filter(pl.col("episode_index") == 1).write_csv(seed_file)
    params = Params()
    t = time.perf_counter()
    man = run_stage(
        "propagate", {"dataset": dataset, "seed_labels": seed_file}, params, out / "all_from_1", force=True
    ).manifest
    dt = time.perf_counter() - t
    pred = table_segments(read_table(out / "all_from_1" / "segments.parquet", "segments"))
    fps = float(DatasetReader(dataset).info.fps)
    min_len = round(params.propagate.min_segment_s * fps)
    seed_back = [(s.start, s.end, s.label) for s in pred[1]] == [(s.start, s.end, s.label) for s in truth[1]]
    shortest = min(s.length for ep, segs in pred.items() if ep != 1 for s in merge_adjacent(segs))
    return {
        "episodes": len(pred),
        "seconds": dt,
        "precision_fraction": man.metrics["precision_fraction"],
        "seed_labels_back_exactly": seed_back,
        "min_segment_frames": min_len,
        "shortest_target_segment": shortest,
        "no_segment_below_minimum": shortest >= min_len,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, default=ROOT.parent / "shared/datasets/g1_pick_bottle")
    ap.add_argument("--out", type=Path, default=ROOT / "data/bench/g1")
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks/results/labels")
    ap.add_argument("--settings", default=None, help="comma-separated setting names (default: all)")
    args = ap.parse_args()
    truth = hand_labels()
    reader = DatasetReader(args.dataset)
    stats = fit_stats(reader, PropagateParams())
    chosen = list(SETTINGS) if args.settings is None else args.settings.split(",")
    no_relations = [n for n in chosen if "relation" in SETTINGS[n].get("boundary_events", ())]
    if no_relations:
        # r_t needs tracked gripper and object positions: perception (grounded_sam2) on the videos,
        # which only 4 of the 100 episodes have and which needs a GPU; the simulator benchmark measures it.
        print(f"skipped (the G1 has no relations): {no_relations}")
        chosen = [n for n in chosen if n not in no_relations]
    table: dict[str, dict] = {}
    cache = RunCache(reader)  # episodes, alignments, classifiers shared by the settings
    run = RunLog(len(chosen) + 2)
    for name in [*chosen, NEW_DEFAULT]:
        t = time.perf_counter()
        table[name] = evaluate(
            reader, stats, truth, params_of(None if name == NEW_DEFAULT else SETTINGS[name]), cache
        )
        run.step(name, time.perf_counter() - t)
        print(
            "    "
            + ", ".join(
                f"{proto} {table[name][proto]['frame_accuracy']:.3f} / {table[name][proto]['boundary_mae']:.1f}"
                for proto in PROTOCOLS[:3]
            ),
            flush=True,
        )
    print(f"cache: {cache.summary()}", flush=True)
    table[NEW_DEFAULT]["params"] = Params().propagate.model_dump(mode="json")
    print(f"\nG1 propagation against hand labels ({LABELS.name})")
    print_table(table)
    t = time.perf_counter()
    e2e = end_to_end(args.dataset, args.out, truth)
    run.step("seed episode 1 -> all episodes through the stage", time.perf_counter() - t)
    print(
        f"\nseed episode 1 -> all {e2e['episodes']} episodes (new default, through the stage): {json.dumps(e2e)}"
    )
    table[NEW_DEFAULT]["end_to_end"] = e2e
    if args.settings is None:
        write_results(
            table,
            args.results,
            "g1",
            "G1 propagation against hand labels (benchmarks/g1_propagation.py)",
            PROTOCOLS,
        )
        from tasks.evaluate.segments_plot import plot_segments
        from tasks.schemas import write_table
        from tasks.segments import segments_table

        truth_pq = args.out / "g1_hand_labels.parquet"
        import pyarrow as pa

        write_table(
            pa.concat_tables([segments_table(ep, segs, "manual") for ep, segs in truth.items()]),
            truth_pq,
            "segments",
        )
        png = args.results / "g1_timelines.png"
        plot_segments(
            args.out / "all_from_1" / "segments.parquet", png, truth=truth_pq, episodes=[1, 2, 4, 5]
        )
        record = run.record(["benchmarks/g1_propagation.py", *sys.argv[1:]], cache=cache.summary())
        (args.results / "g1_run.json").write_text(json.dumps(record, indent=2))
        print(f"run: {json.dumps(record)}")
        print(f"results: {args.results}")


if __name__ == "__main__":
    main()
