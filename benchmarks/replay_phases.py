"""Which precision phase loses insertion at speed? Open-loop replay (tasks.evaluate.replay) of a sample with
truth labels at casual 4x / precision 2x, one group of the simulator's precision phases at 1x; and the
contact refinement with larger distances.

    python benchmarks/replay_phases.py DATASET OUT.json [EPISODES]
"""

import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from tasks.evaluate.replay import ReplayConfig, load_sample, replay_episode, summarise


@dataclass(frozen=True)
class Cfg(ReplayConfig):
    def factors(self):
        return {0: self.casual, 1: self.precision, 2: 1}


GROUPS = {
    "slow descend+grasp": {"descend", "grasp"},
    "slow insert+hold": {"insert", "hold"},
    "slow grasp": {"grasp"},
    "slow insert": {"insert"},
}


def codes_for(ep, ph, slow):
    c = ep.labels["truth"].astype(np.int8).copy()
    for r in ph:
        if r["episode_index"] == ep.index and r["note"] in slow:
            c[r["start"] : r["end"]] = 2
    return c


def work(args):
    task, ep, cfgs = args
    return replay_episode(task, ep, cfgs)


if __name__ == "__main__":
    ds, out_file = Path(sys.argv[1]), Path(sys.argv[2])
    task, eps = load_sample(ds)
    eps = eps[: int(sys.argv[3]) if len(sys.argv) > 3 else 8]
    ph = pq.read_table(ds / "sim/phases.parquet").to_pylist()
    cfgs = []
    for name, slow in GROUPS.items():
        for ep in eps:
            ep.labels[name] = codes_for(ep, ph, slow)
        cfgs.append(Cfg(name, name, 2, 4))
    for d in (0.04, 0.06):
        cfgs.append(
            ReplayConfig(f"truth 2/4 contact1 {int(d * 100)}cm", "truth", 2, 4, contact=1, contact_distance=d)
        )
    rows = []
    with ProcessPoolExecutor(3, mp_context=get_context("spawn")) as pool:
        for r in pool.map(work, [(task, ep, cfgs) for ep in eps]):
            rows += r
    out = summarise(task, rows, cfgs)
    out_file.write_text(json.dumps({"command": " ".join(sys.argv), "rows": out}, indent=1))
    for s in out:
        print(
            s["config"],
            s["replicas"],
            round(s["success"], 3),
            round(s["success_lo"], 3),
            round(s["success_hi"], 3),
            round(s["speedup"], 2),
            round(s["path_precision"] or 0, 2),
        )
