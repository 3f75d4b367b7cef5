"""Reproducible retraining across machines: clone, `dvc pull`, and `espada run` recomputes nothing.

Two clones side by side (different paths, as two machines would have). A runs the sample pipeline,
commits `dvc.lock` and pushes its outputs to the default remote (beside the clones); B clones A, pulls,
and runs `espada run` (no stage executes: every stage is up to date by its manifest, nothing is written
into the stage folders and no stage run record appears) and `dvc repro` (nothing to do). dvc.lock is
byte-identical in A and B, and when A deletes its outputs and recomputes them, dvc.lock is unchanged.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.flows.conftest import make_project, run_cli, run_dvc

pytestmark = pytest.mark.slow

GIT = ["git", "-c", "user.email=test@espada", "-c", "user.name=test"]


def git(*args: str, cwd: Path) -> str:
    return subprocess.run([*GIT, *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def stage_files(data: Path) -> dict[str, tuple[int, int]]:
    """(inode, mtime) of every file in the stage folders: unchanged means nothing was rewritten."""
    return {
        str(p.relative_to(data)): (p.stat().st_ino, p.stat().st_mtime_ns)
        for d in sorted(data.glob("0*"))
        for p in d.rglob("*")
        if p.is_file()
    }


def stage_records(data: Path) -> list[str]:
    runs = data / ".runs"
    return sorted(str(p.relative_to(runs)) for p in runs.rglob("*.json") if p.parent != runs)


def test_a_teammate_pulls_and_recomputes_nothing(
    tmp_path_factory: pytest.TempPathFactory, prefect_server: str
) -> None:
    side = tmp_path_factory.mktemp("machines")
    a = make_project(side / "alice")
    run_cli("run", cwd=a, env={"PREFECT_API_URL": ""}, timeout=600)
    git("add", "dvc.lock", cwd=a)
    git("commit", "-qm", "pipeline outputs", cwd=a)
    run_dvc("push", cwd=a)
    remote = side / "espada-dvc-remote"
    assert any(remote.rglob("*")), "the default remote is beside the clones"

    b = side / "bob"
    git("clone", "-q", str(a), str(b), cwd=side)
    run_dvc("pull", cwd=b)
    assert "up to date" in run_dvc("status", cwd=b).stdout
    before = stage_files(b / "data")
    proc = run_cli("run", "--json", cwd=b, env={"PREFECT_API_URL": ""})
    record = json.loads(proc.stdout)
    assert {s["stage"]: s["state"] for s in record["stages"]} == {
        "sample": "Cached",
        "tracks": "Skipped",
        "relations": "Cached",
        "seed_labels": "Cached",
        "propagate": "Cached",
        "compile": "Cached",
    }
    # How the test knows nothing executed: no output file was rewritten, no stage run record was
    # written, no Prefect server was started, and DVC had nothing to record.
    assert stage_files(b / "data") == before
    assert stage_records(b / "data") == []
    assert record["timing"]["prefect_startup"] is None
    assert record["dvc"]["note"] == "dvc.lock already records these outputs"
    repro = run_dvc("repro", cwd=b).stdout
    assert "Running stage" not in repro
    assert (a / "dvc.lock").read_bytes() == (b / "dvc.lock").read_bytes()
    # lineage on B reads the manifests (B has no run records: computed elsewhere)
    chain = json.loads(run_cli("lineage", "data/06_compile", "--json", cwd=b).stdout)["chain"]
    assert [n["stage"] for n in chain] == ["sample", "relations", "seed_labels", "propagate", "compile"]
    assert all("run" not in n for n in chain)
    assert "verified" in run_cli("lineage", "data/06_compile", "--verify", cwd=b).stderr

    # A recomputes everything from scratch: the same bytes, the same dvc.lock.
    lock = (a / "dvc.lock").read_bytes()
    for d in (a / "data").glob("0*"):
        shutil.rmtree(d)
    record = json.loads(run_cli("run", "--json", cwd=a, env={"PREFECT_API_URL": ""}).stdout)
    assert {s["state"] for s in record["stages"]} == {"Completed", "Skipped"}
    assert (a / "dvc.lock").read_bytes() == lock
    assert git("status", "--porcelain", "dvc.lock", cwd=a) == ""
