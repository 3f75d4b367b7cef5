"""Lineage audits that cannot be fooled: a missing manifest, a swapped upstream folder, edited params,
an edited episode file and an edited output are each a drift `espada lineage --verify` names."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from flows.cli import app
from flows.lerobot_commands import sample_task
from flows.lineage import lineage, upstream, verify
from flows.viz import find_relations
from tasks.contract import run_stage
from tasks.params import CompileParams, Params, PropagateParams
from tests.factories import make_v3_dataset


@pytest.fixture
def chain(tmp_path: Path) -> Path:
    """raw -> seed_labels -> propagate -> compile in a project folder; returns the data folder."""
    (tmp_path / ".git").mkdir()
    data = tmp_path / "data"
    raw = make_v3_dataset(data / "raw", lengths=[50, 60, 55], dim=4)
    p = Params(compile=CompileParams(chunk_size=20, write_dataset=False))
    run_stage("seed_labels", {"dataset": raw}, p, data / "seed")
    run_stage("propagate", {"dataset": raw, "seed_labels": data / "seed"}, p, data / "prop")
    run_stage("compile", {"dataset": raw, "labels": data / "prop"}, p, data / "compiled")
    return data


def drifts(data: Path) -> list[str]:
    return [str(d) for d in verify(lineage(data / "compiled"))]


def verify_cli(data: Path) -> tuple[int, str]:
    res = CliRunner().invoke(app, ["lineage", str(data / "compiled"), "--verify"])
    return res.exit_code, " ".join(res.output.split())


def test_an_intact_chain_verifies(chain: Path) -> None:
    nodes = lineage(chain / "compiled")
    assert [n.stage for n in nodes] == ["raw", "seed_labels", "propagate", "compile"]
    assert nodes[0].path == (chain / "raw").resolve() and all(n.run for n in nodes[1:])
    assert drifts(chain) == []
    code, out = verify_cli(chain)
    assert code == 0 and "verified: 4 artefact(s)" in out


def test_a_missing_stage_manifest_is_a_drift_not_a_raw_input(chain: Path) -> None:
    (chain / "seed" / "manifest.json").unlink()
    found = drifts(chain)
    assert any("seed/manifest.json: missing; 'seed_labels' should be a stage output" in d for d in found), (
        found
    )
    code, out = verify_cli(chain)
    assert code == 1 and "should be a stage output" in out


def test_an_upstream_folder_replaced_by_another_runs_output_is_caught(chain: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    run_stage(
        "propagate",
        {"dataset": chain / "raw", "seed_labels": chain / "seed"},
        Params(propagate=PropagateParams(rho=0.2)),
        other / "prop",
    )
    shutil.rmtree(chain / "prop")
    shutil.copytree(other / "prop", chain / "prop")
    found = drifts(chain)
    assert any(d.startswith("input 'labels' = data/prop (stage compile)") for d in found), found
    assert verify_cli(chain)[0] == 1


def test_edited_params_in_a_manifest_are_caught(chain: Path) -> None:
    path = chain / "prop" / "manifest.json"
    doc = json.loads(path.read_text())
    doc["params"]["propagate"]["rho"] = 0.08  # claim another setting than the one that ran
    path.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    found = drifts(chain)
    assert any("prop/manifest.json (stage propagate): its fingerprint does not follow" in d for d in found), (
        found
    )


def test_an_edited_episode_file_is_caught(chain: Path) -> None:
    data_file = next((chain / "raw" / "data").rglob("*.parquet"))
    t = pq.read_table(data_file)
    pq.write_table(t, data_file, compression="snappy")  # same rows, other bytes: the file changed
    found = drifts(chain)
    assert any(d.startswith("input 'dataset' = data/raw (stage propagate)") for d in found), found


def test_an_edited_output_is_caught(chain: Path) -> None:
    seg = chain / "prop" / "segments.parquet"
    pq.write_table(pq.read_table(seg).slice(1), seg)
    found = drifts(chain)
    assert any("prop/segments.parquet (stage propagate)" in d for d in found), found
    code, out = verify_cli(chain)
    assert code == 1 and "segments.parquet" in out


def test_a_cached_run_shows_the_params_in_effect(chain: Path) -> None:
    run = run_stage(
        "propagate",
        {"dataset": chain / "raw", "seed_labels": chain / "seed"},
        Params(compile=CompileParams(chunk_size=77)),  # a section propagate does not read
        chain / "prop",
    )
    assert run.state == "Cached" and run.manifest is not None
    assert run.manifest.params["propagate"] == PropagateParams().model_dump(mode="json")
    assert "compile" not in run.manifest.params


@pytest.mark.parametrize(
    ("field", "edit"),
    [
        ("metrics", lambda d: d["metrics"].update(replicas=d["metrics"]["replicas"] + 1)),
        ("backend", lambda d: d["backend"].update(lerobot="9.9.9")),
        ("rows", lambda d: d["outputs"][0].update(rows=(d["outputs"][0]["rows"] or 0) + 5)),
    ],
)
def test_an_edited_field_no_hash_covers_is_caught(chain: Path, field: str, edit: object) -> None:
    """Bad input (issue 29): editing metrics, backend or outputs[].rows used to pass --verify."""
    path = chain / "compiled" / "manifest.json"
    doc = json.loads(path.read_text())
    assert callable(edit)
    edit(doc)
    path.write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    found = drifts(chain)
    want = "rows, the file has" if field == "rows" else f"its {field} ["
    assert any("compiled" in d and want in d for d in found), found
    code, out = verify_cli(chain)
    assert code == 1 and want in out, out


def test_verify_names_what_it_cannot_check(chain: Path) -> None:
    """Without the run record (a folder pulled with dvc), metrics and backend cannot be compared: said."""
    shutil.rmtree(chain / ".runs" / "compiled")
    code, out = verify_cli(chain)
    assert code == 0 and "not checkable:" in out and "compiled: metrics and backend" in out, out
    assert "prop: metrics and backend" not in out


def test_upstream_finds_the_nearest_output_of_a_stage_or_none(chain: Path, tmp_path: Path) -> None:
    """The one lineage lookup ``espada viz`` (relations) and the printed commands (sample) share."""
    node = upstream(chain / "compiled", "propagate")
    assert node is not None and Path(node.path).resolve() == (chain / "prop").resolve()
    assert upstream(chain / "compiled", "relations") is None  # not in this chain
    assert upstream(tmp_path / "nowhere", "propagate") is None  # no lineage to read
    assert find_relations(chain / "compiled") is None and sample_task(chain / "compiled") is None


# -- an audit from what a reader of the hub has: the dataset card, or the published copy ----------------
@pytest.fixture
def published(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A project whose compile output was pushed: (project, the card espada push writes, a downloaded
    copy of the pushed files with that card as its README.md), the last two outside the project."""
    from flows.push import plan_push
    from tasks.stages import STAGES

    project = tmp_path / "project"
    (project / ".git").mkdir(parents=True)
    data = project / "data"
    raw = make_v3_dataset(data / "raw", lengths=[50, 60, 55], dim=4)
    p = Params(compile=CompileParams(chunk_size=20))
    run_stage("seed_labels", {"dataset": raw}, p, data / "seed")
    run_stage("propagate", {"dataset": raw, "seed_labels": data / "seed"}, p, data / "prop")
    compiled = data / STAGES["compile"].folder
    run_stage("compile", {"dataset": raw, "labels": data / "prop"}, p, compiled)
    plan = plan_push(compiled, "me/raw_espada", "mit")
    card = tmp_path / "hub" / "card" / "README.md"
    card.parent.mkdir(parents=True)
    card.write_text(plan["card"])
    copy = tmp_path / "hub" / "me" / "raw_espada"
    for rel in plan["files"]:
        (copy / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(compiled / rel, copy / rel)
    (copy / "README.md").write_text(plan["card"])
    return project, card, copy


def audit(*args: str) -> tuple[int, dict, str]:
    res = CliRunner().invoke(app, ["lineage", *args, "--json"])
    return res.exit_code, json.loads(res.stdout) if res.exit_code == 0 else {}, res.output


def test_the_card_and_a_published_copy_reach_the_same_audit(published: tuple[Path, Path, Path]) -> None:
    project, card, copy = published
    from tasks.stages import STAGES

    code, direct, out = audit(str(project / "data" / STAGES["compile"].folder))
    assert code == 0, out
    for start in (card, copy, copy / "README.md"):
        code, doc, out = audit(str(start), "--project", str(project))
        assert code == 0, out
        assert doc["start"]["from"] == str(start) and doc["start"]["folder"] == str(
            (project / "data" / STAGES["compile"].folder).resolve()
        )
        assert doc["chain"] == direct["chain"] and doc["source"] == direct["source"], start
        assert [n["stage"] for n in doc["chain"]] == ["raw", "seed_labels", "propagate", "compile"]
    res = CliRunner().invoke(app, ["lineage", str(card), "--project", str(project), "--verify"])
    assert res.exit_code == 0 and "every hash, row count and recorded field matches" in res.output, res.output


def test_a_card_of_another_compile_output_is_one_clear_line(
    published: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    project, card, copy = published
    bad = tmp_path / "bad.md"
    bad.write_text(CARD_TEMPLATE_WITHOUT_LINEAGE)
    res = CliRunner().invoke(app, ["lineage", str(bad), "--project", str(project)])
    assert res.exit_code == 2 and "not a dataset card written by espada push" in res.output, res.output
    res = CliRunner().invoke(app, ["lineage", str(card), "--project", str(tmp_path / "elsewhere")])
    assert res.exit_code == 2 and "no compile output of the project" in res.output, res.output
    assert "Traceback" not in res.output
    # a published copy that matches nothing is still audited from its own manifest, with a note
    code, doc, output = audit(str(copy), "--project", str(tmp_path / "elsewhere"))
    assert code == 0 and doc["start"]["folder"] is None, output
    assert "no compile output" in doc["start"]["note"]


CARD_TEMPLATE_WITHOUT_LINEAGE = "---\nlicense: mit\n---\n# A dataset card\n\nNo lineage line here.\n"
