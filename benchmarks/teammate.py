"""What a teammate's three commands cost: `git clone`, `dvc pull`, `espada run` (nothing recomputed),
against computing the same outputs from scratch, in one run of this script.

    .venv/bin/python benchmarks/teammate.py [--episodes 50]

Alice clones this repository (HEAD) into a temporary folder, runs the sample pipeline
(``sample.episodes`` from ``--episodes``; everything else is the project's ``params.yaml``), commits
``dvc.lock`` and ``dvc push``es to the default remote, which sits beside the clones. Bob, in a sibling
folder, runs the README's three commands; the script times each, checks that no stage ran (every stage
``Cached``) and that both ``dvc.lock`` files are byte-identical. Results: ``benchmarks/results/teammate/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import yaml
from clone_env import BIN, timed

ROOT = Path(__file__).resolve().parents[1]
GIT = ["git", "-c", "user.email=bench@espada", "-c", "user.name=bench"]


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=50, help="sample.episodes (default 50, the project's)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "teammate" / "results.json")
    args = ap.parse_args()
    espada, dvc = str(BIN / "espada"), str(BIN / "dvc")
    side = Path(tempfile.mkdtemp(prefix="espada-teammate-"))
    try:
        alice, bob = side / "alice", side / "bob"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(alice)], check=True)
        params = yaml.safe_load((alice / "params.yaml").read_text())
        params["sample"]["episodes"] = args.episodes
        (alice / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
        subprocess.run([*GIT, "commit", "-qam", f"sample.episodes {args.episodes}"], cwd=alice, check=True)
        print(f"alice: espada run ({args.episodes} episodes) ...", flush=True)
        scratch, _ = timed([espada, "run"], alice)
        subprocess.run([*GIT, "add", "dvc.lock"], cwd=alice, check=True)
        subprocess.run([*GIT, "commit", "-qm", "pipeline outputs"], cwd=alice, check=True)
        push, _ = timed([dvc, "push", "-q"], alice)
        print(f"  from scratch {scratch:.1f} s, dvc push {push:.1f} s; bob's three commands ...", flush=True)
        clone, _ = timed(["git", "clone", "-q", str(alice), str(bob)], side, alice)
        pull, _ = timed([dvc, "pull", "-q"], bob)
        rerun, out = timed([espada, "run", "--json"], bob)
        record = json.loads(out)
        states = {s["stage"]: s["state"] for s in record["stages"]}
        if set(states.values()) - {"Cached", "Skipped"}:
            raise RuntimeError(f"bob's espada run recomputed stages: {states}")
        same_lock = (alice / "dvc.lock").read_bytes() == (bob / "dvc.lock").read_bytes()
        result = {
            "head": subprocess.run(
                ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "episodes": args.episodes,
            "alice_seconds": {"espada run from scratch": round(scratch, 2), "dvc push": round(push, 2)},
            "bob_seconds": {
                "git clone": round(clone, 2),
                "dvc pull": round(pull, 2),
                "espada run": round(rerun, 2),
            },
            "bob_states": states,
            "bob_prefect_startup": record["timing"]["prefect_startup"],
            "data_bytes": folder_bytes(bob / "data"),
            "dvc_lock_identical": same_lock,
            "ratio scratch / (pull + run)": round(scratch / (pull + rerun), 1),
        }
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result, indent=2))
        print(f"-> {args.out}")
    finally:
        shutil.rmtree(side, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
