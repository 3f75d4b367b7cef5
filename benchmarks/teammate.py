"""What a teammate's three commands cost: `git clone`, `dvc pull`, `espada run` (nothing recomputed),
against computing the same outputs from scratch, in one run of this script.

    .venv/bin/python benchmarks/teammate.py [--episodes 50]

Alice clones this repository (HEAD) into a temporary folder, runs the sample pipeline
(``sample.episodes`` from ``--episodes``; everything else is the project's ``params.yaml``), commits
``dvc.lock`` and ``dvc push``es to the default remote, which sits beside the clones. Bob, in a sibling
folder, runs the README's three commands; the script times each, checks that no stage ran (every stage
``Cached``) and that both ``dvc.lock`` files are byte-identical. Results: ``benchmarks/results/teammate/results.json``.

    .venv/bin/python benchmarks/teammate.py --g1

The same on a user dataset project over a real S3 API: the G1 subset (``tests/data/g1_pick_bottle``)
under ``HF_LEROBOT_HOME/my-lab/g1_pick_bottle``, Alice's project made by ``espada init my-lab/g1_pick_bottle
--episodes 1,2``, a DVC remote on moto's S3 server on 127.0.0.1 (started and stopped here), and Bob with
his own copy of the dataset under the same repo id. Target: Bob's ``espada run`` under 3 s. Results:
``benchmarks/results/teammate/g1_s3.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import yaml
from clone_env import BIN, env_for, timed

ROOT = Path(__file__).resolve().parents[1]
GIT = ["git", "-c", "user.email=bench@espada", "-c", "user.name=bench"]
G1_REPO = "my-lab/g1_pick_bottle"


def folder_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


@contextlib.contextmanager
def s3_server() -> Iterator[str]:
    """moto's S3 API server on a free 127.0.0.1 port (``moto[server]``), stopped by its pid."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                urllib.request.urlopen(url, timeout=2).read()
                break
            except OSError:
                time.sleep(0.3)
        else:
            raise RuntimeError(f"moto server did not answer on {url}")
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def g1_round_trip(out: Path) -> int:
    """Alice and Bob on the G1 project over S3 (see the module docstring)."""
    espada, dvc = str(BIN / "espada"), str(BIN / "dvc")
    side = Path(tempfile.mkdtemp(prefix="espada-teammate-g1-"))
    os.environ.update(
        AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1"
    )
    try:
        with s3_server() as url:
            import boto3

            boto3.client("s3", endpoint_url=url).create_bucket(Bucket="lab")
            for who in ("alice", "bob"):
                shutil.copytree(ROOT / "tests" / "data" / "g1_pick_bottle", side / f"{who}-home" / G1_REPO)
            alice, bob = side / "alice", side / "bob"
            os.environ["HF_LEROBOT_HOME"] = str(side / "alice-home")
            subprocess.run(
                [espada, "init", G1_REPO, str(alice), "--episodes", "1,2"],
                check=True,
                env=env_for(alice.parent),
            )
            subprocess.run([dvc, "remote", "add", "-d", "lab", "s3://lab/espada"], cwd=alice, check=True)
            subprocess.run([dvc, "remote", "modify", "lab", "endpointurl", url], cwd=alice, check=True)
            print("alice: espada run (G1 episodes 1,2, at nice 10) ...", flush=True)
            scratch, _ = timed(["nice", "-n", "10", espada, "run"], alice)
            subprocess.run([*GIT, "add", "-A"], cwd=alice, check=True)
            subprocess.run([*GIT, "commit", "-qm", "G1 pipeline"], cwd=alice, check=True)
            push, _ = timed([dvc, "push", "-q"], alice)
            os.environ["HF_LEROBOT_HOME"] = str(side / "bob-home")
            clone, _ = timed(["git", "clone", "-q", str(alice), str(bob)], side, alice)
            pull, _ = timed([dvc, "pull", "-q"], bob)
            # Bob's espada run three times: right after the pull (the first run asks dvc status once),
            # again, and once with a code memo of its own (a machine where espada never ran before).
            runs: dict[str, dict[str, object]] = {}
            for label, memo in (
                ("first after dvc pull", None),
                ("again", None),
                ("code identity not yet memoised on the machine", str(side / "bob-code-memo")),
            ):
                if memo is not None:
                    os.environ["ESPADA_CODE_MEMO"] = memo
                load = os.getloadavg()
                before = resource.getrusage(resource.RUSAGE_CHILDREN)
                wall, text = timed([espada, "run", "--json"], bob)
                after = resource.getrusage(resource.RUSAGE_CHILDREN)
                cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
                os.environ.pop("ESPADA_CODE_MEMO", None)
                record = json.loads(text)
                states = {s["stage"]: s["state"] for s in record["stages"]}
                if set(states.values()) - {"Cached", "Skipped"}:
                    raise RuntimeError(f"bob's espada run recomputed stages: {states}")
                runs[label] = {
                    "seconds": round(wall, 2),
                    "cpu_seconds": round(cpu, 2),  # user + system, the command and its children
                    "load_average_1_5_15_min_before": [round(v, 2) for v in load],
                    "dvc": record["dvc"].get("note") or record["dvc"].get("reason"),
                }
            rerun = float(runs["first after dvc pull"]["seconds"])  # type: ignore[arg-type]
            repro, repro_out = timed([dvc, "repro"], bob)
            ran = [ln for ln in repro_out.splitlines() if ln.startswith("Running stage")]
            result = {
                "head": subprocess.run(
                    ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
                ).stdout.strip(),
                "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "dataset": f"{G1_REPO} (tests/data/g1_pick_bottle), episodes 1,2",
                "remote": "S3 API (moto server on 127.0.0.1)",
                "alice_seconds": {"espada run from scratch": round(scratch, 2), "dvc push": round(push, 2)},
                "bob_seconds": {
                    "git clone": round(clone, 2),
                    "dvc pull": round(pull, 2),
                    "espada run": round(rerun, 2),
                    "dvc repro": round(repro, 2),
                },
                "bob_espada_runs": runs,
                "cpu_cores": os.cpu_count(),
                "bob_states": states,
                "bob_dvc_repro_ran": ran,
                "dvc_lock_identical": (alice / "dvc.lock").read_bytes() == (bob / "dvc.lock").read_bytes(),
                "bob_espada_run_under_3s": rerun < 3.0,
                "status_after_repro": json.loads(
                    subprocess.run([dvc, "status", "--json"], cwd=bob, capture_output=True, text=True).stdout
                    or "{}"
                ),
            }
    finally:
        shutil.rmtree(side, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    print(f"-> {out}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=50, help="sample.episodes (default 50, the project's)")
    ap.add_argument("--g1", action="store_true", help="the G1 subset as a project, over an S3 API remote")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if args.g1:
        return g1_round_trip(args.out or ROOT / "benchmarks" / "results" / "teammate" / "g1_s3.json")
    args.out = args.out or ROOT / "benchmarks" / "results" / "teammate" / "results.json"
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
