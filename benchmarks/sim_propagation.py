"""Propagation accuracy on the simulator against its ground truth (issue 30's protocol).

    nice -n 10 .venv/bin/python benchmarks/sim_propagation.py [--episodes 50] [--results benchmarks/results/labels]
        [--settings NAME,NAME] [--datasets NAME,NAME | none] [--rates 12,30,50 | --rates none]

Datasets (generated once under data/bench/, then reused): ``espada sample aloha --episodes N --seed 0``
for transfer_cube and insertion at jitter 0.3 and 0.5, and a variant no setting was tuned on
(transfer_cube, sample seed 11, jitter 0.4, pose noise 0.05). Seeds: the ``rules`` segmenter on
world-frame oracle relations for episode 0 (one seed, the other N-1 episodes are targets) and for
episodes 0 and 1 (two seeds, N-2 targets) and 0, 1 and 2 (three seeds, N-3 targets: with two seeds a
vote takes the locally cheaper seed's label whatever its weighting, so ``vote_temperature`` acts only
here); episode 0's ground truth as a seed for reference. Every
setting of :data:`tasks.evaluate.propagation.SIM_SETTINGS` and the new default run through the propagate
stage's own code (:class:`tasks.propagate.stage.Propagator`); reported: frame accuracy, macro segment
IoU, boundary MAE (frames), slivers (segments shorter than 0.2 s) and the shortest segment (frames).
``boundary_events: [relation]`` reads the world-frame relations the rules seed was computed from.

Frame rates (``sim_rates.{md,json}``): the two jitter-0.3 datasets resampled from 50 fps to 12 and 30 fps
(nearest frame: target frame ``i`` is source frame ``round(i * 50 / rate)``; ``fps`` in ``meta/info.json``,
timestamps, episode lengths and the ground truth follow; the ``rules`` seed, the relations and the ground
truth are the 50 fps ones taken at the same frames), under the same settings in seconds
(:data:`RATE_SETTINGS`), so a setting that holds in seconds scores alike at 12, 30 and 50 fps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tasks.contract import run_stage
from tasks.dataset.reader import DatasetReader
from tasks.evaluate.propagation import (
    NEW_DEFAULT,
    SETTINGS,
    SIM_SETTINGS,
    VOTE_SETTINGS,
    RunCache,
    RunLog,
    params_of,
    propagate_targets,
    score_targets,
    summarise,
    write_results,
)
from tasks.params import Params, PropagateParams, SampleParams
from tasks.propagate.relations import read_distances
from tasks.propagate.stage import fit_stats
from tasks.schemas import read_table, write_table
from tasks.segments import Segment, codes_to_segments, segments_to_codes, table_segments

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
TWO_SEED_SETTINGS = ("today (best seed)", *VOTE_SETTINGS)
SIM_PROTOCOLS = ("rules seed", "two rules seeds", "three rules seeds", "truth seed")
RATE_DATASETS = ("transfer_cube j0.3", "insertion j0.3")
RATE_SETTINGS = (
    "today (best seed)",
    "3 events gripper+speed 0.3s",
    "3 events relation 0.3s",
    "snap in seconds 0.24s/0.1s",
    NEW_DEFAULT,
)
RATES = (12.0, 30.0, 50.0)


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


def source_frames(length: int, src_fps: float, rate: float) -> np.ndarray:
    """Source frames of a ``rate`` fps version of a ``src_fps`` episode (nearest frame)."""
    n = max(1, int(np.floor((length - 1) * rate / src_fps)) + 1)
    return np.minimum(np.round(np.arange(n) * src_fps / rate).astype(np.int64), length - 1)


def resample_segments(segs: list[Segment], frames: np.ndarray, length: int) -> list[Segment]:
    return codes_to_segments(segments_to_codes(segs, length)[frames])


def resample_dataset(src: Path, dst: Path, rate: float) -> dict[int, np.ndarray]:
    """A copy of the v3.0 dataset ``src`` at ``rate`` fps under ``dst`` (module docstring); returns
    each episode's source frames. Written once, reused."""
    reader = DatasetReader(src)
    src_fps = float(reader.info.fps)
    frames = {ep: source_frames(m.length, src_fps, rate) for ep, m in reader.episodes.items()}
    if (dst / "meta" / "info.json").is_file():
        return frames
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        import shutil

        shutil.rmtree(tmp)
    (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (tmp / "data" / "chunk-000").mkdir(parents=True)
    data = pq.read_table(src / "data" / "chunk-000" / "file-000.parquet")
    eps_col = data.column("episode_index").to_numpy()
    fi_col = data.column("frame_index").to_numpy()
    keep, new_frame, starts, lengths = [], [], {}, {}
    row0 = 0
    for ep in sorted(frames):
        rows = np.flatnonzero(eps_col == ep)
        rows = rows[np.argsort(fi_col[rows])]
        take = rows[frames[ep]]
        keep.append(take)
        new_frame.append(np.arange(take.size))
        starts[ep], lengths[ep] = row0, int(take.size)
        row0 += int(take.size)
    idx = np.concatenate(keep)
    nf = np.concatenate(new_frame)
    out = data.take(pa.array(idx))
    cols = {
        "frame_index": pa.array(nf, out.schema.field("frame_index").type),
        "index": pa.array(np.arange(idx.size), out.schema.field("index").type),
        "timestamp": pa.array((nf / rate).astype(np.float32), out.schema.field("timestamp").type),
    }
    for name, col in cols.items():
        out = out.set_column(out.schema.get_field_index(name), name, col)
    pq.write_table(out, tmp / "data" / "chunk-000" / "file-000.parquet")
    meta = pq.read_table(src / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    m_eps = meta.column("episode_index").to_pylist()
    for name, values in (
        ("length", [lengths[e] for e in m_eps]),
        ("dataset_from_index", [starts[e] for e in m_eps]),
        ("dataset_to_index", [starts[e] + lengths[e] for e in m_eps]),
    ):
        meta = meta.set_column(meta.schema.get_field_index(name), name, pa.array(values, pa.int64()))
    pq.write_table(meta, tmp / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    for f in ("tasks.parquet", "stats.json"):
        (tmp / "meta" / f).write_bytes((src / "meta" / f).read_bytes())
    info = json.loads((src / "meta" / "info.json").read_text())
    info["fps"] = rate
    info["total_frames"] = int(idx.size)
    (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    tmp.rename(dst)
    return frames


def run_rates(args: argparse.Namespace, rates: list[float], run: RunLog) -> dict[str, dict]:
    """The frame-rate protocol (module docstring): rules seed on episode 0, 49 targets, per rate."""
    table: dict[str, dict] = {}
    for dname in RATE_DATASETS:
        ds = dataset_dir(DATASETS[dname], args.episodes)
        work = ROOT / "data" / "bench" / f"prop_{ds.name}"
        truth50 = table_segments(read_table(ds / "sim" / "phases.parquet", "segments"))
        rules50 = table_segments(read_table(rules_seed(ds, work, 0), "segments"))[0]
        src_reader = DatasetReader(ds)
        src_len = {i: m.length for i, m in src_reader.episodes.items()}
        dist50 = read_distances(work / "relations", src_len)
        for rate in rates:
            if rate == float(src_reader.info.fps):
                reader, frames = src_reader, {e: np.arange(n) for e, n in src_len.items()}
            else:
                dst = ROOT / "data" / "bench" / f"{ds.name}_{rate:g}fps"
                frames = resample_dataset(ds, dst, rate)
                reader = DatasetReader(dst)
            truth = {e: resample_segments(truth50[e], frames[e], src_len[e]) for e in frames}
            seed = {0: resample_segments(rules50, frames[0], src_len[0])}
            dist = {e: {k: v[frames[e]] for k, v in d.items()} for e, d in dist50.items()}
            stats = fit_stats(reader, PropagateParams())
            fps = float(reader.info.fps)
            cache = RunCache(reader)
            for sname in RATE_SETTINGS:
                params = params_of(None if sname == NEW_DEFAULT else SETTINGS[sname])
                t = time.perf_counter()
                targets = reader.episode_indices[1:]
                labels = propagate_targets(reader, seed, params, targets, stats, dist, cache)
                r = summarise(score_targets(labels, truth, fps))
                r["fps"] = fps
                r["boundary_mae_s"] = r["boundary_mae"] / fps
                table[f"{dname} | {rate:g} fps | {sname}"] = {"rules seed": r}
                print(
                    f"{dname} | {rate:g} fps | {sname}: acc {r['frame_accuracy']:.3f} MAE {r['boundary_mae']:.1f} "
                    f"frames ({r['boundary_mae_s'] * 1000:.0f} ms) slivers {r['slivers']} shortest "
                    f"{r['shortest']}",
                    flush=True,
                )
                run.step(f"{dname} | {rate:g} fps | {sname}", time.perf_counter() - t)
    return table


def write_rates(table: dict[str, dict], results: Path) -> None:
    lines = [
        "# Simulator propagation at 12, 30 and 50 fps (benchmarks/sim_propagation.py, rules seed on episode 0)",
        "",
        "| dataset | fps | setting | frame acc | seg IoU | bnd MAE (frames) | bnd MAE (ms) | slivers | shortest |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, res in table.items():
        r = res["rules seed"]
        dname, rate, sname = name.split(" | ")
        lines.append(
            f"| {dname} | {rate} | {sname} | {r['frame_accuracy']:.3f} | {r['segment_iou']:.3f} | "
            f"{r['boundary_mae']:.1f} | {r['boundary_mae_s'] * 1000:.0f} | {r['slivers']} | {r['shortest']} |"
        )
    (results / "sim_rates.md").write_text("\n".join(lines) + "\n")
    (results / "sim_rates.json").write_text(json.dumps(table, indent=2, default=str))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks/results/labels")
    ap.add_argument("--settings", default=None, help="comma-separated setting names (default: all)")
    ap.add_argument("--datasets", default=None, help="comma-separated dataset names (default: all)")
    ap.add_argument("--rates", default="12,30,50", help="frame rates of the rates protocol, or 'none'")
    args = ap.parse_args()
    chosen = list(SIM_SETTINGS) if args.settings is None else args.settings.split(",")
    names = list(DATASETS) if args.datasets is None else [n for n in args.datasets.split(",") if n != "none"]
    table: dict[str, dict] = {}
    rates = [] if args.rates == "none" else [float(r) for r in args.rates.split(",")]
    run = RunLog(len(names) * (len(chosen) + 1) + len(RATE_DATASETS) * len(rates) * len(RATE_SETTINGS))
    caches = []
    for dname in names:
        ds = sample(DATASETS[dname], args.episodes)
        work = ROOT / "data" / "bench" / f"prop_{ds.name}"
        truth_tab = read_table(ds / "sim" / "phases.parquet", "segments")
        truth = table_segments(truth_tab)
        gt_seed = work / "gt_seed.parquet"
        write_table(truth_tab.filter(pc.equal(truth_tab["episode_index"], 0)), gt_seed, "segments")
        rules = {ep: table_segments(read_table(rules_seed(ds, work, ep), "segments"))[ep] for ep in (0, 1, 2)}
        reader = DatasetReader(ds)
        fps = float(reader.info.fps)
        dist = read_distances(work / "relations", {i: m.length for i, m in reader.episodes.items()})
        stats = fit_stats(reader, PropagateParams())
        eps = reader.episode_indices
        cache = RunCache(reader)  # episodes, alignments, classifiers shared by this dataset's settings
        for sname in [*chosen, NEW_DEFAULT]:
            params = params_of(None if sname == NEW_DEFAULT else SETTINGS[sname])
            t = time.perf_counter()
            res: dict[str, Any] = {}
            runs = {"rules seed": ({0: rules[0]}, eps[1:])}
            if sname in (*TWO_SEED_SETTINGS, NEW_DEFAULT):
                runs["two rules seeds"] = ({0: rules[0], 1: rules[1]}, eps[2:])
                runs["three rules seeds"] = ({e: rules[e] for e in (0, 1, 2)}, eps[3:])
            if sname in ("today (best seed)", NEW_DEFAULT):
                runs["truth seed"] = ({0: truth[0]}, eps[1:])
            for proto, (seeds, targets) in runs.items():
                labels = propagate_targets(reader, seeds, params, targets, stats, dist, cache)
                res[proto] = summarise(score_targets(labels, truth, fps))
            table[f"{dname} | {sname}"] = res
            run.step(f"{dname} | {sname}", time.perf_counter() - t)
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
        print(f"{dname} cache: {cache.summary()}", flush=True)
        caches.append(f"{dname}: {cache.summary()}")
    if rates:
        rate_table = run_rates(args, rates, run)
        if args.settings is None:
            write_rates(rate_table, args.results)
            print(f"rates: {args.results / 'sim_rates.md'}")
    if args.settings is None and args.datasets is None:
        record = run.record(["benchmarks/sim_propagation.py", *sys.argv[1:]], cache=caches)
        (args.results / "sim_run.json").write_text(json.dumps(record, indent=2))
        print(f"run: {json.dumps(record)}")


if __name__ == "__main__":
    main()
