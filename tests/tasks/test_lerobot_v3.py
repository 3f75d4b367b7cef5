"""``tasks.dataset.lerobot_v3`` is lerobot's own layout and statistics code: every constant and function
equals lerobot's on the same inputs, so a lerobot upgrade that changes one fails here."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from tasks.dataset import lerobot_v3 as ours

lr_utils = pytest.importorskip("lerobot.datasets.utils")
lr_stats = pytest.importorskip("lerobot.datasets.compute_stats")
lr_dataset = pytest.importorskip("lerobot.datasets.lerobot_dataset")


def test_constants_are_lerobots() -> None:
    assert ours.CODEBASE_VERSION == lr_dataset.CODEBASE_VERSION
    for name in (
        "DEFAULT_CHUNK_SIZE",
        "DEFAULT_DATA_FILE_SIZE_IN_MB",
        "DEFAULT_VIDEO_FILE_SIZE_IN_MB",
        "INFO_PATH",
        "STATS_PATH",
        "DEFAULT_TASKS_PATH",
        "DEFAULT_EPISODES_PATH",
        "DEFAULT_DATA_PATH",
        "DEFAULT_VIDEO_PATH",
        "DEFAULT_FEATURES",
    ):
        assert getattr(ours, name) == getattr(lr_utils, name), name
    assert ours.DEFAULT_QUANTILES == lr_stats.DEFAULT_QUANTILES


@pytest.mark.parametrize("chunks_size", [1, 3, 1000])
def test_chunk_file_numbering(chunks_size: int) -> None:
    a = b = (0, 0)
    for _ in range(7):
        a = ours.update_chunk_file_indices(*a, chunks_size)
        b = lr_utils.update_chunk_file_indices(*b, chunks_size)
        assert a == b


def test_info_template_and_features() -> None:
    features = {
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
        "action": {"dtype": "float32", "shape": (3,), "names": None},
        **lr_utils.DEFAULT_FEATURES,
    }
    for args in ((50, features, False, "aloha", None, None, None), (30, features, True, None, 10, 5, 7)):
        assert ours.create_empty_dataset_info("v3.0", *args) == lr_utils.create_empty_dataset_info(
            "v3.0", *args
        )
    for dtype in ("float32", "float64", "int64", "int32", "bool", "float", "double"):
        some = features | {"extra": {"dtype": dtype, "shape": (2,), "names": None}}
        some |= {"extra_scalar": {"dtype": dtype, "shape": (1,), "names": None}}
        mine, theirs = ours.hf_arrow_schema(some), lr_utils.get_hf_features_from_features(some).arrow_schema
        # the schema's metadata too: it is written into every data file
        assert mine.equals(theirs, check_metadata=True), dtype
        assert json.loads(mine.metadata[b"huggingface"]) == json.loads(theirs.metadata[b"huggingface"])
        assert mine.metadata == theirs.metadata and mine.names == list(some)
    with pytest.raises(ValueError, match="Feature names should not contain '/'"):
        ours.validate_feature_names({"a/b": {}})
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        ours.hf_arrow_schema({"observation.images.top": {"dtype": "video", "shape": (4, 4, 3)}})
    with pytest.raises(ValueError, match=r"feature 'extra': dtype 'int3' is not an Arrow type"):
        ours.hf_arrow_schema({"extra": {"dtype": "int3", "shape": (1,)}})


def random_stats(rng: np.random.Generator, keys: list[str]) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for key in keys:
        shape = (3, 1, 1) if "image" in key else (4,)
        s = {k: rng.normal(size=shape) for k in ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99")}
        s["std"] = np.abs(rng.normal(size=shape))
        s["count"] = np.array([int(rng.integers(1, 500))])
        out[key] = s
    return out


def test_aggregate_stats_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    parts = [random_stats(rng, ["action", "observation.images.top", "state"][: 1 + i % 3]) for i in range(9)]
    mine, theirs = ours.aggregate_stats(parts), lr_stats.aggregate_stats(parts)
    assert list(mine) == list(theirs)
    for key in theirs:
        assert list(mine[key]) == list(theirs[key])
        for stat, value in theirs[key].items():
            assert mine[key][stat].dtype == value.dtype and mine[key][stat].tobytes() == value.tobytes()
    with pytest.raises(ValueError, match="'count' must be"):
        ours.aggregate_stats([{"x": {"count": np.array([1, 2])}}])


def test_serialize_write_info_and_tasks(tmp_path: Path) -> None:
    stats = random_stats(np.random.default_rng(1), ["action", "observation.images.top"])
    stats["action"]["count"] = np.array([5])
    stats["extra"] = {"n": np.int64(3), "f": 0.5, "lst": [1, 2]}  # type: ignore[dict-item]
    assert json.dumps(ours.serialize_dict(stats)) == json.dumps(lr_utils.serialize_dict(stats))
    info = {"fps": 50, "name": "ünïcode", "features": {"a": {"shape": [1]}}}
    ours.write_info(info, tmp_path / "ours")
    lr_utils.write_info(info, tmp_path / "theirs")
    assert (tmp_path / "ours/meta/info.json").read_bytes() == (
        tmp_path / "theirs/meta/info.json"
    ).read_bytes()
    tasks = pd.DataFrame({"task_index": [0, 1]}, index=pd.Index(["pick", "place"], name="task"))
    ours.write_tasks(tasks, tmp_path / "ours")
    lr_utils.write_tasks(tasks, tmp_path / "theirs")
    a, b = tmp_path / "ours/meta/tasks.parquet", tmp_path / "theirs/meta/tasks.parquet"
    assert a.read_bytes() == b.read_bytes()
