"""lerobot's v3.0 dataset layout and the pure functions our writers call, without importing torch.

``lerobot.datasets.utils`` imports torch, torchvision and ``datasets`` at module level (about 10 s of
a busy machine's time, and hundreds of MiB of memory), and ``lerobot.datasets.compute_stats`` imports
it; a compile by reference or the direct writer needs none of that, only a few path templates, the
info.json template, chunk/file numbering and the statistics aggregation. Those are reproduced here
from lerobot 0.4.4 (Apache-2.0, the version :data:`tasks.dataset.direct_writer.CHECKED_LEROBOT`
names), each one the same code on the same numpy calls, so outputs stay byte-identical;
``tests/tasks/test_lerobot_v3.py`` compares every one of them with lerobot's own and fails when a
lerobot upgrade changes one. Neither ``datasets`` (Hugging Face's) nor pandas is imported here:
:func:`hf_arrow_schema` is the Arrow schema ``datasets`` would build.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    import pandas

CODEBASE_VERSION = "v3.0"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
DEFAULT_TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DEFAULT_EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}
DEFAULT_QUANTILES = [0.01, 0.10, 0.50, 0.90, 0.99]


def update_chunk_file_indices(chunk_idx: int, file_idx: int, chunks_size: int) -> tuple[int, int]:
    """The chunk and file index after ``(chunk_idx, file_idx)``: a new chunk every ``chunks_size`` files."""
    if file_idx == chunks_size - 1:
        return chunk_idx + 1, 0
    return chunk_idx, file_idx + 1


def get_file_size_in_mb(file_path: Path) -> float:
    return Path(file_path).stat().st_size / (1024**2)


def validate_feature_names(features: Mapping[str, Any]) -> None:
    invalid = {name: ft for name, ft in features.items() if "/" in name}
    if invalid:
        raise ValueError(f"Feature names should not contain '/'. Found '/' in '{invalid}'.")


def create_empty_dataset_info(
    codebase_version: str,
    fps: int,
    features: dict[str, Any],
    use_videos: bool,
    robot_type: str | None = None,
    chunks_size: int | None = None,
    data_files_size_in_mb: int | None = None,
    video_files_size_in_mb: int | None = None,
) -> dict[str, Any]:
    """The ``meta/info.json`` template of a new dataset (lerobot's, key for key)."""
    return {
        "codebase_version": codebase_version,
        "robot_type": robot_type,
        "total_episodes": 0,
        "total_frames": 0,
        "total_tasks": 0,
        "chunks_size": chunks_size or DEFAULT_CHUNK_SIZE,
        "data_files_size_in_mb": data_files_size_in_mb or DEFAULT_DATA_FILE_SIZE_IN_MB,
        "video_files_size_in_mb": video_files_size_in_mb or DEFAULT_VIDEO_FILE_SIZE_IN_MB,
        "fps": fps,
        "splits": {},
        "data_path": DEFAULT_DATA_PATH,
        "video_path": DEFAULT_VIDEO_PATH if use_videos else None,
        "features": features,
    }


def hf_arrow_schema(features: Mapping[str, Mapping[str, Any]]) -> pa.Schema:
    """``get_hf_features_from_features(features).arrow_schema`` for the numeric features the direct
    writer handles (1-D vectors and scalars), built without importing ``datasets`` (a second and more
    of a stage process's start): each scalar a ``Value``, each vector a fixed-length ``List`` of one,
    and the ``huggingface`` schema metadata ``datasets`` writes, key for key. Anything else is
    lerobot's writer's job."""
    fields, described = [], {}
    for key, ft in features.items():
        shape = tuple(ft["shape"])
        if ft["dtype"] in ("video", "image") or len(shape) != 1:
            raise ValueError(f"feature {key!r} ({ft['dtype']}, shape {shape}) is not a numeric 1-D feature")
        dtype = _HF_DTYPE_ALIASES.get(ft["dtype"], ft["dtype"])
        value = {"dtype": dtype, "_type": "Value"}
        arrow = getattr(pa, dtype, None) or getattr(pa, dtype + "_", None)
        if arrow is None:
            raise ValueError(f"feature {key!r}: dtype {dtype!r} is not an Arrow type")
        if shape == (1,):
            fields.append(pa.field(key, arrow()))
            described[key] = value
        else:
            fields.append(pa.field(key, pa.list_(arrow(), int(shape[0]))))
            described[key] = {"feature": value, "length": int(shape[0]), "_type": "List"}
    return pa.schema(fields).with_metadata({"huggingface": json.dumps({"info": {"features": described}})})


_HF_DTYPE_ALIASES = {"double": "float64", "float": "float32"}
"""``datasets.Value``'s own renaming of these dtypes."""


def _flatten(d: Mapping[str, Any], parent_key: str = "", sep: str = "/") -> dict[str, Any]:
    items: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{parent_key}{sep}{k}" if parent_key else k
        if isinstance(v, dict):
            items.extend(_flatten(v, key, sep=sep).items())
        else:
            items.append((key, v))
    return dict(items)


def _unflatten(d: Mapping[str, Any], sep: str = "/") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in d.items():
        parts = key.split(sep)
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def serialize_dict(stats: Mapping[str, Any]) -> dict[str, Any]:
    """Nested statistics with numpy values as JSON-ready lists and numbers (lerobot's ``serialize_dict``)."""
    serialized: dict[str, Any] = {}
    for key, value in _flatten(stats).items():
        if isinstance(value, np.ndarray):
            serialized[key] = value.tolist()
        elif isinstance(value, list) and isinstance(value[0], int | float | list):
            serialized[key] = value
        elif isinstance(value, np.generic):
            serialized[key] = value.item()
        elif isinstance(value, int | float):
            serialized[key] = value
        else:
            raise NotImplementedError(f"The value '{value}' of type '{type(value)}' is not supported.")
    return _unflatten(serialized)


def write_info(info: Mapping[str, Any], local_dir: Path) -> None:
    path = Path(local_dir) / INFO_PATH
    path.parent.mkdir(exist_ok=True, parents=True)
    with open(path, "w") as f:
        json.dump(info, f, indent=4, ensure_ascii=False)


def write_tasks(tasks: pandas.DataFrame, local_dir: Path) -> None:
    path = Path(local_dir) / DEFAULT_TASKS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    tasks.to_parquet(path)


def _validate_stat_value(value: Any, key: str, feature_key: str) -> None:
    if not isinstance(value, np.ndarray):
        raise ValueError(
            f"Stats must be composed of numpy array, but key '{key}' of feature '{feature_key}' "
            f"is of type '{type(value)}' instead."
        )
    if value.ndim == 0:
        raise ValueError("Number of dimensions must be at least 1, and is 0 instead.")
    if key == "count" and value.shape != (1,):
        raise ValueError(f"Shape of 'count' must be (1), but is {value.shape} instead.")
    if "image" in feature_key and key != "count" and value.shape != (3, 1, 1):
        raise ValueError(f"Shape of quantile '{key}' must be (3,1,1), but is {value.shape} instead.")


def aggregate_feature_stats(stats_ft_list: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One feature's statistics over several parts: count-weighted mean, parallel variance, min of
    minima, max of maxima, count-weighted quantiles (lerobot's ``aggregate_feature_stats``)."""
    means = np.stack([s["mean"] for s in stats_ft_list])
    variances = np.stack([s["std"] ** 2 for s in stats_ft_list])
    counts = np.stack([s["count"] for s in stats_ft_list])
    total_count = counts.sum(axis=0)
    while counts.ndim < means.ndim:
        counts = np.expand_dims(counts, axis=-1)
    total_mean = (means * counts).sum(axis=0) / total_count
    delta_means = means - total_mean
    total_variance = ((variances + delta_means**2) * counts).sum(axis=0) / total_count
    aggregated = {
        "min": np.min(np.stack([s["min"] for s in stats_ft_list]), axis=0),
        "max": np.max(np.stack([s["max"] for s in stats_ft_list]), axis=0),
        "mean": total_mean,
        "std": np.sqrt(total_variance),
        "count": total_count,
    }
    if stats_ft_list:
        for q_key in [k for k in stats_ft_list[0] if k.startswith("q") and k[1:].isdigit()]:
            if all(q_key in s for s in stats_ft_list):
                quantiles = np.stack([s[q_key] for s in stats_ft_list])
                aggregated[q_key] = (quantiles * counts).sum(axis=0) / total_count
    return aggregated


def aggregate_stats(
    stats_list: Sequence[Mapping[str, Mapping[str, np.ndarray]]],
) -> dict[str, dict[str, np.ndarray]]:
    """lerobot's ``aggregate_stats``: the union of the features, each aggregated over the parts that
    have it (in a set's order, as lerobot returns them)."""
    for stats in stats_list:
        for feature_key, feature_stats in stats.items():
            for stat_key, stat_value in feature_stats.items():
                _validate_stat_value(stat_value, stat_key, feature_key)
    data_keys = {key for stats in stats_list for key in stats}
    return {
        key: aggregate_feature_stats([stats[key] for stats in stats_list if key in stats])
        for key in data_keys
    }


def get_feature_stats(array: np.ndarray, axis: int, keepdims: bool) -> dict[str, np.ndarray]:
    """lerobot's ``get_feature_stats`` itself, for the cases the direct writer leaves to it (fewer than
    two rows, non-finite values); only these import lerobot's statistics module, hence torch."""
    from lerobot.datasets.compute_stats import get_feature_stats as lerobot_feature_stats

    stats: dict[str, np.ndarray] = lerobot_feature_stats(array, axis=axis, keepdims=keepdims)
    return stats
