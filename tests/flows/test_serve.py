"""`espada serve`: a scheduled deployment on a real Prefect server runs the pipeline to completion."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from flows.lineage import lineage
from tests.flows.conftest import ESPADA, TINY_PARAMS, VENV_BIN, api, run_cli, stop_group, write_params

pytestmark = pytest.mark.slow


def completed_runs(url: str, deployment: str) -> list[dict]:
    body = {
        "flow_runs": {"state": {"type": {"any_": ["COMPLETED", "FAILED", "CRASHED"]}}},
        "deployments": {"name": {"any_": [deployment]}},
    }
    runs = api(url, "/flow_runs/filter", body)
    assert isinstance(runs, list)
    return runs


def test_serve_runs_the_pipeline_on_its_schedule(
    prefect_server: str, user_dataset: Path, tmp_path: Path
) -> None:
    write_params(tmp_path / "params.yaml", TINY_PARAMS)
    name = f"test-{os.getpid()}"
    env = dict(
        os.environ,
        PREFECT_API_URL=prefect_server,
        PREFECT_RUNNER_POLL_FREQUENCY="2",
        PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}",
    )
    log = open(tmp_path / "serve.log", "wb")  # noqa: SIM115
    serve = subprocess.Popen(
        [
            ESPADA,
            "serve",
            "--interval",
            "10",
            "--name",
            name,
            "--dataset",
            str(user_dataset),
            "--data",
            str(tmp_path / "data"),
            "--params",
            str(tmp_path / "params.yaml"),
            "--project",
            str(tmp_path),
        ],
        cwd=tmp_path,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 300
        runs: list[dict] = []
        while not runs:
            assert serve.poll() is None, (
                f"espada serve exited: {(tmp_path / 'serve.log').read_text()[-3000:]}"
            )
            assert time.monotonic() < deadline, "no scheduled run finished within 300 s"
            time.sleep(2)
            runs = completed_runs(prefect_server, name)
    finally:
        stop_group(serve)
        log.close()
    assert runs[0]["state"]["type"] == "COMPLETED", (tmp_path / "serve.log").read_text()[-3000:]
    assert runs[0]["deployment_id"] is not None
    # The scheduled run went through the whole pipeline on a user dataset (no simulator ground truth).
    record = json.loads(sorted((tmp_path / "data" / ".runs").glob("*.json"))[0].read_text())
    assert record["run_id"] == runs[0]["id"]
    assert {s["stage"]: s["state"] for s in record["stages"]} == {
        "sample": "Skipped",
        "tracks": "Skipped",
        "relations": "Skipped",
        "seed_labels": "Completed",
        "propagate": "Completed",
        "compile": "Completed",
    }
    assert record["dvc"]["recorded"] is False
    chain = lineage(tmp_path / "data" / "06_compile")
    assert chain[0].stage == "raw" and chain[0].path == user_dataset.resolve()
    assert [n.stage for n in chain[1:]] == ["seed_labels", "propagate", "compile"]


def test_serve_needs_a_server_and_one_schedule(tmp_path: Path) -> None:
    env = {"PREFECT_API_URL": ""}
    proc = run_cli("serve", "--interval", "60", cwd=tmp_path, check=False, env=env)
    assert proc.returncode == 2 and "prefect server start --host 127.0.0.1" in proc.stderr
    proc = run_cli("serve", "--interval", "60", "--cron", "0 3 * * *", cwd=tmp_path, check=False)
    assert proc.returncode == 2 and "exactly one of --cron" in proc.stderr
