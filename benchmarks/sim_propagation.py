"""Propagation accuracy on the simulator against its ground truth (issue 30's protocol).

    nice -n 10 .venv/bin/python benchmarks/sim_propagation.py [--episodes 50] [--results benchmarks/results/labels]
        [--settings NAME,NAME] [--datasets NAME,NAME]

Datasets (generated once under data/bench/, then reused): ``espada sample aloha --episodes N --seed 0``
for transfer_cube and insertion at jitter 0.3 and 0.5, and a variant no setting was tuned on
(transfer_cube, sample seed 11, jitter 0.4, pose noise 0.05). Seeds: the ``rules`` segmenter on
world-frame oracle relations for episode 0 (one seed, the other N-1 episodes are targets) and for
episodes 0 and 1 (two seeds, N-2 targets); episode 0's ground truth as a seed for reference. Every
setting of :data:`tasks.evaluate.propagation.SIM_SETTINGS` and the new default run through the propagate
stage's own code (:class:`tasks.propagate.stage.Propagator`); reported: frame accuracy, macro segment
IoU, boundary MAE (frames), slivers (segments shorter than 0.2 s) and the shortest segment (frames).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from tasks.contract import run_stage
from tasks.dataset.reader import DatasetReader
from tasks.evaluate.propagation import (
    NEW_DEFAULT,
    SETTINGS,
    SIM_SETTINGS,
    params_of,
    propagate_targets,
    score_targets,
    summarise,
    write_results,
)
from tasks.params import Params, PropagateParams, SampleParams
from tasks.propagate.stage import fit_stats
from tasks.schemas import read_table, write_table
from tasks.segments import table_segments

ROOT = Path(__file__).resolve().parents[1]

DATASETS: dict[str, dict[str, Any]] = {
    "transfer_cube j0.3": {"task": "transfer_cube", "jitter": 0.3},
    "insertion j0.3": {"task": "insertion", "jitter": 0.3},
    "transfer_cube j0.5": {"task": "transfer_cube", "jitter": 0.5},
    "insertion j0.5": {"task": "insertion", "jitter": 0.5},
    "variant transfer_cube s11 j0.4 pn0.05": {
        "task": "transfer_cube",
        "jitter": 0.4,
        "seed": 11,
        "pose_noise": 0.05,
    },
}
TWO_SEED_SETTINGS = ("today (best seed)", "2 vote")
SIM_PROTOCOLS = ("rules seed", "two rules seeds", "truth seed")


def dataset_dir(spec: dict[str, Any], episodes: int) -> Path:
    task, jitter = spec["task"], spec["jitter"]
    if "seed" in spec:
        name = f"sim_variant_{task}_s{spec['seed']}_j{jitter}_pn{spec['pose_noise']}"
    else:
        name = f"sim_{task}_{episodes}" + ("" if jitter == 0.3 else f"_j{jitter}")
    return ROOT / "data" / "bench" / name


def sample(spec: dict[str, Any], episodes: int) -> Path:
    out = dataset_dir(spec, episodes)
    if not (out / "sim" / "phases.parquet").is_file():
        sp = SampleParams(episodes=episodes, **{"seed": 0, **spec})
        run_stage("sample", {}, Params(sample=sp), out, force=True)
    return out


def rules_seed(dataset: Path, work: Path, episode: int) -> Path:
    run_stage("relations", {"dataset": dataset}, Params(), work / "relations")
    out = work / f"seed_labels_{episode}"
    params = Params.model_validate({"seed_labels": {"seed_episode": episode}})
    run_stage("seed_labels", {"dataset": dataset, "relations": work / "relations"}, params, out)
    return out / "segments.parquet"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks/results/labels")
    ap.add_argument("--settings", default=None, help="comma-separated setting names (default: all)")
    ap.add_argument("--datasets", default=None, help="comma-separated dataset names (default: all)")
    args = ap.parse_args()
    chosen = list(SIM_SETTINGS) if args.settings is None else args.settings.split(",")
    names = list(DATASETS) if args.datasets is None else args.datasets.split(",")
    table: dict[str, dict] = {}
    for dname in names:
        ds = sample(DATASETS[dname], args.episodes)
        work = ROOT / "data" / "bench" / f"prop_{ds.name}"
        truth_tab = read_table(ds / "sim" / "phases.parquet", "segments")
        truth = table_segments(truth_tab)
        gt_seed = work / "gt_seed.parquet"
        write_table(truth_tab.filter(pc.equal(truth_tab["episode_index"], 0)), gt_seed, "segments")
        rules = {ep: table_segments(read_table(rules_seed(ds, work, ep), "segments"))[ep] for ep in (0, 1)}
        reader = DatasetReader(ds)
        fps = float(reader.info.fps)
        stats = fit_stats(reader, PropagateParams())
        eps = reader.episode_indices
        for sname in [*chosen, NEW_DEFAULT]:
            params = params_of(None if sname == NEW_DEFAULT else SETTINGS[sname])
            t = time.perf_counter()
            res: dict[str, Any] = {}
            runs = {"rules seed": ({0: rules[0]}, eps[1:])}
            if sname in (*TWO_SEED_SETTINGS, NEW_DEFAULT):
                runs["two rules seeds"] = ({0: rules[0], 1: rules[1]}, eps[2:])
            if sname in ("today (best seed)", NEW_DEFAULT):
                runs["truth seed"] = ({0: truth[0]}, eps[1:])
            for proto, (seeds, targets) in runs.items():
                labels = propagate_targets(reader, seeds, params, targets, stats)
                res[proto] = summarise(score_targets(labels, truth, fps))
            table[f"{dname} | {sname}"] = res
            print(f"{dname} | {sname}: {time.perf_counter() - t:.1f} s", flush=True)
            for proto, r in res.items():
                print(
                    f"    {proto:<16} acc {r['frame_accuracy']:.3f} IoU {r['segment_iou']:.3f} "
                    f"MAE {r['boundary_mae']:.1f} slivers {r['slivers']} shortest {r['shortest']}",
                    flush=True,
                )
        if args.settings is None and args.datasets is None:
            write_results(
                table,
                args.results,
                "sim",
                "Simulator propagation against sim/phases.parquet (benchmarks/sim_propagation.py)",
                protocols=SIM_PROTOCOLS,
                name_cols=("dataset", "setting"),
            )
            (args.results / "sim_default_params.json").write_text(
                json.dumps(Params().propagate.model_dump(mode="json"), indent=2)
            )
            print(f"results so far: {args.results}")


if __name__ == "__main__":
    main()
