"""lerobot's spellings of the shared options mean what espada's own flags mean; ``--version``; user
mistakes in ``report``, ``viz`` and ``push`` are one line, never a traceback."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.manifest import read_manifest


def _seed(args: list[str]) -> dict[str, object]:
    res = CliRunner().invoke(app, ["stage", "seed_labels", *args])
    assert res.exit_code == 0, res.output
    out = Path(args[args.index("--out") + 1])
    man = read_manifest(out)
    return {"fingerprint": man.fingerprint, "sha": man.sha256, "episodes": man.episodes}


def test_lerobot_spellings_mean_the_same_as_espadas_flags(g1_copy: Path, tmp_path: Path) -> None:
    ours = _seed(["--dataset", str(g1_copy), "--episodes", "0,2", "--out", str(tmp_path / "a")])
    for spelling in ("--dataset.root", "--dataset.repo_id"):
        theirs = _seed(
            [f"{spelling}={g1_copy}", "--dataset.episodes=[0,2]", "--out", str(tmp_path / spelling)]
        )
        assert theirs == ours


def test_dataset_revision_is_the_revision_flag(g1_copy: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["stage", "seed_labels", "--dataset.root", str(g1_copy), "--dataset.revision=main", "--out",
              str(tmp_path / "x")],
    )  # fmt: skip
    assert res.exit_code == 2 and "--revision main: only a hub repo id has revisions" in res.output


def test_version() -> None:
    from importlib.metadata import version

    res = CliRunner().invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.startswith(f"espada {version('espada')} (lerobot 0.4.4)")


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["report", "--data", "{tmp}/empty"], "no run records; run `espada run` first"),
        (["report", "--run", "{tmp}/missing.json"], "no such run record"),
        (["report", "--run", "{tmp}/garbage.json"], "not a run record (not JSON"),
        (["report", "--run", "{tmp}/other.json"], "not a run record (no run_id, stages"),
        (["push", "{tmp}", "--repo-id", "me/x"], "no stage manifest"),
        (["push", "{tmp}", "--repo-id", "not a repo"], "no stage manifest"),
        (["viz", "{tmp}/nothing", "--episode", "0"], "no such dataset folder"),
    ],
)
def test_user_mistakes_are_one_line(tmp_path: Path, args: list[str], says: str) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.json").write_bytes(b"\x00\xff not json")
    (tmp_path / "other.json").write_text(json.dumps({"hello": 1}))
    res = CliRunner().invoke(app, [a.format(tmp=tmp_path) for a in args])
    assert res.exit_code == 2, res.output
    assert says in res.output and "Traceback" not in res.output and len(res.output.strip().splitlines()) == 1
