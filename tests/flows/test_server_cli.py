"""``espada server start|status|stop`` and a flow that reports to that server instead of starting one."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path

import pytest

from flows.server_cli import pid_alive, running_server_url
from tests.flows.conftest import project_env, run_cli

pytestmark = pytest.mark.slow


def flow_runs(url: str) -> list[dict[str, object]]:
    req = urllib.request.Request(
        f"{url}/flow_runs/filter", data=b"{}", headers={"Content-Type": "application/json"}, method="POST"
    )
    with urllib.request.urlopen(req, timeout=30) as response:
        runs: list[dict[str, object]] = json.loads(response.read())
    return runs


def test_server_start_status_reuse_stop(
    tmp_path: Path, g1_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("PREFECT_HOME", raising=False)  # the project-local .prefect/ under tmp_path
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    env = project_env(tmp_path, {"PREFECT_API_URL": ""})
    status = run_cli("server", "status", "--json", cwd=tmp_path, env=env, check=False)
    assert status.returncode == 1 and json.loads(status.stdout)["running"] is False
    run_cli("server", "start", cwd=tmp_path, env=env, timeout=400)
    try:
        state = json.loads(run_cli("server", "status", "--json", cwd=tmp_path, env=env).stdout)
        assert state["running"] and state["url"].startswith("http://127.0.0.1:") and pid_alive(state["pid"])
        assert running_server_url(tmp_path) == state["url"]
        again = run_cli("server", "start", cwd=tmp_path, env=env)
        assert "already running" in again.stderr

        proc = run_cli(
            "flow", "seed_labels", "--dataset", str(g1_root), "--out", str(tmp_path / "seed"),
            cwd=tmp_path, env=env, timeout=400,
        )  # fmt: skip
        assert (tmp_path / "seed" / "segments.parquet").is_file()
        assert f"reusing the project's Prefect server at {state['url']}" in proc.stderr
        assert "temporary server" not in proc.stderr.lower()
        runs = flow_runs(state["url"])
        assert any(r["state_type"] == "COMPLETED" for r in runs), runs
    finally:
        stopped = run_cli("server", "stop", cwd=tmp_path, env=env)
    assert "stopped" in stopped.stderr
    assert not (tmp_path / ".prefect" / "espada-server.json").exists()
    assert running_server_url(tmp_path) is None
    status = run_cli("server", "status", cwd=tmp_path, env=env, check=False)
    assert status.returncode == 1
    assert not pid_alive(state["pid"]), "the server process outlived espada server stop"
