"""A compile-by-reference stage process of a few episodes: its fixed cost, as a median of several runs.

    .venv/bin/python benchmarks/compile_startup.py                     # 2 episodes x 1,000 frames, 7 runs
    .venv/bin/python benchmarks/compile_startup.py --runs 11 --out /tmp/cs   # keep the work folder

Issue 28's target: ``espada stage compile`` with ``compile.video: reference`` on 2 episodes x 1,000
frames x 4 cameras (:mod:`benchmarks.fleet`'s dataset) in under 2 s of wall time. The dataset and
its propagated labels are written once; then the same compile runs ``--runs`` times as its own process
(``--force``, output to the same folder), after one unmeasured warm-up run (the OS page cache and
Python's bytecode cache, as a user's second run finds them). Each run's wall time, CPU time (user +
system) and peak RSS come from ``wait4``, with the machine's 1-minute load average before and after
it; the result reports their medians. Beside them:

- ``cli_startup``: ``espada stage compile --help`` the same way (the CLI's own imports and nothing of the stage);
- ``imports``: one more run under ``python -X importtime``: the heavy packages the process imported
  (torch, torchvision, lerobot.datasets, datasets, huggingface_hub, polars, pandas, ...) and the
  seconds of the slowest top-level imports;
- ``output_sha256``: the compiled folder's hash without ``manifest.json`` (:func:`tasks.hashing.tree_sha256`),
  the same on every run, so two commits' results say whether the output bytes changed.

The figures depend on what else the machine runs: compare runs at similar load averages.
Results: ``--results`` (default ``benchmarks/results/fleet/``) ``compile_startup_n{N}_t{T}.json``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.fleet import RESULTS, load_average, write_fleet_dataset  # noqa: E402
from benchmarks.scale import write_seed_labels  # noqa: E402

HEAVY = (
    "torch",
    "torchvision",
    "torchcodec",
    "lerobot.datasets",
    "datasets",
    "huggingface_hub",
    "transformers",
    "polars",
    "pandas",
    "scipy",
    "matplotlib",
    "prefect",
    "cv2",
)
"""Packages a compile by reference should not need to import (pandas: pyarrow imports it itself)."""


def timed(cmd: list[str], cwd: Path, env: dict[str, str]) -> dict[str, Any]:
    """One process: wall s, CPU s (user + system), peak RSS MiB, load average before and after."""
    before = load_average()
    t = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(
            f"{' '.join(cmd)} exited {os.waitstatus_to_exitcode(status)}\n{err.decode()[-3000:]}"
        )
    return {
        "wall_s": round(wall, 3),
        "cpu_s": round(usage.ru_utime + usage.ru_stime, 3),
        "peak_rss_mib": round(usage.ru_maxrss / 1024, 1),
        "load_before": before,
        "load_after": load_average(),
    }


def medians(runs: list[dict[str, Any]]) -> dict[str, Any]:
    keys = ("wall_s", "cpu_s", "peak_rss_mib")
    out: dict[str, Any] = {f"median_{k}": round(statistics.median(r[k] for r in runs), 3) for k in keys}
    out["min_wall_s"] = min(r["wall_s"] for r in runs)
    out["max_wall_s"] = max(r["wall_s"] for r in runs)
    out["load_range"] = [min(r["load_before"] for r in runs), max(r["load_after"] for r in runs)]
    return out


def parse_importtime(stderr: str) -> dict[str, Any]:
    """``-X importtime`` output: which :data:`HEAVY` packages were imported, the slowest top-level imports."""
    names, top = set(), []
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "|" not in line or "self [us]" in line:
            continue
        _, cumulative, name = line.split(":", 1)[1].split("|")
        names.add(name.strip())
        if not name[1:].startswith(" "):  # depth 0: imported by the program itself, not by a module
            top.append((int(cumulative) / 1e6, name.strip()))
    return {
        "heavy_imported": [h for h in HEAVY if h in names],
        "slowest_top_level_s": {n: round(s, 3) for s, n in sorted(top, reverse=True)[:8]},
    }


def imports(cmd: list[str], cwd: Path, env: dict[str, str]) -> dict[str, Any]:
    """The process once more under ``-X importtime``: :func:`parse_importtime` of what it imported."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", *cmd], cwd=cwd, env=env, capture_output=True, text=True
    )
    if proc.returncode != 0:
        raise SystemExit(f"-X importtime {' '.join(cmd)} exited {proc.returncode}\n{proc.stderr[-3000:]}")
    return parse_importtime(proc.stderr)


def prepare(work: Path, episodes: int, frames: int) -> tuple[list[str], dict[str, str]]:
    """The fleet dataset, its propagated labels and the compile command (video: reference)."""
    import yaml

    dataset, data = work / "dataset", work / "data"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    spawn = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(1, mp_context=spawn) as pool:
        bounds = pool.submit(write_fleet_dataset, dataset, episodes, frames).result()
    seed = work / "seed" / "segments.parquet"
    write_seed_labels(seed, bounds[0])
    doc = yaml.safe_load((ROOT / "params.yaml").read_text())
    doc["compile"]["video"] = "reference"
    params = work / "params.yaml"
    params.write_text(yaml.safe_dump(doc))
    espada = str(Path(sys.executable).with_name("espada"))
    # the bytecode cache as a user's install has it (a shell may set PYTHONDONTWRITEBYTECODE)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    common = ["--dataset", str(dataset), "--params", str(params), "--force"]
    propagate = [
        espada,
        "stage",
        "propagate",
        *common,
        "--seed-labels",
        str(seed),
        "--out",
        str(data / "05_propagate"),
    ]
    timed(propagate, work, env)
    compile_cmd = [espada, "stage", "compile", *common, "--labels", str(data / "05_propagate")]
    return [*compile_cmd, "--out", str(data / "06_compile")], env


def run(episodes: int, frames: int, runs: int, work: Path) -> dict[str, Any]:
    from tasks.hashing import tree_sha256

    cmd, env = prepare(work, episodes, frames)
    out = Path(cmd[-1])
    timed(cmd, work, env)  # warm-up: page cache, bytecode cache
    digest = tree_sha256(out)
    compile_runs = []
    for i in range(runs):
        compile_runs.append(timed(cmd, work, env))
        if tree_sha256(out) != digest:
            raise SystemExit(f"{out}: run {i + 1} wrote different bytes than the warm-up run")
        print(f"compile run {i + 1}/{runs}: {compile_runs[-1]}", flush=True)
    help_cmd = [cmd[0], "stage", "compile", "--help"]
    timed(help_cmd, work, env)
    cli_runs = [timed(help_cmd, work, env) for _ in range(runs)]
    return {
        "what": f"espada stage compile (compile.video: reference), {episodes} episodes x {frames} frames x 4 cameras",
        "episodes": episodes,
        "frames": frames,
        "runs": runs,
        "target_wall_s": 2.0,
        "compile": medians(compile_runs),
        "cli_startup": medians(cli_runs),
        "imports": imports(cmd, work, env),
        "output_sha256": digest,
        "compile_runs": compile_runs,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--runs", type=int, default=7, help="measured runs (after one warm-up)")
    ap.add_argument("--out", type=Path, default=None, help="work here and keep it (default: a temp folder)")
    ap.add_argument("--results", type=Path, default=RESULTS)
    args = ap.parse_args()
    if args.runs < 1:
        ap.error("--runs must be at least 1")
    work = args.out or Path(tempfile.mkdtemp(prefix="espada-compile-startup-"))
    print(
        f"compile start-up: N={args.episodes} x T={args.frames}, load {load_average()} -> {work}", flush=True
    )
    result = run(args.episodes, args.frames, args.runs, work)
    print(json.dumps({k: v for k, v in result.items() if k != "compile_runs"}, indent=2), flush=True)
    args.results.mkdir(parents=True, exist_ok=True)
    path = args.results / f"compile_startup_n{args.episodes}_t{args.frames}.json"
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(f"-> {path}")
    if args.out is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
