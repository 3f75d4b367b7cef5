"""End to end: `espada run` against `dvc repro` on the tiny sample, in temporary git copies of the project."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tasks.manifest import read_manifest
from tasks.params import load_params
from tests.flows.conftest import (
    ESPADA,
    TINY_PARAMS,
    copy_project,
    make_project,
    project_env,
    run_cli,
    run_dvc,
    stop_group,
    write_params,
)

pytestmark = pytest.mark.slow


def stage_folders(data: Path) -> dict[str, bytes]:
    """Every file of every stage output folder (manifests included), by path under the data folder."""
    return {
        str(p.relative_to(data)): p.read_bytes()
        for d in sorted(data.glob("0*"))
        for p in sorted(d.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def project_b(tmp_path_factory: pytest.TempPathFactory, project_a: tuple[Path, dict]) -> Path:
    """A copy of project A's code after one `dvc repro` from scratch (read only: see ``project_b_copy``)."""
    root = make_project(tmp_path_factory.mktemp("b") / "project", source=project_a[0])
    run_dvc("repro", cwd=root)
    return root


@pytest.fixture
def project_b_copy(tmp_path: Path, project_b: Path) -> Path:
    """A copy of project B (code, outputs, dvc.lock, DVC cache) for one test to change."""
    return copy_project(project_b, tmp_path / "project")


def ran_stages(dvc_output: str) -> list[str]:
    return [line.split("'")[1] for line in dvc_output.splitlines() if line.startswith("Running stage")]


def states(record: dict) -> dict[str, str]:
    return {s["stage"]: s["state"] for s in record["stages"]}


def test_run_records_its_outputs_with_dvc(project_a_copy: tuple[Path, dict]) -> None:
    root, record = project_a_copy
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


def test_propagate_and_compile_fan_out_over_shards(project_a: tuple[Path, dict]) -> None:
    _, record = project_a
    for stage in ("propagate", "compile"):
        found = next(s for s in record["stages"] if s["stage"] == stage)
        names = [t["name"] for t in found["tasks"]]
        assert names == [f"{stage}-shard[0]", f"{stage}-shard[1]", f"{stage}-merge"]
    assert all(s["overhead"] is None or s["overhead"] >= 0 for s in record["stages"])


def test_run_and_repro_produce_byte_identical_outputs_and_locks(
    project_a: tuple[Path, dict], project_b: Path
) -> None:
    """Two projects at different paths, one through the Prefect flow (propagate and compile sharded), one through
    `dvc repro` (unsharded stage commands): every output file, manifests included, and dvc.lock agree."""
    a = stage_folders(project_a[0] / "data")
    b = stage_folders(project_b / "data")
    assert sorted(a) == sorted(b)
    assert {"05_propagate/manifest.json", "06_compile/replicas.parquet", "01_sample/meta/stats.json"} <= set(
        a
    )
    for name in a:
        assert a[name] == b[name], f"{name} differs between espada run and dvc repro"
    assert (project_a[0] / "dvc.lock").read_bytes() == (project_b / "dvc.lock").read_bytes()


def test_second_repro_runs_nothing(project_b_copy: Path) -> None:
    assert ran_stages(run_dvc("repro", cwd=project_b_copy).stdout) == []


def test_rho_change_reruns_only_propagate_and_compile(project_b_copy: Path) -> None:
    write_params(project_b_copy / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}})
    assert ran_stages(run_dvc("repro", cwd=project_b_copy).stdout) == ["propagate", "compile", "metrics"]


def test_dvc_exp_run_sets_a_parameter_the_dvc_way(project_b_copy: Path) -> None:
    """`dvc exp run -S propagate.rho=0.15` (DVC's own override convention, as the README documents):
    only propagate and compile rerun, the manifest records the value, the experiment is listed."""
    proc = run_dvc("exp", "run", "-S", "propagate.rho=0.15", cwd=project_b_copy)
    assert ran_stages(proc.stdout) == ["propagate", "compile", "metrics"]
    assert read_manifest(project_b_copy / "data" / "05_propagate").params["propagate"]["rho"] == 0.15
    assert load_params(project_b_copy / "params.yaml").propagate.rho == 0.15
    shown = json.loads(run_dvc("exp", "show", "--json", cwd=project_b_copy).stdout)
    assert "0.15" in json.dumps(shown), "dvc exp show does not list the experiment's rho"


def test_unchanged_rerun_starts_no_server_and_runs_nothing(project_a_copy: tuple[Path, dict]) -> None:
    root, _ = project_a_copy
    records = root / "data" / ".runs"
    before = sorted(p.name for p in records.rglob("*.json") if p.parent != records)
    # -X importtime lists every module the process imports: the no-op path needs no torch or transformers
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", ESPADA, "run", "--json"],
        cwd=root,
        env=project_env(root, {"PREFECT_API_URL": ""}),
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    record = json.loads(proc.stdout)
    assert set(states(record).values()) <= {"Cached", "Skipped"}, states(record)
    assert record["timing"]["prefect_startup"] is None and "no Prefect server" in proc.stderr
    imported = {
        line.split("|")[-1].strip().split(".")[0]
        for line in proc.stderr.splitlines()
        if "import time:" in line
    }
    assert "prefect" not in imported and not {"torch", "transformers", "lerobot"} & imported
    assert record["dvc"]["recorded"] is True
    after = sorted(p.name for p in records.rglob("*.json") if p.parent != records)
    assert after == before, "no stage ran, so no stage run record was written"
    assert "up to date" in run_dvc("status", cwd=root).stdout


def test_a_scheduled_style_run_against_a_server_still_records_a_flow_run(
    project_a_copy: tuple[Path, dict],
) -> None:
    root, _ = project_a_copy
    record = json.loads(run_cli("run", "--json", cwd=root).stdout)  # PREFECT_API_URL: the session server
    assert set(states(record).values()) <= {"Cached", "Skipped"}
    assert not record["run_id"].startswith("local-"), "a flow run was recorded on the server"


def test_lineage_walks_back_to_the_sample_and_verifies(project_a: tuple[Path, dict]) -> None:
    root, _ = project_a
    chain = json.loads(run_cli("lineage", "data/06_compile/replicas.parquet", "--json", cwd=root).stdout)[
        "chain"
    ]
    assert [n["stage"] for n in chain] == ["sample", "relations", "seed_labels", "propagate", "compile"]
    prop = chain[3]
    params = load_params(root / "params.yaml")
    assert prop["params"] == {
        "propagate": params.propagate.model_dump(mode="json"),
        "gripper": params.gripper.model_dump(mode="json"),
    }
    assert prop["code"] and prop["run"]["git_commit"] and prop["run"]["host"]
    # relations: optional, read for boundary_events: [relation] (its r_t crossings)
    assert {i["name"] for i in prop["inputs"]} == {"dataset", "seed_labels", "relations"}
    assert {i["path"] for i in prop["inputs"]} == {
        "data/01_sample",
        "data/04_seed_labels",
        "data/03_relations",
    }
    assert all(o["sha256"] for n in chain for o in n["outputs"])
    assert "verified" in run_cli("lineage", "data/06_compile", "--verify", cwd=root).stderr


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
    assert "propagate.rho" in proc.stderr and "Traceback" not in proc.stderr
    (root / "typo.yaml").write_text((root / "params.yaml").read_text().replace("snap_window", "snap_windw"))
    proc = run_cli("run", "--params", "typo.yaml", cwd=root, check=False)
    assert proc.returncode == 2 and "propagate.snap_windw" in proc.stderr
    proc = run_cli("run", "--propagate.rho=true", cwd=root, check=False)
    assert proc.returncode == 2 and "propagate.rho" in proc.stderr
    assert not (root / "data").exists(), "no stage may run (nor the data folder appear) with bad params"


def test_a_second_run_on_a_busy_data_folder_refuses(project_a_copy: tuple[Path, dict]) -> None:
    root, _ = project_a_copy
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pathlib import Path; from tasks.locks import data_lock\n"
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


def test_dvc_push_and_pull_through_the_default_remote(project_b_copy: Path) -> None:
    run_dvc("push", cwd=project_b_copy)
    remote = project_b_copy.parent / "espada-dvc-remote"
    assert any(remote.rglob("*")), f"dvc push wrote nothing to {remote} (beside the repository)"
    assert not (project_b_copy / ".dvc-remote").exists()
    expected = (project_b_copy / "data" / "05_propagate" / "segments.parquet").read_bytes()
    shutil.rmtree(project_b_copy / "data" / "05_propagate")
    shutil.rmtree(project_b_copy / ".dvc" / "cache")
    run_dvc("pull", cwd=project_b_copy)
    assert (project_b_copy / "data" / "05_propagate" / "segments.parquet").read_bytes() == expected
    assert "up to date" in run_dvc("status", cwd=project_b_copy).stdout


def test_parameter_overrides_are_validated_and_recorded(
    project_a_copy: tuple[Path, dict], tmp_path: Path
) -> None:
    root, _ = project_a_copy
    data = tmp_path / "override"
    run_cli("run", "--data", str(data), "--propagate.rho=0.1", "--compile.factors.casual=3", cwd=root)
    man = json.loads((data / "05_propagate" / "manifest.json").read_text())
    assert man["params"]["propagate"]["rho"] == 0.1
    compiled = json.loads((data / "06_compile" / "compile.json").read_text())
    assert compiled["factors"] == {"precision": 2, "casual": 3}
    assert pq.read_metadata(data / "06_compile" / "replicas.parquet").num_rows > 0
