"""A user's own dataset as a versioned pipeline (``espada init``): the commands of docs/dvc-project.md.

The G1 subset sits where lerobot keeps it (``HF_LEROBOT_HOME/my-lab/g1_pick_bottle``) and the project
names it by repo id. The project lies outside the checkout, so its ``dvc.yaml`` commands run the
installed ``espada`` and carry each stage's code hash (no ``tasks/`` files to depend on).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from flows.cli import app
from flows.dvc import CODE_OPTION, STAGE_CODE, dvc_yaml
from flows.layout import SOURCE, part_file
from flows.project import write_source
from tasks.params import load_params
from tasks.stages import STAGES
from tests.flows.conftest import DVC, free_port, run_cli, stop_group

REPO_ID = "my-lab/g1_pick_bottle"
DATA = "data/g1_pick_bottle"
GIT = ["git", "-c", "user.email=test@espada", "-c", "user.name=test"]


def dvc(*args: str, cwd: Path, check: bool = True, timeout: float = 900) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    proc = subprocess.run([DVC, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"dvc {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


def git(*args: str, cwd: Path) -> str:
    return subprocess.run([*GIT, *args], cwd=cwd, capture_output=True, text=True, check=True).stdout


def ran_stages(repro_output: str) -> list[str]:
    return [ln.split("'")[1] for ln in repro_output.splitlines() if ln.startswith("Running stage '")]


@pytest.fixture
def home(tmp_path: Path, g1_root: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An ``HF_LEROBOT_HOME`` holding the G1 subset under its repo id (for espada and dvc alike)."""
    home = tmp_path / "lerobot-home"
    shutil.copytree(g1_root, home / REPO_ID)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    return home


# -- espada init and the generated dvc.yaml (fast) --------------------------------------------------------
def test_init_makes_a_project_whose_dvc_yaml_names_the_dataset_by_identity(
    tmp_path: Path, home: Path
) -> None:
    project = tmp_path / "proj"
    run_cli("init", REPO_ID, str(project), "--episodes", "1,2", cwd=tmp_path)
    assert (project / ".git").is_dir() and (project / ".dvc" / "config").is_file()
    params = load_params(project / "params.yaml")
    assert params.dataset.repo_id == REPO_ID and params.dataset.episodes == "1,2"
    assert params.compile.factors == {"precision": 2, "casual": 4}  # every section written out
    doc = yaml.safe_load((project / "dvc.yaml").read_text())
    assert doc == dvc_yaml(params, project=project)
    stages = doc["stages"]
    assert list(stages) == ["source", "seed_labels", "propagate", "compile", "metrics"]
    assert stages["source"]["outs"] == [f"{DATA}/{SOURCE}"] and "always_changed" not in stages["source"]
    assert "deps" not in stages["source"] and stages["source"]["params"] == ["dataset"]
    prop = stages["propagate"]
    # the dataset is named by repo id (resolved on each machine), its identity by the parts read
    assert "--dataset ${dataset.repo_id}" in prop["cmd"] and "--episodes ${dataset.episodes}" in prop["cmd"]
    assert prop["deps"] == [
        f"{DATA}/{SOURCE}/meta.sha256",
        f"{DATA}/{SOURCE}/data.sha256",
        f"{DATA}/04_seed_labels",
    ]
    assert f"{DATA}/{SOURCE}/videos.sha256" in stages["compile"]["deps"]
    assert " --episodes 1 " in stages["seed_labels"]["cmd"], (
        "the subset's seed episode, as espada run takes it"
    )
    # outside the checkout: no source files as deps, the installed code's hash in the command
    assert not any(d.startswith("tasks/") for s in stages.values() for d in s.get("deps", []))
    assert f"{CODE_OPTION} {STAGES['propagate'].code_sha256}" in prop["cmd"]
    assert stages["metrics"]["metrics"] == [f"{DATA}/metrics.json"]


def test_init_inside_an_existing_project_keeps_its_params(tmp_path: Path, home: Path) -> None:
    project = tmp_path / "proj"
    project.mkdir()
    (project / "params.yaml").write_text("propagate:\n  rho: 0.1\n")
    run_cli("init", REPO_ID, str(project), cwd=tmp_path)
    params = load_params(project / "params.yaml")
    assert (
        params.propagate.rho == 0.1 and params.dataset.repo_id == REPO_ID and params.dataset.episodes is None
    )
    run_cli("init", str(home / REPO_ID), str(project), cwd=tmp_path)  # now by path: repo_id goes
    again = load_params(project / "params.yaml")
    assert again.dataset.repo_id is None and Path(str(again.dataset.path)) == home / REPO_ID


def test_init_refuses_a_missing_dataset_and_a_revision_on_a_folder(tmp_path: Path, home: Path) -> None:
    proc = run_cli("init", str(tmp_path / "nowhere"), str(tmp_path / "p"), cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "no such dataset folder" in proc.stderr, proc.stderr
    proc = run_cli(
        "init", str(home / REPO_ID), str(tmp_path / "p"), "--revision", "v1", cwd=tmp_path, check=False
    )
    assert proc.returncode == 2 and "only a hub repo id has revisions" in proc.stderr, proc.stderr
    assert not (tmp_path / "p" / "params.yaml").exists(), "nothing is written before a refusal"


def test_the_identity_changes_only_for_the_part_that_changed(tmp_path: Path, home: Path) -> None:
    params = load_params(None)
    root = home / REPO_ID
    out = tmp_path / SOURCE
    assert write_source(out, root, {}, params, None)
    before = {p.name: p.read_text() for p in out.iterdir()}
    assert not write_source(out, root, {}, params, None), "unchanged content is not rewritten"
    parquet = next((root / "data").rglob("*.parquet"))
    parquet.write_bytes(parquet.read_bytes() + b"\0")
    assert write_source(out, root, {}, params, None)
    after = {p.name: p.read_text() for p in out.iterdir()}
    changed = sorted(k for k in before if before[k] != after[k])
    assert changed == [part_file("data")]


def test_the_source_stage_is_clean_when_untouched_and_reruns_when_the_dataset_changes(
    tmp_path: Path, home: Path
) -> None:
    """``dvc status`` names the source stage only when what identifies the dataset changed: params.yaml's
    dataset section, and for a dataset named by path its folder (never "always changed")."""
    by_id = make_g1_project(tmp_path / "by-id", tmp_path)
    assert ran_stages(dvc("repro", "source", cwd=by_id).stdout) == ["source"]
    assert json.loads(dvc("status", "source", "--json", cwd=by_id).stdout) == {}
    assert ran_stages(dvc("repro", "source", cwd=by_id).stdout) == []
    params = yaml.safe_load((by_id / "params.yaml").read_text())
    params["dataset"]["episodes"] = "1"
    (by_id / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    assert "source" in json.loads(dvc("status", "source", "--json", cwd=by_id).stdout)
    assert ran_stages(dvc("repro", "source", cwd=by_id).stdout) == ["source"]

    copy = tmp_path / "datasets" / "g1"
    shutil.copytree(home / REPO_ID, copy)
    by_path = tmp_path / "by-path"
    run_cli("init", str(copy), str(by_path), "--episodes", "1,2", cwd=tmp_path)
    doc = yaml.safe_load((by_path / "dvc.yaml").read_text())
    assert doc["stages"]["source"]["deps"] == ["${dataset.path}"]
    ident = by_path / "data" / "g1" / SOURCE
    assert ran_stages(dvc("repro", "source", cwd=by_path).stdout) == ["source"]
    assert json.loads(dvc("status", "source", "--json", cwd=by_path).stdout) == {}
    before = (ident / part_file("data")).read_text()
    parquet = next((copy / "data").rglob("*.parquet"))
    parquet.write_bytes(parquet.read_bytes() + b"\0")
    assert "source" in json.loads(dvc("status", "source", "--json", cwd=by_path).stdout)
    assert ran_stages(dvc("repro", "source", cwd=by_path).stdout) == ["source"]
    assert (ident / part_file("data")).read_text() != before, "the edited part has a new hash"
    assert (ident / part_file("meta")).is_file()


def test_metrics_are_not_recomputed_from_the_same_stage_folders(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``write_metrics`` with a memo (what a no-op ``espada run`` passes) skips the computation only while
    the stage manifests and the files it wrote are what they were."""
    import flows.project as project

    data, memo = tmp_path / "data", tmp_path / ".espada-cache" / project.METRICS_MEMO
    first = project.write_metrics(data, None, memo)
    calls: list[Path] = []
    real = project.stage_metrics

    def counted(d: Path, ds: Path | None) -> dict:
        calls.append(d)
        return real(d, ds)

    monkeypatch.setattr(project, "stage_metrics", counted)
    assert project.write_metrics(data, None, memo) == first and calls == [], "recomputed unchanged metrics"
    (data / project.METRICS).write_text('{"edited": 1}\n')  # an edited output file
    project.write_metrics(data, None, memo)
    assert len(calls) == 1 and json.loads((data / project.METRICS).read_text()) == first
    manifest = data / STAGES["compile"].folder / "manifest.json"
    manifest.parent.mkdir(parents=True)
    manifest.write_text('{"stage": "compile"}')  # another stage output
    project.write_metrics(data, None, memo)
    assert len(calls) == 2
    project.write_metrics(data, None, None)
    assert len(calls) == 3, "without a memo the metrics are always computed"


def test_a_command_generated_for_other_code_refuses_to_run(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        ["stage", "propagate", "--dataset", str(tmp_path), "--seed-labels", str(tmp_path), "--out",
         str(tmp_path / "out"), CODE_OPTION, "0" * 64],
    )  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "generated for other code of stage 'propagate'" in res.output and "espada dvc-yaml" in res.output
    assert not (tmp_path / "out").exists()


def test_the_sample_pipeline_outside_the_checkout_depends_on_no_source_file(tmp_path: Path) -> None:
    """``espada dvc-yaml --project P`` then ``espada run --project P`` outside the checkout: dvc.yaml no
    longer names ``tasks/*.py`` files the project does not have (DVC failed on ``tasks/__init__.py``)."""
    doc = dvc_yaml(load_params(None), project=tmp_path)
    for name, stage in doc["stages"].items():
        assert not any(d.startswith(("tasks/", "flows/")) for d in stage.get("deps", [])), name
        if name in STAGES:
            assert stage["cmd"].endswith(f"{CODE_OPTION} {STAGES[name].code_sha256}")
    inside = dvc_yaml(load_params(None), project=Path(__file__).resolve().parents[2])
    assert "tasks/propagate/stage.py" in inside["stages"]["propagate"]["deps"]
    assert {STAGE_CODE: ["propagate"]} in inside["stages"]["propagate"]["params"]
    assert not any(STAGE_CODE in str(p) for s in doc["stages"].values() for p in s.get("params", []))


# -- the pipeline on the G1 subset as a project (slow) --------------------------------------------------
def make_g1_project(project: Path, cwd: Path) -> Path:
    run_cli("init", REPO_ID, str(project), "--episodes", "1,2", cwd=cwd)
    return project


@pytest.mark.slow
def test_g1_project_run_repro_params_edit_experiment_seed_and_lineage(
    tmp_path: Path, home: Path, prefect_server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    project = make_g1_project(tmp_path / "proj", tmp_path)
    record = json.loads(run_cli("run", "--json", cwd=project, timeout=900).stdout)
    assert record["dvc"]["recorded"], record["dvc"]
    assert record["episodes"] == [1, 2] and record["origin"]["repo_id"] == REPO_ID
    lock = yaml.safe_load((project / "dvc.lock").read_text())
    assert set(lock["stages"]) == {"source", "seed_labels", "propagate", "compile", "metrics"}
    metrics = json.loads((project / DATA / "metrics.json").read_text())
    assert metrics["compile"]["K_prime"] >= 1 and metrics["compile"]["mean_speedup"] > 1
    assert 0 < metrics["propagate"]["precision_fraction"] < 1 and metrics["propagate"]["frames"] > 0
    assert "frame_accuracy" not in metrics["propagate"], "the G1 subset has no ground-truth phases"
    git("add", "-A", cwd=project)
    git("commit", "-qm", "pipeline on the G1 subset", cwd=project)
    assert git("status", "--porcelain", cwd=project) == "", (
        "a run leaves nothing untracked or ignored wrongly"
    )

    # dvc repro right after: nothing to do, and dvc status is clean (no "always changed" stage)
    repro = dvc("repro", cwd=project).stdout
    assert ran_stages(repro) == [], repro
    assert json.loads(dvc("status", "--json", cwd=project).stdout) == {}
    assert git("status", "--porcelain", cwd=project) == "", "dvc repro changed a tracked file"

    # a params edit re-runs only what depends on it
    params = yaml.safe_load((project / "params.yaml").read_text())
    params["propagate"]["snap_window"] = 8
    (project / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    repro = dvc("repro", cwd=project).stdout
    assert ran_stages(repro) == ["propagate", "compile", "metrics"], repro
    git("commit", "-qam", "snap_window 8", cwd=project)

    # an experiment: DVC's own table shows the new speed-up and K' beside the old
    dvc("exp", "run", "-S", "compile.factors.casual=3", cwd=project)
    shown = json.loads(dvc("exp", "show", "--json", cwd=project).stdout)
    figures = []
    for commit in shown:
        for exp in [commit, *(e for e in commit.get("experiments") or [] for e in e.get("revs") or [])]:
            data = (exp.get("data") or {}).get("metrics", {}).get(f"{DATA}/metrics.json", {}).get("data")
            if data:
                figures.append((data["compile"]["mean_speedup"], data["compile"]["K_prime"]))
    assert len(set(figures)) >= 2, f"dvc exp show has no two speed-ups to compare: {figures}"
    diff = json.loads(dvc("metrics", "diff", "--json", cwd=project).stdout)
    assert "compile.mean_speedup" in diff[f"{DATA}/metrics.json"], diff
    plots = dvc("plots", "diff", "--json", cwd=project).stdout
    assert "speedup" in plots and "dtw_cost_per_frame" in plots
    git("reset", "-q", "--hard", cwd=project)
    dvc("checkout", "-q", cwd=project)

    # a person's seed (what the studio saves) is an input: dvc status shows it, dvc repro compiles from it
    from flows.studio.bodies import LabelsBody
    from flows.studio.model import Studio
    from flows.studio.sources import StudioPaths

    studio = Studio(StudioPaths.make(home / REPO_ID, None, project / DATA, project), score_on_start=False)
    n = studio.lengths[1]
    thirds = [(0, n // 3, "casual"), (n // 3, 2 * n // 3, "precision"), (2 * n // 3, n, "casual")]
    body = {"mode": "seed", "segments": [{"start": a, "end": b, "label": c} for a, b, c in thirds]}
    saved = studio.save_labels(1, LabelsBody.model_validate(body))  # checked as the route checks it
    assert saved["dvc_yaml"] == "updated", (project / "dvc.yaml").read_text()
    status = dvc("status", "--json", cwd=project).stdout
    assert "seed_labels" in json.loads(status), status
    repro = dvc("repro", cwd=project).stdout
    assert ran_stages(repro) == ["seed_labels", "propagate", "compile", "metrics"], repro
    from tasks.schemas import read_table

    seg = read_table(project / DATA / "05_propagate" / "segments.parquet", "segments").to_pylist()
    assert [(r["start"], r["end"], r["label"]) for r in seg if r["episode_index"] == 1] == thirds
    git("add", "-A", cwd=project)
    assert f"{DATA}/labels/seed/segments.parquet" in git("diff", "--cached", "--name-only", cwd=project)
    git("commit", "-qm", "my seed", cwd=project)

    # the audit: from the compiled dataset back to the commit, the lock entry, the source and the seed
    audit = json.loads(run_cli("lineage", f"{DATA}/06_compile/compile.json", "--json", cwd=project).stdout)
    assert (
        audit["dvc"]["stage"] == "compile"
        and audit["dvc"]["commit"] == git("rev-parse", "HEAD", cwd=project).strip()
    )
    assert audit["dvc"]["lock"]["outs"][0]["path"] == f"{DATA}/06_compile"
    assert audit["source"]["repo_id"] == REPO_ID
    kinds = [n["stage"] for n in audit["chain"]]
    assert "labels" in kinds and kinds[-1] == "compile"
    verified = run_cli("lineage", f"{DATA}/06_compile", "--verify", cwd=project)
    assert "every hash, row count and recorded field matches" in verified.stdout + verified.stderr

    # the same audit from the card espada push writes, and from a published copy of the compiled dataset
    from flows.push import plan_push

    compiled = project / DATA / "06_compile"
    plan = plan_push(compiled, "my-lab/g1_pick_bottle_espada", "mit")
    copy = tmp_path / "hub" / "g1_pick_bottle_espada"
    for rel in plan["files"]:
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(compiled / rel, copy / rel)
    (copy / "README.md").write_text(plan["card"])
    for start in (copy / "README.md", copy):
        doc = json.loads(run_cli("lineage", str(start), "--json", cwd=project).stdout)
        assert doc["start"]["folder"] == str(compiled.resolve()), doc["start"]
        assert (doc["dvc"], doc["source"], doc["chain"]) == (audit["dvc"], audit["source"], audit["chain"])


# -- the teammate round trip over an S3 API server (slow) ----------------------------------------------------
@contextlib.contextmanager
def s3_server(tmp_path: Path) -> Iterator[str]:
    """moto's S3 server on a free 127.0.0.1 port, stopped by its process group at the end."""
    port = free_port()
    log = (tmp_path / "moto.log").open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(url, timeout=2).read()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError((tmp_path / "moto.log").read_text()[-2000:]) from None
                time.sleep(0.3)
        yield url
    finally:
        stop_group(proc)
        log.close()


@pytest.mark.slow
def test_teammate_round_trip_over_s3(
    tmp_path: Path, home: Path, prefect_server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    for key, value in {
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
    }.items():
        monkeypatch.setenv(key, value)
    with s3_server(tmp_path) as url:
        import boto3

        boto3.client("s3", endpoint_url=url).create_bucket(Bucket="lab")
        alice = make_g1_project(tmp_path / "alice", tmp_path)
        dvc("remote", "add", "-d", "lab", "s3://lab/espada", cwd=alice)
        dvc("remote", "modify", "lab", "endpointurl", url, cwd=alice)
        run_cli("run", cwd=alice, timeout=900)
        git("add", "-A", cwd=alice)
        git("commit", "-qm", "G1 pipeline", cwd=alice)
        dvc("push", cwd=alice)
        listed = boto3.client("s3", endpoint_url=url).list_objects_v2(Bucket="lab")
        assert listed.get("KeyCount", 0) > 0, "nothing reached the S3 server"

        # Bob: another machine, his own copy of the dataset under the same repo id
        bob_home = tmp_path / "bob-home"
        shutil.copytree(home / REPO_ID, bob_home / REPO_ID)
        monkeypatch.setenv("HF_LEROBOT_HOME", str(bob_home))
        bob = tmp_path / "bob"
        subprocess.run(["git", "clone", "-q", str(alice), str(bob)], check=True)
        dvc("pull", cwd=bob)
        record = json.loads(run_cli("run", "--json", cwd=bob, env={"PREFECT_API_URL": ""}).stdout)
        states = {s["stage"]: s["state"] for s in record["stages"]}
        assert set(states.values()) <= {"Cached", "Skipped"}, states
        assert record["dvc"]["recorded"], record["dvc"]
        repro = dvc("repro", cwd=bob).stdout
        assert ran_stages(repro) == [], repro
        assert (bob / "dvc.lock").read_bytes() == (alice / "dvc.lock").read_bytes()
        assert git("status", "--porcelain", cwd=bob) == ""
        # the audit fetches what it lacks from the remote: Bob deletes an upstream folder
        shutil.rmtree(bob / DATA / "05_propagate")
        verified = run_cli("lineage", f"{DATA}/06_compile", "--verify", cwd=bob)
        assert "fetched from the DVC remote" in verified.stdout + verified.stderr
        assert "every hash, row count and recorded field matches" in verified.stdout + verified.stderr
