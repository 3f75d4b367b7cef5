"""End to end: `espada run` against `dvc repro` on the tiny sample, in temporary git copies of the project."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from flows.lineage import lineage, verify
from tasks.manifest import read_manifest
from tasks.params import load_params
from tests.flows.conftest import (
    ESPADA,
    TINY_PARAMS,
    make_project,
    parquet_tables,
    project_env,
    run_cli,
    run_dvc,
    stop_group,
    write_params,
)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def project_b(tmp_path_factory: pytest.TempPathFactory, project_a: tuple[Path, dict]) -> Path:
    """A copy of project A's code after one `dvc repro` from scratch."""
    root = make_project(tmp_path_factory.mktemp("b") / "project", source=project_a[0])
    run_dvc("repro", cwd=root)
    return root


def ran_stages(dvc_output: str) -> list[str]:
    return [line.split("'")[1] for line in dvc_output.splitlines() if line.startswith("Running stage")]


def states(record: dict) -> dict[str, str]:
    return {s["stage"]: s["state"] for s in record["stages"]}


def test_run_records_its_outputs_with_dvc(project_a: tuple[Path, dict]) -> None:
    root, record = project_a
    assert states(record) == {
        "sample": "Completed",
        "tracks": "Skipped",
        "relations": "Completed",
        "seed_labels": "Completed",
        "propagate": "Completed",
        "compile": "Completed",
    }
    assert record["dvc"]["recorded"] is True
    assert (root / "dvc.lock").is_file()
    assert "up to date" in run_dvc("status", cwd=root).stdout
    assert ran_stages(run_dvc("repro", cwd=root).stdout) == []


def test_propagate_fans_out_over_shards(project_a: tuple[Path, dict]) -> None:
    _, record = project_a
    prop = next(s for s in record["stages"] if s["stage"] == "propagate")
    names = [t["name"] for t in prop["tasks"]]
    assert names == ["propagate-shard[0]", "propagate-shard[1]", "propagate-merge"]
    assert all(s["overhead"] is None or s["overhead"] >= 0 for s in record["stages"])


def test_run_and_repro_produce_identical_tables(project_a: tuple[Path, dict], project_b: Path) -> None:
    a = parquet_tables(project_a[0] / "data")
    b = parquet_tables(project_b / "data")
    assert sorted(a) == sorted(b)
    assert {
        "05_propagate/segments.parquet",
        "05_propagate/frame_labels.parquet",
        "06_compile/replicas.parquet",
    } <= set(a)
    for name in a:
        assert a[name].equals(b[name]), f"{name} differs between espada run and dvc repro"


def test_second_repro_runs_nothing(project_b: Path) -> None:
    assert ran_stages(run_dvc("repro", cwd=project_b).stdout) == []


def test_rho_change_reruns_only_propagate_and_compile(project_b: Path) -> None:
    write_params(project_b / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}})
    assert ran_stages(run_dvc("repro", cwd=project_b).stdout) == ["propagate", "compile"]


def test_dvc_push_and_pull_through_the_local_remote(project_b: Path) -> None:
    run_dvc("push", cwd=project_b)
    assert any((project_b / ".dvc-remote").rglob("*")), "dvc push wrote nothing to .dvc-remote/"
    expected = (project_b / "data" / "05_propagate" / "segments.parquet").read_bytes()
    shutil.rmtree(project_b / "data" / "05_propagate")
    shutil.rmtree(project_b / ".dvc" / "cache")
    run_dvc("pull", cwd=project_b)
    assert (project_b / "data" / "05_propagate" / "segments.parquet").read_bytes() == expected
    assert "up to date" in run_dvc("status", cwd=project_b).stdout


def test_unchanged_rerun_is_all_cache_hits(project_a: tuple[Path, dict]) -> None:
    root, _ = project_a
    record = json.loads(run_cli("run", "--json", cwd=root).stdout)
    assert set(states(record).values()) <= {"Cached", "Skipped"}, states(record)
    assert "up to date" in run_dvc("status", cwd=root).stdout


def test_lineage_walks_back_to_the_sample_and_verifies(project_a: tuple[Path, dict]) -> None:
    root, _ = project_a
    chain = json.loads(run_cli("lineage", "data/06_compile/replicas.parquet", "--json", cwd=root).stdout)[
        "chain"
    ]
    assert [n["stage"] for n in chain] == ["sample", "relations", "seed_labels", "propagate", "compile"]
    prop = chain[3]
    assert prop["params"] == load_params(root / "params.yaml").propagate.model_dump(mode="json")
    assert prop["code"]["code_sha256"] and prop["code"]["git_commit"]
    assert {i["name"] for i in prop["inputs"]} == {"dataset", "seed_labels"}
    assert all(o["sha256"] for n in chain for o in n["outputs"])
    assert "verified" in run_cli("lineage", "data/06_compile", "--verify", cwd=root).stderr
    seg = root / "data" / "04_seed_labels" / "segments.parquet"
    original = seg.read_bytes()
    try:
        pq.write_table(pq.read_table(seg).slice(1), seg)
        bad = run_cli("lineage", "data/06_compile", "--verify", cwd=root, check=False)
        assert bad.returncode == 1
        assert "04_seed_labels/segments.parquet" in bad.stderr.replace("\n", "")
    finally:
        seg.write_bytes(original)


def test_report_is_one_self_contained_page(project_a: tuple[Path, dict], tmp_path: Path) -> None:
    root, record = project_a
    out = tmp_path / "run.html"
    run_cli("report", "--run", record["record"], "--out", str(out), cwd=root)
    page = out.read_text()
    assert page.count("data:image/png;base64,") >= 1
    for stage in ("sample", "relations", "seed_labels", "propagate", "compile"):
        assert f"<td>{stage}</td>" in page
    assert "mean speed-up" in page and "Lineage" in page and "EspadaTimeline.drawEpisodeStrips" in page
    assert "http://" not in page and "https://" not in page


def test_bad_params_are_rejected_before_any_stage(tmp_path: Path) -> None:
    root = make_project(tmp_path / "project")
    write_params(root / "bad.yaml", {**TINY_PARAMS, "propagate": {"rho": 3.0}})
    proc = run_cli("run", "--params", "bad.yaml", cwd=root, check=False)
    assert proc.returncode == 2
    assert "propagate.rho" in proc.stderr
    (root / "typo.yaml").write_text((root / "params.yaml").read_text().replace("snap_window", "snap_windw"))
    proc = run_cli("run", "--params", "typo.yaml", cwd=root, check=False)
    assert proc.returncode == 2 and "propagate.snap_windw" in proc.stderr
    assert not (root / "data").exists(), "no stage may run (nor the data folder appear) with bad params"


def test_a_second_run_on_a_busy_data_folder_refuses(project_a: tuple[Path, dict]) -> None:
    root, _ = project_a
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from flows.publish import data_lock\n"
            "with data_lock(Path(sys.argv[1])):\n    print('held', flush=True); time.sleep(60)",
            str(root / "data"),
        ],
        stdout=subprocess.PIPE,
        text=True,
        start_new_session=True,
        env=project_env(root),
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        proc = run_cli("run", cwd=root, check=False)
        assert proc.returncode == 3
        message = " ".join(proc.stderr.split())
        assert f"pid {holder.pid}" in message and "in use by another espada run" in message
    finally:
        stop_group(holder)


def test_killed_run_publishes_nothing_and_a_rerun_equals_a_clean_run(
    project_a: tuple[Path, dict], project_b: Path
) -> None:
    """SIGKILL `espada run` while propagate is writing; the old outputs stay whole; the rerun equals
    project B's clean `dvc repro` with the same params (B moved to rho 0.1 above)."""
    root, _ = project_a
    data = root / "data"
    before = {d.name: read_manifest(d) for d in data.glob("0*")}
    write_params(root / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}})
    run = subprocess.Popen(
        [ESPADA, "run"],
        cwd=root,
        env=project_env(root),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        building = data / ".tmp" / "05_propagate"
        deadline = time.monotonic() + 240
        while not (list(building.glob("shards/.*")) or list(building.glob("staging-*"))):
            assert run.poll() is None, "the run ended before propagate started writing"
            assert time.monotonic() < deadline, "propagate never started"
            time.sleep(0.01)
        os.killpg(run.pid, signal.SIGKILL)
        run.wait(timeout=30)
    finally:
        stop_group(run)
    for name, manifest in before.items():  # every published folder is still the old, complete one
        now = read_manifest(data / name)
        assert now.sha256 == manifest.sha256 and now.params == manifest.params, f"{name} changed"
        assert not verify(lineage(data / name)), f"{name}: partial or drifted output after the kill"
    record = json.loads(run_cli("run", "--json", cwd=root).stdout)
    assert states(record) == {
        "sample": "Cached",
        "tracks": "Skipped",
        "relations": "Cached",
        "seed_labels": "Cached",
        "propagate": "Completed",
        "compile": "Completed",
    }
    assert record["swept_leftovers"] >= 1
    assert "up to date" in run_dvc("status", cwd=root).stdout
    clean = parquet_tables(project_b / "data")
    again = parquet_tables(data)
    assert sorted(again) == sorted(clean)
    for name, table in clean.items():
        assert again[name].equals(table), f"{name}: the rerun after a kill differs from a clean run"
