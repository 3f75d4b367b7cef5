"""The stage contract: up to date by manifest, one publish path, output checks, deterministic manifests."""

from __future__ import annotations

import json
import os
import shutil
import stat
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from tasks.contract import OutputError, leftovers, prepare, read_run_record, run_stage
from tasks.hashing import tree_sha256
from tasks.manifest import read_manifest
from tasks.params import (
    CompileParams,
    GripperParams,
    Params,
    PropagateParams,
    SeedLabelsParams,
    UndeclaredParamsError,
)
from tests.factories import make_v3_dataset


@pytest.fixture(scope="module")
def raw(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_v3_dataset(tmp_path_factory.mktemp("contract") / "raw", lengths=[60, 75, 70], dim=4)


@pytest.fixture
def ds(tmp_path: Path, raw: Path) -> Path:
    """A private copy of the dataset (tests edit it)."""
    shutil.copytree(raw, tmp_path / "raw")
    return tmp_path / "raw"


def seed(ds: Path, out: Path, params: Params | None = None) -> tuple[str, str]:
    run = run_stage("seed_labels", {"dataset": ds}, params or Params(), out)
    assert run.sha256 is not None
    return run.state, run.sha256


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# -- up to date ----------------------------------------------------------------------------------------
def test_unchanged_rerun_is_up_to_date_and_touches_nothing(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "data" / "seed"
    assert seed(ds, out)[0] == "Completed"
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*")}
    assert seed(ds, out)[0] == "Cached"
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_contents_decide_not_paths_or_mtimes(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "data" / "seed"
    seed(ds, out)
    (ds / "meta" / "info.json").touch()
    assert seed(ds, out)[0] == "Cached", "a new mtime with the same content is the same input"
    moved = tmp_path / "elsewhere" / "raw"
    shutil.copytree(ds, moved)
    assert seed(moved, out)[0] == "Cached", "the same content at another path is the same input"
    # One changed value in an episode's data file (not only meta/) is a new input.
    data = next((ds / "data").rglob("*.parquet"))
    t = pq.read_table(data)
    pq.write_table(t.slice(0, t.num_rows), data, compression="snappy")  # same rows, other bytes
    assert seed(ds, out)[0] == "Completed"


def test_only_the_sections_a_stage_declares_count(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "data" / "seed"
    seed(ds, out)
    other = Params(propagate=PropagateParams(rho=0.1), compile=CompileParams(chunk_size=50))
    assert seed(ds, out, other)[0] == "Cached"
    assert seed(ds, out, Params(gripper=GripperParams(lookahead=6)))[0] == "Completed"
    assert seed(ds, out, Params(seed_labels=SeedLabelsParams(rules={"l_min": 10})))[0] == "Completed"
    man = read_manifest(out)
    assert set(man.params) == {"seed_labels", "gripper"} and man.params["seed_labels"]["rules"]["l_min"] == 10


def test_a_stage_reading_an_undeclared_section_fails_loudly() -> None:
    view = Params().restrict(("propagate", "gripper"), "propagate")
    assert view.propagate.rho == "auto"
    with pytest.raises(UndeclaredParamsError, match=r"stage 'propagate' read params section 'compile'"):
        _ = view.compile.factors


def test_missing_edited_or_corrupt_output_runs_again(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "data" / "seed"
    _, sha = seed(ds, out)
    table = out / "segments.parquet"
    expected = table.read_bytes()
    table.unlink()
    assert seed(ds, out) == ("Completed", sha) and table.read_bytes() == expected
    pq.write_table(pq.read_table(table), table, compression="snappy")  # same rows, other bytes: an edit
    assert seed(ds, out) == ("Completed", sha)
    (out / "manifest.json").write_text('{"stage": "seed_labels", "fingerprint"')  # truncated
    with pytest.raises(OutputError, match="unreadable"):
        seed(ds, out)
    assert (out / "segments.parquet").read_bytes() == expected, (
        "a folder espada cannot vouch for is left alone"
    )


# -- publishing and output checks ----------------------------------------------------------------------
@pytest.mark.parametrize("where", ["equal", "inside", "contains"])
def test_an_output_overlapping_an_input_is_refused_before_any_work(
    ds: Path, tmp_path: Path, where: str
) -> None:
    before = snapshot(ds)
    out = {"equal": ds, "inside": ds / "data", "contains": ds.parent}[where]
    with pytest.raises(OutputError, match=r"--out .* (is|lies inside|contains) the dataset input"):
        seed(ds, out)
    assert snapshot(ds) == before


def test_a_foreign_or_other_stage_folder_is_refused_and_left_untouched(ds: Path, tmp_path: Path) -> None:
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "a.txt").write_text("a person's notes")
    with pytest.raises(OutputError, match="not an espada stage output"):
        seed(ds, mine)
    assert snapshot(mine) == {"a.txt": b"a person's notes"}
    seed(ds, tmp_path / "seed")
    seed(ds, tmp_path / "seed2")
    with pytest.raises(OutputError, match="holds the output of stage 'seed_labels', not 'propagate'"):
        run_stage(
            "propagate", {"dataset": ds, "seed_labels": tmp_path / "seed"}, Params(), tmp_path / "seed2"
        )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert seed(ds, empty)[0] == "Completed"  # an empty folder is fine


def test_killed_runs_leftovers_are_swept_by_the_next_run(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed"
    seed(ds, out)
    for kind in ("tmp", "old"):
        left = tmp_path / f".seed.{kind}-4242-deadbeef"
        left.mkdir()
        (left / "half.parquet").write_bytes(b"partial")
    assert len(leftovers(out)) == 2
    seed(ds, out)  # up to date, and still sweeps
    assert leftovers(out) == []


def test_files_are_published_with_the_users_umask(ds: Path, tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        out = tmp_path / "seed"
        seed(ds, out)
    finally:
        os.umask(old)
    for p in out.rglob("*"):
        mode = stat.S_IMODE(p.stat().st_mode)
        assert mode == (0o755 if p.is_dir() else 0o644), f"{p}: {oct(mode)}"


# -- deterministic manifests, run records ---------------------------------------------------------------
def test_manifests_are_byte_identical_across_runs_and_projects(raw: Path, tmp_path: Path) -> None:
    """Two projects at different paths, each with its own copy of the dataset: every output folder,
    manifest.json included, is byte for byte the same."""
    folders = []
    for name in ("one", "two/deeper"):
        project = tmp_path / name
        (project / ".git").mkdir(parents=True)  # a project root marker
        data = project / "data"
        shutil.copytree(raw, data / "raw")
        run_stage("seed_labels", {"dataset": data / "raw"}, Params(), data / "seed")
        run_stage(
            "propagate", {"dataset": data / "raw", "seed_labels": data / "seed"}, Params(), data / "prop"
        )
        run_stage(
            "compile",
            {"dataset": data / "raw", "labels": data / "prop"},
            Params(compile=CompileParams(chunk_size=20)),
            data / "compiled",
        )
        folders.append(data)
    for stage in ("seed", "prop", "compiled"):
        a, b = snapshot(folders[0] / stage), snapshot(folders[1] / stage)
        assert a.keys() == b.keys()
        for name in a:
            assert a[name] == b[name], f"{stage}/{name} differs between the two projects"
    man = json.loads((folders[0] / "prop" / "manifest.json").read_text())
    assert {i["path"] for i in man["inputs"]} == {"data/raw", "data/seed"}
    text = (folders[0] / "compiled" / "manifest.json").read_text() + (
        folders[0] / "compiled" / "compile.json"
    ).read_text()
    for machine_specific in (
        str(tmp_path),
        "started",
        "finished",
        "seconds",
        "git_commit",
        os.uname().nodename,
    ):
        assert machine_specific not in text


def test_run_records_hold_times_and_machines(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed"
    run = run_stage("seed_labels", {"dataset": ds}, Params(), out)
    assert run.sha256 is not None
    record = read_run_record(out, run.sha256)
    assert record is not None and record["stage"] == "seed_labels"
    assert record["finished"] >= record["started"] and record["host"] and record["out_dir"] == str(out)
    assert record["inputs"]["dataset"] == str(ds.resolve())


def test_prepare_decides_without_writing(ds: Path, tmp_path: Path) -> None:
    out = tmp_path / "seed"
    p = prepare("seed_labels", {"dataset": ds}, Params(), out)
    assert not p.up_to_date and not out.exists()
    seed(ds, out)
    again = prepare("seed_labels", {"dataset": ds}, Params(), out)
    assert again.up_to_date and again.fingerprint == p.fingerprint == read_manifest(out).fingerprint
    assert tree_sha256(out) == read_manifest(out).sha256


def test_bad_episode_subsets_are_errors(ds: Path, tmp_path: Path) -> None:
    seed(ds, tmp_path / "seed")
    inputs = {"dataset": ds, "seed_labels": tmp_path / "seed"}
    with pytest.raises(ValueError, match="listed more than once"):
        run_stage("propagate", inputs, Params(), tmp_path / "p", [0, 0])
    with pytest.raises(ValueError, match="empty"):
        run_stage("propagate", inputs, Params(), tmp_path / "p", [])
    with pytest.raises(ValueError, match="does not take an episode subset"):
        run_stage("sample", {}, Params(), tmp_path / "s", [0])
