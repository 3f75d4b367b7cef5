"""Datasets named by hub repo id, found the way lerobot finds them, offline: HF_LEROBOT_HOME, then the
Hugging Face hub cache; the repo id and revision reach the manifest (and so the lineage)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import huggingface_hub.constants
import pytest
from typer.testing import CliRunner

from flows.cli import app
from tasks.dataset.hub import require_info, resolve_dataset
from tasks.manifest import read_manifest

SHA = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def homes(tmp_path: Path, g1_root: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """``user/g1`` in HF_LEROBOT_HOME (lerobot's layout) and ``user/cached`` in the hub cache (a snapshot)."""
    home, cache = tmp_path / "lerobot_home", tmp_path / "hub"
    for dst in (home / "user" / "g1", cache / "datasets--user--cached" / "snapshots" / SHA):
        shutil.copytree(g1_root / "meta", dst / "meta")
        shutil.copytree(g1_root / "data", dst / "data")
    (cache / "datasets--user--cached" / "refs").mkdir()
    (cache / "datasets--user--cached" / "refs" / "main").write_text(SHA)
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return {"home": home, "cache": cache}


def test_a_repo_id_resolves_through_lerobot_home_then_the_hub_cache(homes: dict[str, Path]) -> None:
    root, origin = resolve_dataset("user/g1")
    assert root == (homes["home"] / "user" / "g1").resolve() and origin == {"repo_id": "user/g1"}
    root, origin = resolve_dataset("user/cached")
    assert root.name == SHA and origin == {"repo_id": "user/cached", "revision": SHA}
    root, origin = resolve_dataset("user/cached", revision="main")
    assert origin["revision"] == SHA


def test_offline_and_not_cached_is_one_line_saying_where_it_looked(homes: dict[str, Path]) -> None:
    with pytest.raises(FileNotFoundError) as err:
        resolve_dataset("user/elsewhere")
    text = str(err.value)
    assert (
        "user/elsewhere: not found in" in text and str(homes["home"]) in text and str(homes["cache"]) in text
    )
    assert "HF_HUB_OFFLINE=1, so nothing was downloaded" in text
    res = CliRunner().invoke(app, ["info", "user/elsewhere"])
    assert res.exit_code == 2 and "Traceback" not in res.output and "not found in" in res.output
    with pytest.raises(FileNotFoundError, match="not a hub repo id"):
        resolve_dataset("no/such/folder/either")


def test_cli_takes_repo_ids_and_records_them_in_the_manifest(homes: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["info", "user/g1", "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["episodes"] == 10
    out = tmp_path / "seed"
    res = CliRunner().invoke(app, ["stage", "seed_labels", "--dataset", "user/cached", "--out", str(out)])
    assert res.exit_code == 0, res.output
    ref = next(i for i in read_manifest(out).inputs if i.name == "dataset")
    assert ref.origin == {"repo_id": "user/cached", "revision": SHA}
    chain = json.loads(CliRunner().invoke(app, ["lineage", str(out), "--json"]).stdout)["chain"]
    assert chain[-1]["inputs"][0]["origin"]["repo_id"] == "user/cached"


def test_online_a_repo_id_downloads_into_lerobot_home_with_its_revision(
    homes: dict[str, Path], g1_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The download path with only the hub's network calls replaced (repo listing and file transfer):
    huggingface_hub's own snapshot_download places the files in $HF_LEROBOT_HOME/<repo id>, as
    LeRobotDataset(repo_id) does, and the commit is recorded, then found again offline."""
    import huggingface_hub
    import huggingface_hub._snapshot_download as snap
    from huggingface_hub._local_folder import write_download_metadata
    from huggingface_hub.hf_api import DatasetInfo

    remote = g1_root
    files = sorted(p.relative_to(remote).as_posix() for p in remote.rglob("*") if p.is_file())
    files = [f for f in files if f.startswith(("meta/", "data/"))]
    asked: list[tuple[str, str | None]] = []

    def repo_info(self: object, repo_id: str, *, revision: str | None = None, **kw: object) -> DatasetInfo:
        asked.append((repo_id, revision))
        return DatasetInfo(id=repo_id, sha=SHA, siblings=[{"rfilename": f} for f in files])

    def download(repo_id: str, filename: str, *, local_dir: Path, revision: str, **kw: object) -> str:
        target = Path(local_dir) / filename
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(remote / filename, target)
        write_download_metadata(Path(local_dir), filename, revision, "etag")
        return str(target)

    monkeypatch.setattr(huggingface_hub.HfApi, "repo_info", repo_info)
    monkeypatch.setattr(snap, "hf_hub_download", download)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    root, origin = resolve_dataset("my-lab/g1_pick_bottle", revision="v2.1")
    assert root == (homes["home"] / "my-lab" / "g1_pick_bottle").resolve()
    assert origin == {"repo_id": "my-lab/g1_pick_bottle", "revision": SHA} and asked[0][1] == "v2.1"
    assert (root / "meta" / "info.json").read_bytes() == (remote / "meta" / "info.json").read_bytes()
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    assert resolve_dataset("my-lab/g1_pick_bottle") == (root, origin)
    assert resolve_dataset("my-lab/g1_pick_bottle", revision=SHA[:8]) == (root, origin)
    with pytest.raises(FileNotFoundError, match=f"HF_LEROBOT_HOME holds revision {SHA}"):
        resolve_dataset("my-lab/g1_pick_bottle", revision="other")


def test_a_folder_without_meta_info_is_no_dataset_in_one_checked_place(tmp_path: Path) -> None:
    """``require_info`` is the one check (hub downloads, hub snapshots, ``--dataset`` folders, the studio)."""
    from tasks.dataset.reader import DatasetError
    from tasks.errors import MissingInputError

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(
        MissingInputError, match=r"empty: the hub repo u/d has no meta/info.json; not a LeRobot"
    ):
        require_info(empty, "the hub repo u/d")
    with pytest.raises(DatasetError, match=r"empty: the folder has no meta/info.json"):
        require_info(empty, error=DatasetError)
    (empty / "meta").mkdir()
    (empty / "meta" / "info.json").write_text("{}")
    assert require_info(empty) == empty
    from flows.studio.sources import resolve_dataset as studio_dataset

    with pytest.raises(DatasetError, match=r": the folder has no meta/info.json; not a LeRobot dataset"):
        studio_dataset(tmp_path)
