"""Unchanged repeat of ``espada run``: the up-to-date path (no Prefect server) against a flow run, and the
CLI's start-up, in one run of this script.

    .venv/bin/python benchmarks/noop_run.py [--baseline a8ed8ff] [--repeats 3]

For each code version (``now``: this checkout's HEAD; ``before``: ``--baseline``, the commit before the
stage contract, whose every run went through a Prefect flow with a temporary server) the script clones
the repository into a temporary folder, builds the tiny sample pipeline once (``sample.episodes: 2``)
and then times, alternating, ``--repeats`` unchanged repeats of

* ``espada run``: ``now`` finds every stage up to date and finishes without Prefect;
* ``espada run --flow`` (``now`` only): the same repeat through a Prefect flow run, as ``before`` did;
* ``espada --help``: the CLI's start-up;

and whether ``import flows.cli`` (``-X importtime``) loads torch, transformers, lerobot or prefect.
Wall time is measured around each process. Results: ``benchmarks/results/noop_run/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml
from clone_env import BIN, env_for, timed

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "transformers", "lerobot", "prefect", "dvc")


def clone(rev: str, dest: Path) -> Path:
    subprocess.run(["git", "clone", "-q", "--shared", str(ROOT), str(dest)], check=True)
    subprocess.run(["git", "-C", str(dest), "checkout", "-q", rev], check=True)
    params = yaml.safe_load((dest / "params.yaml").read_text())
    params["sample"]["episodes"] = 2  # the tiny sample; every other section as the version ships it
    (dest / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    return dest


def heavy_imports(project: Path) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import flows.cli"],
        cwd=project,
        env=env_for(project),
        capture_output=True,
        text=True,
        check=True,
    )
    top = {ln.split("|")[-1].strip().split(".")[0] for ln in proc.stderr.splitlines() if "import time:" in ln}
    return sorted(top & set(HEAVY))


def summary(xs: list[float]) -> dict[str, float | list[float]]:
    return {"median": statistics.median(xs), "min": min(xs), "runs": [round(x, 3) for x in xs]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default="a8ed8ff", help="commit to compare with (default: a8ed8ff)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "noop_run" / "results.json")
    args = ap.parse_args()
    espada = str(BIN / "espada")
    work = Path(tempfile.mkdtemp(prefix="espada-noop-"))
    try:
        versions = {"now": clone("HEAD", work / "now"), "before": clone(args.baseline, work / "before")}
        commands: dict[str, dict[str, list[str]]] = {
            "now": {
                "run (up to date)": [espada, "run"],
                "run --flow": [espada, "run", "--flow"],
                "--help": [espada, "--help"],
            },
            "before": {"run (up to date)": [espada, "run"], "--help": [espada, "--help"]},
        }
        build: dict[str, float] = {}
        for name, project in versions.items():
            print(f"{name}: building the tiny sample pipeline in {project} ...", flush=True)
            build[name] = timed([espada, "run"], project)[0]
        times: dict[str, dict[str, list[float]]] = {n: {c: [] for c in cmds} for n, cmds in commands.items()}
        for i in range(args.repeats):
            for name, cmds in commands.items():
                for label, cmd in cmds.items():
                    wall = timed(cmd, versions[name])[0]
                    times[name][label].append(wall)
                    print(f"  repeat {i + 1}/{args.repeats} {name:6s} {label:18s} {wall:6.2f} s", flush=True)
        result = {
            "baseline": args.baseline,
            "head": subprocess.run(
                ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "build_seconds": build,
            "seconds": {n: {c: summary(v) for c, v in t.items()} for n, t in times.items()},
            "heavy_imports_of_flows_cli": {n: heavy_imports(p) for n, p in versions.items()},
        }
        now, before = result["seconds"]["now"], result["seconds"]["before"]
        result["ratios"] = {
            "before run / now run (up to date)": before["run (up to date)"]["median"]
            / now["run (up to date)"]["median"],
            "now run --flow / now run (up to date)": now["run --flow"]["median"]
            / now["run (up to date)"]["median"],
            "before --help / now --help": before["--help"]["median"] / now["--help"]["median"],
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps({k: result[k] for k in ("ratios", "heavy_imports_of_flows_cli")}, indent=2))
        for n in ("now", "before"):
            s = result["seconds"][n]
            print(f"{n}: " + ", ".join(f"{c} {v['median']:.2f} s" for c, v in s.items()))
        print(f"-> {args.out}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
