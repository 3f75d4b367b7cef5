"""Read LeRobot datasets from disk, episode by episode, in both layouts users have.

* v2.1: ``meta/episodes.jsonl`` and one Parquet file per episode
  (``data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet``), one MP4 per episode and camera.
* v3.0: ``meta/episodes/chunk-*/file-*.parquet`` and chunked data files shared by many episodes;
  an episode's rows are found through its ``data/chunk_index``, ``data/file_index`` and
  ``dataset_from_index`` / ``dataset_to_index``.

Only numeric columns are read, with pyarrow, a file at a time: iterating a dataset of 10,000 episodes
holds one data file's selected columns in memory, never the whole dataset. Frames are never decoded
here; videos are only located (and checked for existence).

    reader = DatasetReader(Path("~/datasets/g1_pick_bottle").expanduser())
    for ep in reader.iter_episodes():
        ep.action  # (T, D) float32
"""

from __future__ import annotations

import json
import logging
import math
import warnings
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tasks.dataset.info import (
    ACTION,
    ENV_STATE,
    NUMERIC_COLUMNS,
    STATE,
    SUPPORTED_VERSIONS,
    VELOCITY,
    DatasetError,
    DatasetInfo,
    Episode,
    EpisodeMeta,
    Feature,
    MissingVideoWarning,
    VideoRef,
    gripper_dims,
    load_info,
)

log = logging.getLogger(__name__)

__all__ = [  # the metadata model moved to tasks.dataset.info; importers of this module keep working
    "ACTION",
    "ENV_STATE",
    "NUMERIC_COLUMNS",
    "STATE",
    "SUPPORTED_VERSIONS",
    "VELOCITY",
    "DatasetError",
    "DatasetInfo",
    "DatasetReader",
    "Episode",
    "EpisodeMeta",
    "Feature",
    "MissingVideoWarning",
    "VideoRef",
    "gripper_dims",
    "load_info",
]


class DatasetReader:
    """Episode-by-episode access to a LeRobot dataset (v2.1 or v3.0) on disk."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.info = load_info(self.root)
        self._episodes: dict[int, EpisodeMeta] | None = None
        self._warned_videos = False

    # -- metadata ---------------------------------------------------------------------------------
    @property
    def episodes(self) -> dict[int, EpisodeMeta]:
        if self._episodes is None:
            if self.info.codebase_version == "v3.0":
                episodes, where = self._episodes_v3(), "meta/episodes/"
            else:
                episodes, where = self._episodes_v2(), "meta/episodes.jsonl"
            if not episodes:
                raise DatasetError(
                    f"{self.root / where}: lists no episodes (meta/info.json says total_episodes "
                    f"{self.info.total_episodes}); an empty dataset has nothing to label or compile"
                )
            self._episodes = episodes
        return self._episodes

    def problems(self) -> list[str]:
        """Where the episode metadata disagrees with ``meta/info.json``'s totals (an episode cut or lost
        from ``meta/episodes``), one line each; ``espada info`` prints them."""
        lengths = [m.length for m in self.episodes.values()]
        out = []
        if self.info.total_episodes and len(lengths) != self.info.total_episodes:
            out.append(
                f"{self.root}: the episode metadata lists {len(lengths)} episodes but meta/info.json says "
                f"total_episodes {self.info.total_episodes}"
            )
        if self.info.total_frames and sum(lengths) != self.info.total_frames:
            out.append(
                f"{self.root}: the episodes' lengths sum to {sum(lengths)} frames but meta/info.json says "
                f"total_frames {self.info.total_frames} (an episode length cut or changed in the metadata?)"
            )
        return out

    @property
    def episode_indices(self) -> list[int]:
        return sorted(self.episodes)

    def episode(self, episode_index: int) -> EpisodeMeta:
        try:
            return self.episodes[episode_index]
        except KeyError:
            raise DatasetError(
                f"{self.root}: episode {episode_index} does not exist; the dataset has episodes "
                f"{_ranges(self.episode_indices)}"
            ) from None

    def _episodes_v2(self) -> dict[int, EpisodeMeta]:
        path = self.root / "meta" / "episodes.jsonl"
        if not path.is_file():
            raise DatasetError(
                f"{path}: missing; a {self.info.codebase_version} dataset lists its episodes there"
            )
        chunks_size = int(json.loads((self.root / "meta" / "info.json").read_text()).get("chunks_size", 1000))
        out: dict[int, EpisodeMeta] = {}
        for lineno, line in enumerate(path.read_text().splitlines(), start=1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                idx = int(rec["episode_index"])
                length = int(rec["length"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
                raise DatasetError(f"{path}:{lineno}: expected episode_index and length ({exc})") from exc
            chunk = idx // chunks_size
            data_file = self.root / self.info.data_path.format(episode_chunk=chunk, episode_index=idx)
            videos = {}
            if self.info.video_path:
                for cam in self.info.video_cameras:
                    vp = self.info.video_path.format(episode_chunk=chunk, video_key=cam, episode_index=idx)
                    videos[cam] = VideoRef(cam, self.root / vp)
            out[idx] = EpisodeMeta(idx, length, tuple(rec.get("tasks", ())), data_file, videos=videos)
        return out

    def _episodes_v3(self) -> dict[int, EpisodeMeta]:
        meta_dir = self.root / "meta" / "episodes"
        files = sorted(meta_dir.glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetError(
                f"{meta_dir}: no chunk-*/file-*.parquet; a v3.0 dataset lists its episodes there"
            )
        out: dict[int, EpisodeMeta] = {}
        cams = self.info.video_cameras
        for f in files:
            schema = pq.read_schema(f)
            wanted = [
                "episode_index",
                "length",
                "tasks",
                "data/chunk_index",
                "data/file_index",
                "dataset_from_index",
                "dataset_to_index",
            ]
            for cam in cams:
                wanted += [
                    f"videos/{cam}/chunk_index",
                    f"videos/{cam}/file_index",
                    f"videos/{cam}/from_timestamp",
                    f"videos/{cam}/to_timestamp",
                ]
            missing = [c for c in wanted[:7] if c not in schema.names]
            if missing:
                raise DatasetError(f"{f}: missing episode metadata column(s) {missing}")
            table = pq.read_table(f, columns=[c for c in wanted if c in schema.names]).to_pydict()
            for i, idx in enumerate(table["episode_index"]):
                data_file = self.root / self.info.data_path.format(
                    chunk_index=table["data/chunk_index"][i], file_index=table["data/file_index"][i]
                )
                videos = {}
                for cam in cams:
                    key = f"videos/{cam}/chunk_index"
                    if key in table and self.info.video_path:
                        vp = self.info.video_path.format(
                            video_key=cam,
                            chunk_index=table[key][i],
                            file_index=table[f"videos/{cam}/file_index"][i],
                        )
                        videos[cam] = VideoRef(
                            cam,
                            self.root / vp,
                            float(table[f"videos/{cam}/from_timestamp"][i]),
                            float(table[f"videos/{cam}/to_timestamp"][i]),
                        )
                out[int(idx)] = EpisodeMeta(
                    int(idx),
                    int(table["length"][i]),
                    tuple(table["tasks"][i] or ()),
                    data_file,
                    int(table["dataset_from_index"][i]),
                    int(table["dataset_to_index"][i]),
                    videos,
                )
        return out

    def missing_videos(self) -> dict[int, list[str]]:
        """Episodes whose listed videos are absent on disk, with the cameras missing."""
        return {i: m.missing_videos for i, m in self.episodes.items() if m.missing_videos}

    def warn_missing_videos(self) -> None:
        """Warn once, naming how many listed videos are absent (fine unless a stage needs frames)."""
        if self._warned_videos:
            return
        self._warned_videos = True
        missing = self.missing_videos()
        if missing:
            n = sum(len(v) for v in missing.values())
            first = next(iter(missing))
            warnings.warn(
                f"{self.root}: {n} video file(s) listed in meta/info.json are absent (episodes "
                f"{_ranges(sorted(missing))}; e.g. {self.episodes[first].videos[missing[first][0]].path}). "
                "Stages that need frames will skip or fail on those episodes.",
                MissingVideoWarning,
                stacklevel=2,
            )

    def video(self, episode_index: int, camera: str) -> VideoRef:
        """The video of one camera of one episode; raises naming the path when it is absent."""
        meta = self.episode(episode_index)
        if camera not in meta.videos:
            raise DatasetError(
                f"{self.root}: episode {episode_index} has no video for camera {camera!r}; "
                f"cameras: {list(meta.videos)}"
            )
        ref = meta.videos[camera]
        if not ref.exists:
            raise DatasetError(
                f"{ref.path}: video of episode {episode_index}, camera {camera!r} is listed in "
                "meta/info.json but absent on disk"
            )
        return ref

    # -- data -------------------------------------------------------------------------------------
    def read_episode(self, episode_index: int) -> Episode:
        meta = self.episode(episode_index)
        return next(self._read_file(meta.data_file, [meta]))

    def iter_episodes(self, episodes: Iterable[int] | None = None) -> Iterator[Episode]:
        """Yield episodes in order, reading each data file once (bounded memory)."""
        metas = [
            self.episode(i) for i in (sorted(episodes) if episodes is not None else self.episode_indices)
        ]
        by_file: dict[Path, list[EpisodeMeta]] = {}
        for m in metas:
            by_file.setdefault(m.data_file, []).append(m)
        for data_file, group in by_file.items():
            yield from self._read_file(data_file, group)

    def _columns(self, path: Path) -> list[str]:
        try:
            names = pq.read_schema(path).names
        except (pa.ArrowInvalid, OSError) as exc:
            size = path.stat().st_size if path.exists() else 0
            raise DatasetError(
                f"{path}: not a readable Parquet file ({size} bytes; {' '.join(str(exc).split())}); "
                "expected the episode's data table (truncated or empty?)"
            ) from None
        cols = ["episode_index", "frame_index", "timestamp"]
        missing = [c for c in [*cols, ACTION, STATE] if c not in names]
        if missing:
            raise DatasetError(f"{path}: missing column(s) {missing}")
        return cols + [c for c in NUMERIC_COLUMNS if c in names and c in self.info.features]

    def _read_file(self, path: Path, metas: Sequence[EpisodeMeta]) -> Iterator[Episode]:
        if not path.is_file():
            ep = metas[0].episode_index
            raise DatasetError(f"{path}: data file of episode {ep} is listed in the metadata but absent")
        cols = self._columns(path)
        try:
            table = pq.read_table(path, columns=cols)
        except (pa.ArrowInvalid, OSError) as exc:
            raise DatasetError(f"{path}: cannot read the data table ({' '.join(str(exc).split())})") from None
        if len(metas) == 1 and metas[0].dataset_from_index is None:
            others = sorted(set(table.column("episode_index").to_pylist()) - {metas[0].episode_index})
            if others:
                raise DatasetError(
                    f"{path}: column 'episode_index' holds episode(s) {others[:10]}; this file is episode "
                    f"{metas[0].episode_index}'s (expected only {metas[0].episode_index})"
                )
            yield self._episode_from(table, metas[0], path)
            return
        ep_col = table.column("episode_index").to_numpy()
        contiguous = bool(ep_col.size == 0 or (np.diff(ep_col) >= 0).all())
        for meta in metas:
            if contiguous:  # lerobot writes episodes in order: zero-copy slices
                lo = int(np.searchsorted(ep_col, meta.episode_index, side="left"))
                hi = int(np.searchsorted(ep_col, meta.episode_index, side="right"))
                part = table.slice(lo, hi - lo)
            else:
                part = table.take(pa.array(np.flatnonzero(ep_col == meta.episode_index)))
            if part.num_rows == 0:
                raise DatasetError(f"{path}: episode {meta.episode_index} is listed here but has no rows")
            yield self._episode_from(part, meta, path)

    def _array(self, table: pa.Table, name: str, meta: EpisodeMeta, path: Path) -> np.ndarray:
        col = table.column(name).combine_chunks()
        expected = self.info.dim(name)
        if (
            pa.types.is_fixed_size_list(col.type)
            or pa.types.is_list(col.type)
            or pa.types.is_large_list(col.type)
        ):
            values = col.flatten().to_numpy(zero_copy_only=False)
            if values.size != len(col) * expected:
                widths = sorted(set(np.asarray(col.value_lengths()).tolist()))
                raise DatasetError(
                    f"{path}: episode {meta.episode_index}, column {name!r}: rows have {widths} values, "
                    f"expected shape {list(self.info.features[name].shape)} from meta/info.json"
                )
            arr = values.reshape(len(col), expected)
        else:
            if expected != 1:
                raise DatasetError(
                    f"{path}: episode {meta.episode_index}, column {name!r} is scalar, "
                    f"expected shape {list(self.info.features[name].shape)}"
                )
            arr = col.to_numpy(zero_copy_only=False).reshape(-1, 1)
        arr = arr.astype(np.float32, copy=False)
        if name in (ACTION, STATE) and not np.isfinite(arr).all():
            bad_row, bad_dim = np.argwhere(~np.isfinite(arr))[0]
            raise DatasetError(
                f"{path}: episode {meta.episode_index}, column {name!r} has non-finite values "
                f"(first at frame {int(table.column('frame_index')[int(bad_row)].as_py())}, dim {int(bad_dim)}); "
                "expected finite floats"
            )
        return arr

    def _episode_from(self, table: pa.Table, meta: EpisodeMeta, path: Path) -> Episode:
        frame_index = table.column("frame_index").to_numpy()
        order = np.argsort(frame_index, kind="stable")
        if not np.array_equal(order, np.arange(order.size)):
            table = table.take(pa.array(order))
            frame_index = frame_index[order]
        ep = meta.episode_index
        dup = np.unique(frame_index[1:][frame_index[1:] == frame_index[:-1]])
        if dup.size:
            raise DatasetError(
                f"{path}: episode {ep}, column 'frame_index': frame(s) {_ranges(dup.tolist())} appear more than "
                "once; expected each frame once"
            )
        expected = np.arange(meta.length)
        if frame_index.size != meta.length or not np.array_equal(frame_index, expected):
            missing = np.setdiff1d(expected, frame_index)
            extra = np.setdiff1d(frame_index, expected)
            what = []
            if missing.size:
                what.append(f"frame(s) {_ranges(missing.tolist())} missing")
            if extra.size:
                what.append(f"frame(s) {_ranges(extra.tolist())} beyond the episode")
            raise DatasetError(
                f"{path}: episode {ep}, column 'frame_index': {table.num_rows} rows ({'; '.join(what)}); expected "
                f"frames 0..{meta.length - 1} (length {meta.length} in the episode metadata)"
            )
        timestamp = table.column("timestamp").to_numpy().astype(np.float64)
        if timestamp.size > 1:
            step = float(np.median(np.diff(timestamp)))
            if not math.isfinite(step) or abs(step * self.info.fps - 1.0) > 0.05:
                raise DatasetError(
                    f"{path}: episode {ep}, column 'timestamp' advances by {step:.6g} s per frame "
                    f"({1 / step if step > 0 else float('nan'):.4g} fps) but meta/info.json says fps "
                    f"{self.info.fps:g}; expected 1/fps = {1 / self.info.fps:.6g} s"
                )
        names = table.column_names
        return Episode(
            meta=meta,
            fps=self.info.fps,
            frame_index=frame_index.astype(np.int64),
            timestamp=timestamp,
            action=self._array(table, ACTION, meta, path),
            state=self._array(table, STATE, meta, path),
            env_state=self._array(table, ENV_STATE, meta, path) if ENV_STATE in names else None,
            velocity=self._array(table, VELOCITY, meta, path) if VELOCITY in names else None,
        )

    # -- summary ----------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        lengths = [m.length for m in self.episodes.values()]
        missing = self.missing_videos()
        return {
            "root": str(self.root),
            "codebase_version": self.info.codebase_version,
            "robot_type": self.info.robot_type,
            "episodes": len(lengths),
            "frames": int(sum(lengths)),
            "fps": self.info.fps,
            "episode_length": {
                "min": int(min(lengths)) if lengths else 0,
                "mean": float(np.mean(lengths)) if lengths else 0.0,
                "max": int(max(lengths)) if lengths else 0,
            },
            "features": {
                k: {"dtype": f.dtype, "shape": list(f.shape)} for k, f in self.info.features.items()
            },
            "cameras": list(self.info.cameras),
            "missing_videos": {
                cam: sorted(i for i, c in missing.items() if cam in c)
                for cam in self.info.video_cameras
                if any(cam in c for c in missing.values())
            },
            "tasks": sorted({t for m in self.episodes.values() for t in m.tasks}),
            "problems": self.problems(),
        }


def _ranges(indices: Sequence[int]) -> str:
    """Compact '0-3, 7, 9-12' rendering of sorted integers (for messages)."""
    if not indices:
        return "(none)"
    out, start, prev = [], indices[0], indices[0]
    for i in [*list(indices[1:]), None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}-{prev}" if prev != start else f"{start}")
        if i is not None:
            start = prev = i
    return ", ".join(out)
