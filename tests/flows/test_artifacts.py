"""Scheduled runs explain themselves in the Prefect UI: the artifacts a run leaves on the server equal
its stage manifests, and a plain `espada stage` (no Prefect run) sends none."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flows.artifacts import episode_table, publish_stage, run_key
from tasks.manifest import read_manifest
from tests.flows.conftest import api

pytestmark = pytest.mark.slow


def artifacts(url: str, flow_run_id: str) -> list[dict]:
    found = api(
        url, "/artifacts/filter", {"artifacts": {"flow_run_id": {"any_": [flow_run_id]}}, "limit": 200}
    )
    assert isinstance(found, list)
    return found


def test_a_run_leaves_artifacts_that_match_its_manifests(
    prefect_server: str, project_a: tuple[Path, dict]
) -> None:
    root, record = project_a
    found = artifacts(prefect_server, record["run_id"])
    by_key: dict[str, list[dict]] = {}
    for a in found:
        by_key.setdefault(a["key"], []).append(a)
    data = root / "data"
    for stage in ("sample", "relations", "seed_labels", "propagate", "compile"):
        assert f"espada-{stage.replace('_', '-')}" in by_key, sorted(by_key)
        link = by_key[f"espada-{stage.replace('_', '-')}-output"][0]
        man = read_manifest(data / next(p.name for p in data.glob(f"0*_{stage}")))
        assert man.sha256[:12] in link["data"]
    prop = read_manifest(data / "05_propagate")
    md = by_key["espada-propagate"][0]["data"]
    assert (
        f"{prop.metrics['precision_fraction']:.3f}" in md and f"episodes **{prop.metrics['episodes']}**" in md
    )
    table = json.loads(by_key["espada-propagate-episodes"][0]["data"])
    assert table == episode_table(data / "05_propagate") and len(table) == prop.metrics["episodes"]
    costs = [r["dtw_cost"] for r in table if r["dtw_cost"] is not None]
    assert costs == sorted(costs, reverse=True), "worst-aligned first"
    comp = read_manifest(data / "06_compile")
    cmd = by_key["espada-compile"][0]["data"]
    assert (
        f"**{comp.metrics['replicas']}** replicas" in cmd and f"K' = {comp.metrics['chunk_horizon']}" in cmd
    )
    summary = by_key[run_key(record)][0]["data"]
    assert f"K' = {comp.metrics['chunk_horizon']}" in summary and "| propagate | Completed |" in summary
    for stage in ("sample", "propagate", "compile"):  # the stages that loop over episodes
        assert any(k.startswith(f"espada-{stage}") and k.endswith("-progress") for k in by_key), sorted(
            by_key
        )


def test_outside_a_prefect_run_nothing_is_sent(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import prefect.artifacts

    sent: list[str] = []
    monkeypatch.setattr(prefect.artifacts, "create_markdown_artifact", lambda **kw: sent.append("md"))
    publish_stage("propagate", {"metrics": {}, "outputs": []}, "Completed", str(tmp_path))
    assert sent == []


def test_run_summaries_of_two_projects_keep_apart() -> None:
    a = {"project": "/home/ana/pick", "data": "/home/ana/pick/data"}
    b = {"project": "/home/ben/stack", "data": "/home/ben/stack/data"}
    mine = {"project": "/home/ana/pick", "data": "/home/ana/pick/data/g1_pick_bottle"}
    assert run_key(a) == "espada-run-pick-data" and run_key(b) == "espada-run-stack-data"
    assert run_key(mine) == "espada-run-pick-data-g1-pick-bottle"
    assert run_key({"data": "/elsewhere/out"}) == "espada-run-elsewhere-out"


def test_an_artifact_that_cannot_be_written_never_fails_a_stage(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import prefect.artifacts

    import flows.artifacts as artifacts

    def down(**_: object) -> None:
        raise ConnectionError("the Prefect API is gone")

    monkeypatch.setattr(artifacts, "_in_a_run", lambda: True)
    monkeypatch.setattr(prefect.artifacts, "create_markdown_artifact", down)
    with caplog.at_level("WARNING", logger=artifacts.log.name):
        publish_stage("compile", {"metrics": {}, "outputs": []}, "Completed", str(tmp_path))  # no raise
    assert "could not publish the compile summary artifact: the Prefect API is gone" in caplog.text
