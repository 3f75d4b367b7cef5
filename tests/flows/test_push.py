"""`espada push`: a compiled dataset goes to the hub through lerobot's own push_to_hub, with a card that
states its source, factors, K' and lineage hash. Only the network calls are replaced."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import huggingface_hub
import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.contract import run_stage
from tasks.manifest import read_manifest
from tasks.params import CompileParams, Params
from tasks.schemas import write_table
from tests.factories import make_v3_dataset
from tests.flows.hub_fakes import fake_hub


@pytest.fixture
def compiled(tmp_path: Path) -> Path:
    raw = make_v3_dataset(tmp_path / "raw", lengths=[40, 50], dim=4)
    rows: dict[str, list[Any]] = {"episode_index": [], "start": [], "end": [], "label": [], "source": []}
    for e, n in enumerate((40, 50)):
        for a, b, lab in ((0, 10, "casual"), (10, 25, "precision"), (25, n, "casual")):
            for k, v in zip(rows, (e, a, b, lab, "manual"), strict=True):
                rows[k].append(v)
    write_table(rows, tmp_path / "labels" / "segments.parquet", "segments")
    out = tmp_path / "compiled"
    run_stage(
        "compile",
        {"dataset": raw, "labels": tmp_path / "labels"},
        Params(compile=CompileParams(chunk_size=20)),
        out,
    )
    return out


def test_push_goes_through_lerobot_with_a_card(compiled: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    hub = fake_hub(monkeypatch)
    calls, cards = hub.calls, hub.cards
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/raw_espada", "--private"])
    assert res.exit_code == 0, res.output
    names = [c[0] for c in calls]
    assert names[:2] == ["create_repo", "upload_folder"] and "create_tag" in names
    create = calls[0][1]
    assert (
        create["repo_id"] == "me/raw_espada"
        and create["private"] is True
        and create["repo_type"] == "dataset"
    )
    upload = calls[1][1]
    assert Path(upload["folder_path"]) == compiled.resolve() and upload["repo_type"] == "dataset"
    (card,) = cards
    man = read_manifest(compiled)
    summary = json.loads((compiled / "compile.json").read_text())
    assert "`raw` (a local dataset)" in card and man.inputs[0].sha256 in card
    assert "precision 2, casual 4" in card and f"K' = {summary['chunk_horizon']['recommended']}" in card
    assert man.sha256 in card and man.fingerprint in card and "LeRobot" in card


def test_push_refuses_what_is_not_a_compiled_dataset(compiled: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["push", str(tmp_path / "raw"), "--repo-id", "me/x"])
    assert res.exit_code == 2 and "no stage manifest" in res.output


def test_push_offline_is_one_clear_line(compiled: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/x"])
    assert res.exit_code == 2 and "offline mode is enabled" in res.output and "Traceback" not in res.output


def test_dry_run_lists_every_file_and_the_card_and_uploads_nothing(
    compiled: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    hub = fake_hub(monkeypatch)
    (tmp_path / "raw" / "LICENSE").write_text("MIT License\n\nCopyright (c) 2026 someone\n")
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/raw_espada", "--dry-run"])
    assert res.exit_code == 0, res.output
    assert hub.calls == [] and hub.cards == []
    lines = res.stdout.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.endswith(" files:"))
    end = lines.index("dataset card (README.md):")
    listed = [ln.strip() for ln in lines[start + 1 : end]]
    assert lines[start] == f"{len(listed)} files:"
    on_disk = sorted(p.relative_to(compiled).as_posix() for p in compiled.rglob("*") if p.is_file())
    assert listed == on_disk and "meta/info.json" in listed
    assert f"licence: mit (from {tmp_path / 'raw' / 'LICENSE'})" in res.stdout
    assert "license: mit" in res.stdout and "me/raw_espada" in res.stdout and "K' =" in res.stdout
    res = CliRunner().invoke(
        app, ["push", str(compiled), "--repo-id", "me/raw_espada", "--dry-run", "--license", "cc-by-4.0"]
    )
    assert "licence: cc-by-4.0 (from --license)" in res.stdout


def test_the_card_licence_follows_the_source_and_push_sends_it(
    compiled: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    hub = fake_hub(monkeypatch)
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/raw_espada"])
    assert res.exit_code == 0, res.output
    assert "license: other" in hub.cards[0]  # the source says nothing: not a made-up licence
    (tmp_path / "raw" / "README.md").write_text("---\nlicense: bsd-3-clause\n---\n# raw\n")
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/raw_espada"])
    assert res.exit_code == 0, res.output
    assert "license: bsd-3-clause" in hub.cards[1]


def test_push_mistakes_are_one_line(compiled: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/bad name!"])
    assert res.exit_code == 2 and "not a hub repo id" in res.output and "Traceback" not in res.output
    res = CliRunner().invoke(app, ["push", str(compiled), "--dry-run"])
    assert res.exit_code == 2 and "has no namespace" in res.output and "--repo-id" in res.output
    # an endpoint nobody listens on: a refused connection, said in one line
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(huggingface_hub.constants, "ENDPOINT", f"http://127.0.0.1:{port}")
    monkeypatch.setenv("HF_TOKEN", "hf_not_a_real_token")
    from huggingface_hub.utils import reset_sessions

    reset_sessions()  # the cached HTTP session was made offline
    try:
        res = CliRunner().invoke(app, ["push", str(compiled), "--repo-id", "me/raw_espada"])
    finally:
        monkeypatch.undo()
        reset_sessions()
    assert res.exit_code == 2, res.output
    assert "cannot reach the hub" in res.output and "Traceback" not in res.output


def test_a_hub_source_keeps_its_namespace_in_the_compiled_repo_id(tmp_path: Path) -> None:
    from tasks.compile.stage import default_repo_id

    assert default_repo_id(tmp_path / "g1_pick_bottle", {"repo_id": "my-lab/g1_pick_bottle"}) == (
        "my-lab/g1_pick_bottle_espada"
    )
    assert default_repo_id(tmp_path / "g1_pick_bottle", {}) == "g1_pick_bottle_espada"
