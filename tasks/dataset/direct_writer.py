"""Write a state-only LeRobot v3.0 dataset straight to its files: the files lerobot's
``save_episode`` and ``finalize`` write, byte for byte, without their per-episode cost.

:class:`tasks.dataset.writer.EpisodeWriter` takes this path when asked (``direct=True``, what compile
asks for) for a ``bulk`` dataset without cameras: compile's ``video: reference`` and ``none``. Everything
else (cameras to encode, ``add_frame`` mode, another lerobot version) still goes through lerobot.

Why: for a compiled replica of ~150 frames lerobot 0.4.4's ``save_episode`` spends ~50 ms in
``datasets.Dataset.from_dict`` and feature encoding, quantile histograms (``compute_episode_stats``: a
``np.histogram`` and five ``cumsum`` of 5,000 bins per dimension), rewriting ``info.json`` and
``stats.json`` after every episode, and deep copies. Here an episode costs about 1 ms.

What is written, mirroring lerobot 0.4.4 (``LeRobotDataset._save_episode_data``,
``LeRobotDatasetMetadata._save_episode_metadata`` / ``_flush_metadata_buffer``, ``finalize``):

``data/chunk-XXX/file-YYY.parquet``
    The frames, with ``get_hf_features_from_features``' Arrow schema and its ``huggingface`` schema
    metadata (what ``datasets`` writes), through one ``ParquetWriter`` (snappy, dictionary), one row
    group per episode; a new file where lerobot's size rule starts one (``data_files_size_in_mb``,
    measured on the open file as lerobot measures it).
``meta/episodes/chunk-XXX/file-YYY.parquet``
    One row per episode (``episode_index, tasks, length, data/*, dataset_from_index,
    dataset_to_index, stats/<feature>/<stat>..., meta/episodes/*``, then any
    ``extra`` columns of :meth:`DirectWriter.write_episode`), typed as ``pyarrow.Table.from_pydict`` types lerobot's
    Python lists, a row group per 10 episodes, and lerobot's own rule for a new file.
``meta/tasks.parquet``, ``meta/info.json``, ``meta/stats.json``
    lerobot's ``write_tasks`` and ``write_info``; the statistics folded episode by episode as
    ``save_episode`` folds them (:class:`StatsFold`) and written with sorted keys, as
    :func:`tasks.dataset.writer.canonical_stats` leaves lerobot's file.

The statistics themselves (per episode, and their fold) are :mod:`tasks.dataset.direct_stats`'.

``tests/tasks/test_direct_writer.py`` writes the same episodes through both paths and requires the same
bytes in every file; it fails if a lerobot (or numpy, pyarrow, datasets) upgrade changes any of them.
:data:`CHECKED_LEROBOT` lists the lerobot versions it passed with; with another one installed,
``EpisodeWriter`` warns and uses lerobot's own writer.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tasks.dataset.direct_stats import StatsFold, episode_stats

log = logging.getLogger(__name__)

CHECKED_LEROBOT = ("0.4.4",)
"""lerobot versions whose writer output this module reproduces (``tests/tasks/test_direct_writer.py``)."""

NUMERIC_DTYPES = ("float32", "float64", "int64")
"""Feature dtypes written here (compile writes float32 and int64); others go to lerobot's writer."""

STATS_BATCH = 64
STATS_BATCH_FRAMES = 1 << 16
"""Episodes (or frames) whose quantiles are computed together, bounding the columns held meanwhile."""

METADATA_BUFFER_SIZE = 10
"""``LeRobotDataset.create``'s default ``metadata_buffer_size``: episodes per meta/episodes row group."""


def lerobot_checked() -> bool:
    """Whether the installed lerobot is one whose files this writer reproduces."""
    import lerobot

    return lerobot.__version__ in CHECKED_LEROBOT


def supports(features: Mapping[str, Mapping[str, Any]]) -> bool:
    """Whether a dataset of these lerobot features is written here: numeric 1-D features only (no
    camera), of :data:`NUMERIC_DTYPES`."""
    for f in features.values():
        shape = tuple(f["shape"])
        if f["dtype"] not in NUMERIC_DTYPES or len(shape) != 1 or int(shape[0]) < 1:
            return False
    return True


def _rows_table(rows: Sequence[Mapping[str, Any]]) -> pa.Table:
    """``pa.Table.from_pydict`` of the rows' columns with numpy arrays as ``.tolist()`` (lerobot's
    ``_flush_metadata_buffer``), building a numpy column's list array from its concatenated values
    instead of Python lists: float arrays become ``list<double>``, integer ones ``list<int64>``, as
    the inference from Python floats and ints types them."""
    arrays = []
    names = list(rows[0])
    for name in names:
        values = [row[name] for row in rows]
        if all(isinstance(v, np.ndarray) and v.ndim == 1 and v.dtype.kind in "fi" for v in values):
            kind = np.float64 if any(v.dtype.kind == "f" for v in values) else np.int64
            if kind is np.int64 or all(v.dtype.kind == "f" for v in values):
                offsets = np.zeros(len(values) + 1, dtype=np.int32)
                np.cumsum([v.size for v in values], out=offsets[1:])
                flat = pa.array(np.concatenate(values).astype(kind, copy=False))
                arrays.append(pa.ListArray.from_arrays(pa.array(offsets), flat))
                continue
        arrays.append(pa.array([v.tolist() if isinstance(v, np.ndarray) else v for v in values]))
    return pa.Table.from_arrays(arrays, names=names)


# -- the writer -------------------------------------------------------------------------------------


class DirectWriter:
    """A state-only LeRobot v3.0 dataset written straight to ``root`` (which must not exist yet).

    ``features`` is lerobot's feature spec (without lerobot's default ``timestamp``/``frame_index``/...
    features, which are added); :func:`supports` must hold. Call :meth:`write_episode` per episode,
    then :meth:`finalize` once (or :meth:`close` after a failure).
    """

    def __init__(
        self,
        root: Path,
        repo_id: str,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        chunks_size: int | None = None,
        data_files_size_in_mb: int | None = None,
    ) -> None:
        from tasks.dataset.lerobot_v3 import (
            CODEBASE_VERSION,
            DEFAULT_FEATURES,
            create_empty_dataset_info,
            hf_arrow_schema,
            validate_feature_names,
        )

        if not supports(features):
            raise ValueError(f"features {dict(features)} are not all numeric 1-D; use lerobot's writer")
        self.repo_id = repo_id
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=False)
        all_features = {**{k: dict(v) for k, v in features.items()}, **DEFAULT_FEATURES}
        validate_feature_names(all_features)
        self.features = all_features
        self.info = create_empty_dataset_info(
            CODEBASE_VERSION,
            fps,
            all_features,
            False,
            robot_type,
            chunks_size,
            data_files_size_in_mb,
            None,
        )
        self.schema = hf_arrow_schema(all_features)
        self.hf_keys = list(self.schema.names)
        self.tasks: Any = None  # pandas DataFrame of task_index by task, as lerobot keeps it
        self._task_index: dict[str, int] = {}
        self._fold = StatsFold()
        self.cpu_seconds = dict.fromkeys(("data", "statistics", "fold", "rows"), 0.0)
        """CPU seconds of this process spent so far writing the frames (``data``), computing the
        episodes' statistics, folding them into the dataset's (``fold``, serial by nature: lerobot's
        order) and writing ``meta/episodes`` rows and the other ``meta/`` files (``rows``)."""
        # data file state (LeRobotDataset._save_episode_data)
        self._writer: pq.ParquetWriter | None = None
        self._data_chunk = 0
        self._data_file = 0
        self._frames = 0
        self._file_start_frame = 0
        # meta/episodes (LeRobotDatasetMetadata._save_episode_metadata), written batch by batch
        # episodes whose statistics (and so whose meta/episodes row) are not computed yet: their row
        # parts and their frames; a batch's rows are written as soon as its statistics are computed, so
        # what is held stays bounded however many episodes the dataset has
        self._episodes: list[tuple[int, str, int, dict[str, int], Mapping[str, Any]]] = []
        self._pending: list[dict[str, np.ndarray]] = []
        self._pending_frames = 0
        self._extra_names: list[str] | None = None  # the extra columns, fixed by the first episode
        self._meta_writer: pq.ParquetWriter | None = None
        self._meta_buffer: list[dict[str, Any]] = []
        self._latest_meta: dict[str, Any] | None = None

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])

    def _save_tasks(self, task: str) -> None:
        import pandas as pd

        if self.tasks is None:
            self.tasks = pd.DataFrame({"task_index": range(1)}, index=[task])
        elif task not in self.tasks.index:
            self.tasks.loc[task] = len(self.tasks)
        self._task_index[task] = int(self.tasks.loc[task].task_index)

    def write_episode(
        self,
        task: str,
        columns: Mapping[str, np.ndarray],
        timestamps: np.ndarray | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """One episode of ``n`` frames: ``columns`` by feature, ``(n, *shape)`` of its dtype (checked by
        the caller); ``timestamps`` each row's (default ``frame_index / fps``). ``extra``: more
        ``meta/episodes`` columns of this episode, appended after lerobot's own in its row, as if
        lerobot's ``save_episode`` had been handed them in its ``episode_metadata``; every episode must
        give the same names, in the same order, with values ``pyarrow.Table.from_pydict`` types as
        wanted. The frames are written now; the episode's row of ``meta/episodes`` (with its
        statistics) once the statistics of its batch of episodes are computed."""
        extra = dict(extra or {})
        names = list(extra)
        if self._extra_names is None:
            self._extra_names = names
        elif names != self._extra_names:
            raise ValueError(
                f"episode {self.total_episodes}: extra episode columns {names}; the first episode "
                f"gave {self._extra_names} (every episode must give the same, in the same order)"
            )
        n = len(next(iter(columns.values())))
        fps = int(self.info["fps"])
        episode_index = self.total_episodes
        if task not in self._task_index:
            self._save_tasks(task)
        buffer: dict[str, np.ndarray] = {}
        for key in self.features:  # lerobot's episode buffer, in feature order
            if key == "timestamp":
                buffer[key] = (
                    np.arange(n, dtype=np.float64) / fps
                    if timestamps is None
                    else np.asarray(timestamps, dtype=np.float64)
                )
            elif key == "frame_index":
                buffer[key] = np.arange(n, dtype=np.int64)
            elif key == "episode_index":
                buffer[key] = np.full((n,), episode_index)
            elif key == "index":
                buffer[key] = np.arange(self._frames, self._frames + n)
            elif key == "task_index":
                buffer[key] = np.full((n,), self._task_index[task], dtype=np.int64)
            else:
                buffer[key] = np.array(columns[key], order="C")  # a copy, as lerobot's np.stack
        t0 = time.process_time()
        metadata = self._save_data(buffer, n)
        self.cpu_seconds["data"] += time.process_time() - t0
        self._episodes.append((episode_index, task, n, metadata, extra))
        self._pending.append(buffer)
        self._pending_frames += n
        self.info["total_episodes"] += 1
        self.info["total_frames"] += n
        self.info["total_tasks"] = len(self.tasks)
        self.info["splits"] = {"train": f"0:{self.info['total_episodes']}"}
        if len(self._pending) >= STATS_BATCH or self._pending_frames >= STATS_BATCH_FRAMES:
            self._compute_stats()

    def _compute_stats(self) -> None:
        """Statistics of the episodes written since the last call, folded into the dataset's in
        episode order as ``save_episode`` folds them (``aggregate_stats([stats, episode_stats])``),
        and those episodes' ``meta/episodes`` rows, buffered and flushed as lerobot's ``save_episode``
        buffers and flushes them (the file-size rule reads only the ``meta/episodes`` files, so the
        rows written here are those lerobot writes, whenever the data files are written)."""
        seconds, t0 = self.cpu_seconds, time.process_time()
        stats_of = self._pending_stats()
        t1 = time.process_time()
        seconds["statistics"] += t1 - t0
        for (episode_index, task, n, metadata, extra), stats in zip(self._episodes, stats_of, strict=True):
            self._fold.add(stats)
            t2 = time.process_time()
            seconds["fold"] += t2 - t1
            self._save_metadata(episode_index, task, n, metadata, stats, extra)
            t1 = time.process_time()
            seconds["rows"] += t1 - t2
        self._episodes.clear()
        self._pending.clear()
        self._pending_frames = 0

    def _pending_stats(self) -> list[dict[str, dict[str, np.ndarray]]]:
        """The statistics of the episodes written since the last :meth:`_compute_stats`, in order
        (a subclass that knows some of them already computes only the rest)."""
        return episode_stats(self._pending)

    def _table(self, buffer: Mapping[str, np.ndarray]) -> pa.Table:
        arrays = []
        for key in self.hf_keys:
            typ = self.schema.field(key).type
            value = buffer[key]
            if pa.types.is_fixed_size_list(typ):
                flat = pa.array(value.reshape(-1), type=typ.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, type=typ))
            else:
                arrays.append(pa.array(value.reshape(-1).astype(typ.to_pandas_dtype(), copy=False), typ))
        return pa.Table.from_arrays(arrays, schema=self.schema)

    def _save_data(self, buffer: Mapping[str, np.ndarray], n: int) -> dict[str, int]:
        from tasks.dataset.lerobot_v3 import get_file_size_in_mb, update_chunk_file_indices

        if self._writer is not None:  # lerobot's rule for starting a new data file
            latest = self.root / self.info["data_path"].format(
                chunk_index=self._data_chunk, file_index=self._data_file
            )
            size = get_file_size_in_mb(latest)
            in_file = self._frames - self._file_start_frame
            per_frame = size / in_file if in_file > 0 else 0
            if size + per_frame * n >= self.info["data_files_size_in_mb"]:
                self._data_chunk, self._data_file = update_chunk_file_indices(
                    self._data_chunk, self._data_file, self.info["chunks_size"]
                )
                self._writer.close()
                self._writer = None
                self._file_start_frame = self._frames
        path = self.root / self.info["data_path"].format(
            chunk_index=self._data_chunk, file_index=self._data_file
        )
        table = self._table(buffer)
        if self._writer is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._writer = pq.ParquetWriter(
                path, schema=table.schema, compression="snappy", use_dictionary=True
            )
        self._writer.write_table(table)
        metadata = {
            "data/chunk_index": self._data_chunk,
            "data/file_index": self._data_file,
            "dataset_from_index": self._frames,
            "dataset_to_index": self._frames + n,
        }
        self._frames += n
        return metadata

    def _save_metadata(
        self,
        episode_index: int,
        task: str,
        n: int,
        metadata: Mapping[str, int],
        stats: Mapping[str, Mapping[str, np.ndarray]],
        extra: Mapping[str, Any],
    ) -> None:
        from tasks.dataset.lerobot_v3 import (
            DEFAULT_EPISODES_PATH,
            get_file_size_in_mb,
            update_chunk_file_indices,
        )

        row: dict[str, Any] = {"episode_index": episode_index, "tasks": [task], "length": n}
        row.update(metadata)
        row.update(  # flatten_dict({"stats": stats})
            {f"stats/{k}/{name}": v for k, st in stats.items() for name, v in st.items()}
        )
        latest = self._latest_meta
        if latest is None:
            chunk, file = 0, 0
            row["dataset_from_index"] = 0
            row["dataset_to_index"] = n
        else:
            chunk = latest["meta/episodes/chunk_index"]
            file = latest["meta/episodes/file_index"]
            path = (
                self.root / DEFAULT_EPISODES_PATH.format(chunk_index=chunk, file_index=file)
                if self._meta_writer is None
                else Path(self._meta_writer.where)
            )
            if path.exists():  # lerobot's rule (it divides by the latest episode's index, as here)
                size = get_file_size_in_mb(path)
                per_frame = size / latest["episode_index"] if latest["episode_index"] > 0 else 0.0
                if size + per_frame * n >= self.info["data_files_size_in_mb"]:
                    self._flush_metadata()
                    chunk, file = update_chunk_file_indices(chunk, file, self.info["chunks_size"])
                    self._close_metadata()
            row["dataset_from_index"] = latest["dataset_to_index"]
            row["dataset_to_index"] = latest["dataset_to_index"] + n
        row["meta/episodes/chunk_index"] = chunk
        row["meta/episodes/file_index"] = file
        row.update(extra)  # where attach_reference_videos used to append them
        self._meta_buffer.append(row)
        self._latest_meta = row
        if len(self._meta_buffer) >= METADATA_BUFFER_SIZE:
            self._flush_metadata()

    def _flush_metadata(self) -> None:
        from tasks.dataset.lerobot_v3 import DEFAULT_EPISODES_PATH

        if not self._meta_buffer:
            return
        table = _rows_table(self._meta_buffer)
        if self._meta_writer is None:
            first = self._meta_buffer[0]
            path = self.root / DEFAULT_EPISODES_PATH.format(
                chunk_index=first["meta/episodes/chunk_index"], file_index=first["meta/episodes/file_index"]
            )
            path.parent.mkdir(parents=True, exist_ok=True)
            self._meta_writer = pq.ParquetWriter(
                path, schema=table.schema, compression="snappy", use_dictionary=True
            )
        self._meta_writer.write_table(table)
        self._meta_buffer.clear()

    def _close_metadata(self) -> None:
        self._flush_metadata()
        if self._meta_writer is not None:
            self._meta_writer.close()
            self._meta_writer = None

    def finalize(self) -> None:
        """Close the Parquet files and write the last ``meta/episodes`` rows, ``meta/tasks.parquet``,
        ``info.json`` and ``stats.json`` (with sorted keys: no :func:`tasks.dataset.writer.canonical_stats`
        needed)."""
        from tasks.dataset.lerobot_v3 import STATS_PATH, serialize_dict, write_info, write_tasks

        self._close_data()
        self._compute_stats()  # the last batch's statistics and rows
        t0 = time.process_time()
        self._close_metadata()
        if self.tasks is not None:
            write_tasks(self.tasks, self.root)
        write_info(self.info, self.root)
        total = self._fold.result()
        if total is not None:  # lerobot's write_stats, then canonical_stats' sorted keys
            text = json.dumps(serialize_dict(total), indent=4, sort_keys=True)
            (self.root / STATS_PATH).write_text(text)
        self.cpu_seconds["rows"] += time.process_time() - t0

    def _close_data(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def close(self) -> None:
        """Close the open Parquet writers after a failure (nothing more is written); idempotent."""
        self._close_data()
        self._meta_buffer.clear()
        if self._meta_writer is not None:
            self._meta_writer.close()
            self._meta_writer = None
