"""Benchmark the banded DTW engine (tasks.propagate.dtw) against dtaidistance and tslearn.

    .venv/bin/python benchmarks/dtw.py            # full run: pairs 1000x1100 and 2000x2300, 1,000 targets
    .venv/bin/python benchmarks/dtw.py --quick    # CI-sized: smaller pairs and 100 targets, a few seconds

All three libraries compute cost and warping path on the same random pairs (D = 60), after a warm-up
that also compiles the numba kernels; repeats run round-robin so that load from other processes hits
every library alike. Band: ours is b = floor(rho * max(T0, Tk)) around the straight line from (0, 0) to
(T0 - 1, Tk - 1); dtaidistance gets window = b + 1 and tslearn sakoe_chiba_radius = b, which both widen
the band by |T0 - Tk|, so for unequal lengths they fill more cells and find a path at most as costly.
Costs and paths are therefore compared only on equal-length pairs, where the three bands coincide.

The batch aligns one seed with targets of 1,000 to 1,500 frames on every core (tasks.propagate.dtw.dtw_many)
and reports wall time, peak traced memory (tracemalloc: NumPy arrays, the returned paths) and the
process's peak RSS (measured before dtaidistance and tslearn are imported).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from tasks.propagate.dtw import (
    DEFAULT_RHO,
    band_half_width,
    band_limits,
    dtw_many,
    dtw_path,
    working_set_bytes,
)

DIM = 60
REFERENCE_DTAI_MS = {"1000x1100": 5.7, "2000x2300": 27.7}
"""dtaidistance on these pairs on a quiet machine (shared/REFERENCE.md, "DTW anchors")."""


def _ours(x: np.ndarray, y: np.ndarray, b: int) -> tuple[float, np.ndarray]:
    r = dtw_path(x, y, band=b)
    return r.cost, r.path


def _dtai(x: np.ndarray, y: np.ndarray, b: int) -> tuple[float, np.ndarray]:
    from dtaidistance import dtw

    path, cost = dtw.warping_path(x, y, window=b + 1, use_c=True, use_ndim=True, include_distance=True)
    return float(cost), np.asarray(path)


def _tslearn(x: np.ndarray, y: np.ndarray, b: int) -> tuple[float, np.ndarray]:
    from tslearn.metrics import dtw_path as ts_dtw_path

    path, cost = ts_dtw_path(x, y, global_constraint="sakoe_chiba", sakoe_chiba_radius=b)
    return float(cost), np.asarray(path)


ENGINES: dict[str, Callable[[np.ndarray, np.ndarray, int], tuple[float, np.ndarray]]] = {
    "espada": _ours,
    "dtaidistance": _dtai,
    "tslearn": _tslearn,
}


def _time_pairs(pairs: list[tuple[int, int]], repeats: int, rng: np.random.Generator) -> list[dict]:
    rows = []
    for t0, tk in pairs:
        x = rng.standard_normal((t0, DIM))
        y = rng.standard_normal((tk, DIM))
        b = band_half_width(t0, tk, DEFAULT_RHO)
        for fn in ENGINES.values():  # warm-up: JIT compile, caches, thread pools
            fn(x, y, b)
        times: dict[str, list[float]] = {name: [] for name in ENGINES}
        for _ in range(repeats):
            for name, fn in ENGINES.items():
                t = time.perf_counter()
                fn(x, y, b)
                times[name].append(time.perf_counter() - t)
        lo, hi = band_limits(t0, tk, b)
        rows.append(
            {
                "pair": f"{t0}x{tk}",
                "b": b,
                "cells": int((hi - lo + 1).sum()),
                **{f"{n}_ms": 1e3 * statistics.median(v) for n, v in times.items()},
                **{f"{n}_min_ms": 1e3 * min(v) for n, v in times.items()},
            }
        )
    return rows


def _check_equal_length(sizes: list[int], rng: np.random.Generator) -> list[dict]:
    rows = []
    for t in sizes:
        x = rng.standard_normal((t, DIM))
        y = rng.standard_normal((t, DIM))
        b = band_half_width(t, t, DEFAULT_RHO)
        res = {name: fn(x, y, b) for name, fn in ENGINES.items()}
        c0, p0 = res["espada"]
        row: dict = {"pair": f"{t}x{t}", "b": b, "cost": c0}
        for name in ("dtaidistance", "tslearn"):
            c, p = res[name]
            row[f"{name}_rel"] = abs(c - c0) / c0
            row[f"{name}_path"] = bool(p.shape == p0.shape and np.array_equal(p, p0))
        rows.append(row)
    return rows


def _batch(n_targets: int, seed_len: int, workers: int, rng: np.random.Generator) -> dict:
    lengths = rng.integers(1000, 1501, size=n_targets)
    # Targets are views into one pool, so building them costs neither time nor memory inside the timing.
    pool = rng.standard_normal((int(lengths.max()) + 4096, DIM))
    offsets = rng.integers(0, pool.shape[0] - lengths.max(), size=n_targets)
    seed = rng.standard_normal((seed_len, DIM))

    def targets():
        for o, n in zip(offsets, lengths, strict=True):
            yield pool[o : o + n]

    dtw_many(seed, [pool[:1200], pool[7:1407]], workers=workers)  # warm-up: threads, kernels
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    t = time.perf_counter()
    cpu = time.process_time()
    results = dtw_many(seed, targets(), rho=DEFAULT_RHO, workers=workers)
    wall = time.perf_counter() - t
    cpu = time.process_time() - cpu
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss

    t = time.perf_counter()
    sub = min(n_targets, 100)
    dtw_many(seed, (pool[o : o + n] for o, n in zip(offsets[:sub], lengths[:sub], strict=True)), workers=1)
    one_worker = (time.perf_counter() - t) / sub * n_targets

    # Working set of one alignment at the longest target (numba allocates it outside tracemalloc's view).
    tk = int(lengths.max())
    per_worker = working_set_bytes(seed_len, tk, band_half_width(seed_len, tk, DEFAULT_RHO))
    return {
        "targets": n_targets,
        "seed_len": seed_len,
        "workers": workers,
        "wall_s": wall,
        "cpu_s": cpu,
        "per_target_ms": 1e3 * wall / n_targets,
        "one_worker_s_est": one_worker,
        "traced_peak_mb": peak / 2**20,
        "rss_peak_mb": rss1 / 1024,
        "rss_growth_mb": (rss1 - rss0) / 1024,
        "kernel_mb_per_worker": per_worker / 2**20,
        "path_mb": sum(r.path.nbytes for r in results) / 2**20,
        "mean_cost": float(np.mean([r.cost for r in results])),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="CI-sized run (smaller pairs, 100 targets)")
    ap.add_argument("--repeats", type=int, default=None, help="timed repeats per pair (default 30, quick 5)")
    ap.add_argument("--targets", type=int, default=None, help="batch size (default 1000, quick 100)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    rng = np.random.default_rng(args.seed)
    pairs = [(500, 550)] if args.quick else [(1000, 1100), (2000, 2300)]
    repeats = args.repeats or (5 if args.quick else 30)
    n_targets = args.targets or (100 if args.quick else 1000)

    print(
        f"banded DTW benchmark: D={DIM}, rho={DEFAULT_RHO}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.2f}, {'quick' if args.quick else 'full'} run"
    )
    # The batch runs first, so that its peak RSS is not tslearn's (it imports torch).
    bt = _batch(n_targets, 1250, args.workers, np.random.default_rng(args.seed + 1))
    print(f"\ncost + path, median of {repeats} round-robin repeats after warm-up (min in brackets)")
    hdr = f"{'pair':>10} {'b':>4} {'cells':>8} | {'espada ms':>15} {'dtaidistance ms':>17} {'tslearn ms':>15} | {'dtai/espada':>11} {'tslearn/espada':>14}"
    print(hdr)
    print("-" * len(hdr))
    rows = _time_pairs(pairs, repeats, rng)
    for r in rows:
        print(
            f"{r['pair']:>10} {r['b']:>4} {r['cells']:>8} | "
            f"{r['espada_ms']:>7.2f} ({r['espada_min_ms']:>5.2f}) "
            f"{r['dtaidistance_ms']:>8.2f} ({r['dtaidistance_min_ms']:>6.2f}) "
            f"{r['tslearn_ms']:>7.2f} ({r['tslearn_min_ms']:>5.2f}) | "
            f"{r['dtaidistance_ms'] / r['espada_ms']:>10.1f}x {r['tslearn_ms'] / r['espada_ms']:>13.1f}x"
        )
    for r in rows:
        if r["pair"] in REFERENCE_DTAI_MS:
            ref = REFERENCE_DTAI_MS[r["pair"]]
            print(
                f"  {r['pair']}: against the quiet-machine anchor of dtaidistance ({ref} ms, REFERENCE.md) "
                f"espada is {ref / r['espada_ms']:.1f}x faster (median) / {ref / r['espada_min_ms']:.1f}x (min)"
            )
    print("  (unequal lengths: dtaidistance/tslearn bands are widened by |T0-Tk|, so they fill more cells;")
    print("   costs are compared only on the equal-length pairs below)")

    eq = _check_equal_length([200] if args.quick else [1000, 2000], rng)
    print("\nequal-length agreement (same band for all three):")
    for r in eq:
        print(
            f"{r['pair']:>10} b={r['b']:<4} cost={r['cost']:.6f}  "
            f"dtaidistance: rel.diff {r['dtaidistance_rel']:.1e}, same path {r['dtaidistance_path']}  "
            f"tslearn: rel.diff {r['tslearn_rel']:.1e}, same path {r['tslearn_path']}"
        )

    print(
        f"\nbatch: 1 seed ({bt['seed_len']} frames) x {bt['targets']} targets (1000-1500 frames), "
        f"{bt['workers']} workers"
    )
    print(
        f"  wall {bt['wall_s']:.3f} s ({bt['per_target_ms']:.2f} ms/target; one worker ~{bt['one_worker_s_est']:.2f} s); "
        f"CPU {bt['cpu_s']:.3f} s, i.e. {bt['cpu_s'] / bt['wall_s']:.2f} cores busy on average "
        "(below the worker count when other processes hold the CPUs)"
    )
    print(
        f"  peak traced memory {bt['traced_peak_mb']:.1f} MiB (returned paths {bt['path_mb']:.1f} MiB); "
        f"process peak RSS {bt['rss_peak_mb']:.0f} MiB (+{bt['rss_growth_mb']:.1f} MiB during the batch); "
        f"kernel working set {bt['kernel_mb_per_worker']:.2f} MiB per worker"
    )

    vs_dtai = min(r["dtaidistance_ms"] / r["espada_ms"] for r in rows)
    vs_ts = min(r["tslearn_ms"] / r["espada_ms"] for r in rows)
    ok_eq = all(r["dtaidistance_rel"] < 1e-6 and r["tslearn_rel"] < 1e-6 for r in eq)
    same_path = all(r["dtaidistance_path"] and r["tslearn_path"] for r in eq)
    goal = " (goal: >= 3x)" if not args.quick else ""
    print(
        f"\nsummary: espada vs dtaidistance >= {vs_dtai:.1f}x{goal}, vs tslearn >= {vs_ts:.1f}x on every pair; "
        f"batch of {bt['targets']} targets {bt['wall_s']:.2f} s{' (goal: < 2 s)' if bt['targets'] == 1000 else ''}; "
        f"equal-length costs agree to 1e-6: {ok_eq}, identical paths: {same_path}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
