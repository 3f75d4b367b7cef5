"""Sharded compile (tasks.compile.shards): shards merged into one dataset, every file byte for byte an
unsharded compile's (the manifest included), state-only and with reference videos."""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from tasks.compile.shards import (
    FRAMES_FILE,
    SHARD_JSON,
    STATS_FILE,
    ShardError,
    merge_parts,
    read_episode_stats,
    shard_part,
    shard_refusal,
)
from tasks.compile.stage import COMPILE_JSON
from tasks.contract import StageInputs, StageResult, prepare, run_prepared
from tasks.dataset.reader import DatasetReader
from tasks.params import CompileParams, Params
from tasks.schemas import write_table
from tests.factories import frame_labels, make_noise_video_dataset, make_v3_dataset, params_with, run

HAND_LABELS = Path(__file__).resolve().parents[2] / "benchmarks" / "data" / "g1_hand_labels.csv"


def tree(root: Path) -> dict[str, str]:
    """md5 of every file under ``root`` by relative path."""
    return {
        p.relative_to(root).as_posix(): hashlib.md5(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def compile_sharded(
    dataset: Path,
    labels: Path,
    out: Path,
    params: Params,
    shards: int,
    episodes: list[int] | None = None,
    **inputs: Path,
) -> Path:
    """Compile as a flow fans it out: ``shards`` contiguous episode ranges, each into its part folder
    (shard_part), merged into the contract's staging folder (merge_parts), published whole; ``inputs``:
    the optional ones (``relations``)."""
    p = prepare("compile", {"dataset": dataset, "labels": labels, **inputs}, params, out, episodes)
    eps = list(p.inputs.episodes) if p.inputs.episodes is not None else DatasetReader(dataset).episode_indices
    ranges = [list(map(int, r)) for r in np.array_split(np.asarray(eps), shards) if len(r)]

    def produce(inputs: StageInputs, view: Params, staging: Path) -> StageResult:
        parts: list[Path] = []
        backend: dict[str, object] = {}
        for i, r in enumerate(ranges):
            part = out.parent / f".{out.name}.parts" / f"{i:03d}"
            part.mkdir(parents=True)
            result = shard_part(
                StageInputs(inputs.paths, tuple(r), inputs.origins), view, part, inputs.episodes
            )
            backend = backend or result.backend
            parts.append(part)
        return merge_parts(parts, view, staging, backend)

    run_prepared(p, produce=produce)
    shutil.rmtree(out.parent / f".{out.name}.parts")
    return out


def assert_same_files(sharded: Path, whole: Path) -> None:
    got, want = tree(sharded), tree(whole)
    assert sorted(got) == sorted(want)
    assert {k for k in want if got[k] != want[k]} == set()


@pytest.fixture(scope="module")
def many(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, list[int]]:
    """13 state-only episodes (more than one meta/episodes row group of 10) and labels for them."""
    root = tmp_path_factory.mktemp("shards")
    lengths = [60, 75, 50, 41, 66, 58, 70, 44, 52, 63, 49, 57, 61]
    ds = make_v3_dataset(root / "raw", lengths=lengths, dim=4, env_state=True, seed=3)
    write_table(frame_labels(lengths), root / "labels" / "frame_labels.parquet", "frame_labels")
    return ds, root / "labels", lengths


@pytest.mark.parametrize("shards", [2, 3, 13])
def test_sharded_state_only_compile_is_byte_identical(
    many: tuple[Path, Path, list[int]], tmp_path: Path, shards: int
) -> None:
    ds, labels, _ = many
    params = params_with(compile=CompileParams(chunk_size=20, val_fraction=0.2))
    whole = tmp_path / "whole" / "06_compile"
    run("compile", whole, params, dataset=ds, labels=labels)
    sharded = compile_sharded(ds, labels, tmp_path / "sharded" / "06_compile", params, shards)
    assert_same_files(sharded, whole)
    doc = json.loads((sharded / COMPILE_JSON).read_text())
    assert doc["source_episodes"] == 13 and doc["splits"]["val"]
    # episode indices and global frame indices run on across the shards' boundaries
    import pyarrow.parquet as pq

    data = pq.read_table(sorted((sharded / "data").rglob("*.parquet"))[0])
    assert np.array_equal(data.column("index").to_numpy(), np.arange(data.num_rows))
    eps = data.column("episode_index").to_numpy()
    assert eps[0] == 0 and set(np.diff(eps)) <= {0, 1} and eps[-1] == doc["replicas"] - 1


def test_merged_stats_are_lerobots_aggregation_of_the_episode_stats(
    many: tuple[Path, Path, list[int]], tmp_path: Path
) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats

    ds, labels, _ = many
    out = compile_sharded(ds, labels, tmp_path / "06_compile", params_with(compile=CompileParams()), 3)
    files = sorted((out / "meta" / "episodes").rglob("*.parquet"))
    rows = pa.concat_tables([pq.read_table(f) for f in files]).to_pylist()
    assert len(rows) == json.loads((out / COMPILE_JSON).read_text())["replicas"]
    per_episode = []
    for row in rows:
        stats: dict[str, dict[str, np.ndarray]] = {}
        for key, value in row.items():
            if key.startswith("stats/"):
                _, feature, stat = key.split("/")
                stats.setdefault(feature, {})[stat] = np.asarray(value)
        per_episode.append(stats)
    want = aggregate_stats(per_episode)
    got = json.loads((out / "meta" / "stats.json").read_text())
    assert set(got) == set(want)
    for feature, aggregated in want.items():
        for stat, value in aggregated.items():
            np.testing.assert_allclose(
                np.asarray(got[feature][stat], dtype=np.float64),
                np.asarray(value, dtype=np.float64),
                rtol=1e-6,
                err_msg=f"{feature}/{stat}",
            )


def test_episode_subset_and_unlabelled_episodes_shard_like_the_whole(
    many: tuple[Path, Path, list[int]], tmp_path: Path
) -> None:
    """An --episodes subset, and labels for only some episodes (a shard may compile nothing)."""
    ds, _, lengths = many
    labels = tmp_path / "labels.parquet"
    rows = pl.DataFrame(frame_labels(lengths)).filter(pl.col("episode_index") >= 5)
    write_table(rows.to_dict(as_series=False), labels, "frame_labels")
    params = params_with(compile=CompileParams(chunk_size=20))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        whole = tmp_path / "whole" / "06_compile"
        run("compile", whole, params, dataset=ds, labels=labels)
        sharded = compile_sharded(ds, labels, tmp_path / "sharded" / "06_compile", params, 3)
        assert_same_files(sharded, whole)
        whole_sub = tmp_path / "whole_sub" / "06_compile"
        run("compile", whole_sub, params, [6, 7, 9, 12], dataset=ds, labels=labels)
        sub = compile_sharded(ds, labels, tmp_path / "sub" / "06_compile", params, 2, [6, 7, 9, 12])
    assert_same_files(sub, whole_sub)
    assert json.loads((sub / COMPILE_JSON).read_text())["episodes"] == [6, 7, 9, 12]


def test_replicas_only_compile_shards(many: tuple[Path, Path, list[int]], tmp_path: Path) -> None:
    ds, labels, _ = many
    params = params_with(compile=CompileParams(write_dataset=False))
    whole = tmp_path / "whole" / "06_compile"
    run("compile", whole, params, dataset=ds, labels=labels)
    sharded = compile_sharded(ds, labels, tmp_path / "sharded" / "06_compile", params, 4)
    assert_same_files(sharded, whole)
    assert not (sharded / "data").exists()


@pytest.fixture(scope="module")
def v3_video(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A v3.0 dataset of 4 episodes sharing one MP4 camera file, and labels."""
    return make_noise_video_dataset(
        tmp_path_factory.mktemp("v3shards"), "test/v3shards", [24, 18, 30, 21], seed=1
    )


def test_reference_videos_compile_sharded_byte_identical(v3_video: tuple[Path, Path], tmp_path: Path) -> None:
    ds, labels = v3_video
    params = params_with(compile=CompileParams(chunk_size=10))
    whole = tmp_path / "whole" / "06_compile"
    run("compile", whole, params, dataset=ds, labels=labels)
    sharded = compile_sharded(ds, labels, tmp_path / "sharded" / "06_compile", params, 2)
    assert_same_files(sharded, whole)
    assert list((sharded / "videos").rglob("*.mp4"))
    info = json.loads((sharded / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.top"]["dtype"] == "video"


@pytest.mark.slow
def test_g1_with_missing_videos_shards_like_the_whole(g1_root: Path, tmp_path: Path) -> None:
    """The G1 subset (v2.1, videos of episodes 1 and 2 only) with hand labels of every episode: the
    camera is dropped for all shards (missing_video: drop_camera), or kept for the episodes that have
    it (drop_episodes), exactly as unsharded."""
    ds = tmp_path / "g1"
    for part in ("meta", "data", "videos"):
        shutil.copytree(g1_root / part, ds / part)
    labels = HAND_LABELS
    for missing in ("drop_camera", "drop_episodes"):
        params = params_with(compile=CompileParams(missing_video=missing))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            whole = tmp_path / missing / "whole" / "06_compile"
            run("compile", whole, params, dataset=ds, labels=labels)
            sharded = compile_sharded(ds, labels, tmp_path / missing / "sharded" / "06_compile", params, 2)
        assert_same_files(sharded, whole)


def test_part_files_and_refusals(many: tuple[Path, Path, list[int]], tmp_path: Path) -> None:
    ds, labels, _ = many
    params = params_with(compile=CompileParams())
    part = tmp_path / "part"
    part.mkdir()
    shard_part(StageInputs({"dataset": ds, "labels": labels}, (3, 4)), params, part, None)
    doc = json.loads((part / SHARD_JSON).read_text())
    assert doc["episodes"] == [3, 4] and doc["selection"]["episodes"] == list(range(13))
    stats = read_episode_stats(part / STATS_FILE)
    assert len(stats) == len(doc["compiled"]) and (part / FRAMES_FILE).is_file()
    assert stats[0]["observation.state"]["mean"].dtype == np.float32  # dtypes kept exactly
    assert "index" not in stats[0]  # computed by the merge, which numbers the frames
    other = tmp_path / "other"
    other.mkdir()
    shard_part(
        StageInputs({"dataset": ds, "labels": labels}, (5,)), params, other, (3, 4, 5)
    )  # another selection
    staging = tmp_path / "staging"
    staging.mkdir()
    with pytest.raises(ShardError, match="another dataset or selection"):
        merge_parts([part, other], params, staging, {})
    assert shard_refusal(params) is None
    refused = params_with(compile=CompileParams(video="reencode"))
    assert "reencode" in (shard_refusal(refused) or "")
