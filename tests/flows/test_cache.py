"""The stage cache policy: content, params and code decide; a missing or edited output refreshes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from flows.cache import CacheStore, FileHasher, StageCachePolicy
from flows.pipeline import STAGE_FLOWS
from tasks.manifest import tree_sha256
from tasks.params import RelationsParams
from tests.flows.conftest import TINY_PARAMS, write_params


@pytest.fixture
def project(tmp_path: Path, user_dataset: Path) -> Path:
    """A project folder with its own params.yaml, cache and a private copy of a dataset."""
    write_params(tmp_path / "params.yaml", TINY_PARAMS)
    shutil.copytree(user_dataset, tmp_path / "raw")
    return tmp_path


def seed_labels(project: Path, dataset: str = "raw") -> dict:
    """The seed_labels stage as a flow (proprioception only: no relations input)."""
    return STAGE_FLOWS["seed_labels"](
        out=str(project / "data" / "04_seed_labels"),
        inputs={"dataset": str(project / dataset)},
        params=str(project / "params.yaml"),
        project=str(project),
    )


def test_unchanged_rerun_is_a_cache_hit(prefect_server: str, project: Path) -> None:
    first = seed_labels(project)
    assert first["state"] == "Completed"
    second = seed_labels(project)
    assert second["state"] == "Cached"
    assert second["sha256"] == first["sha256"]


def test_changed_input_content_invalidates_and_path_or_mtime_do_not(
    prefect_server: str, project: Path
) -> None:
    assert seed_labels(project)["state"] == "Completed"
    info = project / "raw" / "meta" / "info.json"
    info.touch()  # a new mtime, same content: still a hit (the key hashes contents)
    assert seed_labels(project)["state"] == "Cached"
    shutil.copytree(project / "raw", project / "moved")  # same content elsewhere: same key
    assert seed_labels(project, dataset="moved")["state"] == "Cached"
    info.write_text(info.read_text() + "\n")  # one more byte in an input file
    assert seed_labels(project)["state"] == "Completed"


def test_only_the_stages_own_params_section_counts(prefect_server: str, project: Path) -> None:
    assert seed_labels(project)["state"] == "Completed"
    # seed_labels reads its own section and propagate.gripper, nothing else of propagate
    write_params(
        project / "params.yaml", {**TINY_PARAMS, "propagate": {"rho": 0.1}, "compile": {"chunk_size": 50}}
    )
    assert seed_labels(project)["state"] == "Cached"
    write_params(project / "params.yaml", {**TINY_PARAMS, "propagate": {"gripper": {"lookahead": 6}}})
    assert seed_labels(project)["state"] == "Completed"
    write_params(project / "params.yaml", {**TINY_PARAMS, "seed_labels": {"rules": {"l_min": 10}}})
    assert seed_labels(project)["state"] == "Completed"


def test_missing_or_edited_output_refreshes(prefect_server: str, project: Path) -> None:
    first = seed_labels(project)
    out = project / "data" / "04_seed_labels"
    table = out / "segments.parquet"
    expected = tree_sha256(table)
    table.unlink()
    again = seed_labels(project)
    assert again["state"] == "Completed", "a deleted output must be recomputed, not served from the cache"
    assert tree_sha256(table) == expected
    pq.write_table(pq.read_table(table), table, compression="snappy")  # same rows, other bytes: an edit
    assert seed_labels(project)["state"] == "Completed"
    assert tree_sha256(table) == expected
    assert seed_labels(project)["state"] == "Cached"
    assert first["sha256"] == again["sha256"]


def test_key_covers_code_params_and_contents_not_paths(tmp_path: Path) -> None:
    store = CacheStore(tmp_path / "cache")
    code = tmp_path / "stage_code.py"
    code.write_text("VERSION = 1\n")
    data = tmp_path / "a.bin"
    data.write_bytes(b"abc")
    policy = StageCachePolicy(store=store, stage="t", code=(str(code),))
    args = {"inputs": {"x": data}, "out_dir": tmp_path / "out", "sections": {"p": RelationsParams()}}
    key = policy.key_for(args)
    assert policy.key_for(args) == key
    other = tmp_path / "b.bin"
    other.write_bytes(b"abc")
    assert policy.key_for({**args, "inputs": {"x": other}}) == key, "an input's path is not part of the key"
    other.write_bytes(b"abd")
    assert policy.key_for({**args, "inputs": {"x": other}}) != key
    assert policy.key_for({**args, "sections": {"p": RelationsParams(z_scale=2.0)}}) != key
    assert policy.key_for({**args, "out_dir": tmp_path / "elsewhere"}) != key
    code.write_text("VERSION = 2\n")
    assert StageCachePolicy(store=store, stage="t", code=(str(code),)).key_for(args) != key
    assert StageCachePolicy(store=store, stage="t", code=(str(code),), version="2").key_for(args) != (
        StageCachePolicy(store=store, stage="t", code=(str(code),)).key_for(args)
    )
    with pytest.raises(TypeError, match="cannot key"):
        policy.key_for({**args, "frame": object()})


def test_hasher_memo_matches_tree_hash_and_notices_edits(tmp_path: Path) -> None:
    folder = tmp_path / "d"
    (folder / "sub").mkdir(parents=True)
    (folder / "sub" / "x.parquet").write_bytes(b"1" * 100)
    (folder / "y.json").write_text("{}")
    (folder / "manifest.json").write_text("{}")  # not part of a folder's content hash
    hasher = FileHasher(tmp_path / "hashes.sqlite")
    assert hasher.tree(folder) == tree_sha256(folder)
    assert hasher.tree(folder) == tree_sha256(folder)  # memoised path
    (folder / "manifest.json").write_text('{"t": 1}')
    assert hasher.tree(folder) == tree_sha256(folder)
    (folder / "y.json").write_text('{"a": 1}')
    assert hasher.tree(folder) == tree_sha256(folder)
