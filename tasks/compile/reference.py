"""``compile.video: reference``: the compiled dataset's cameras are the source videos themselves.

No frame is decoded or encoded. Stock lerobot (0.4.4) decodes the frame of a row at
``episode["videos/<cam>/from_timestamp"] + row["timestamp"]`` in the episode's video file
(``LeRobotDataset._query_videos``), and the frames of a delta-timestamp query through the queried rows'
own ``timestamp`` (``_get_query_timestamps``). So a compiled replica whose rows keep their source
frames' ``timestamp`` and whose episode metadata points at the source episode's video file and
``from_timestamp`` returns, for every kept frame, the source frame itself, bit for bit.
``tests/tasks/test_compile_video.py`` fails if a lerobot upgrade changes that.

:func:`plan_reference_videos` works out, for the compiled episodes and their source episodes, which
source video files are linked where and the episode columns that point into them; then, around the
writing of the state/action part of the dataset (with the rows' source timestamps):

1. the ``meta/episodes`` columns ``videos/<cam>/{chunk_index,file_index,from_timestamp,to_timestamp}``
   and the per-episode ``stats/<cam>/*`` (the source episode's, with the replica's frame count) are
   written with the episode rows by the direct writer, as each episode is written
   (:class:`ReferencePlanner`: nothing per compiled episode is held), or appended to the files
   afterwards when lerobot's writer wrote them;
2. :func:`attach_reference_videos` puts every source video file a compiled episode uses at
   ``videos/<cam>/chunk-XXX/file-YYY.mp4`` as an independent file (a copy-on-write reflink where the
   file system has one, else a copy; never a hard link or a symlink, so no write to the compiled
   dataset can reach the source, and the folder stays self-contained for ``push_to_hub`` and DVC,
   whose cache stores each video once; :func:`clone_or_copy` says why), adds the camera features (shape, names and the source's video ``info``) and
   lerobot's v3.0 ``video_path`` template to ``meta/info.json``, and the camera's aggregated
   statistics to ``meta/stats.json`` (what policies normalise images with).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tasks.atomic import atomic_path
from tasks.dataset.reader import DatasetReader, VideoRef
from tasks.errors import InputError

VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
STAT_KEYS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")


FICLONE = 0x40049409
"""Linux ``ioctl`` that makes ``dst`` share ``src``'s extents copy-on-write (``linux/fs.h``)."""


def clone_or_copy(src: Path, dst: Path) -> str:
    """Put an independent copy of ``src`` at ``dst``: a reflink where the file system has one, else a copy.

    Returns ``"reflink"`` or ``"copy"``. Either way no write to ``dst`` can reach ``src``'s bytes,
    which is the guarantee a compiled dataset gives its source (``docs/compile-safety.md``). The
    choice is DVC's own default (``cache.type: reflink,copy``), and for the same reasons:

    - a hard link is the same inode, so any in-place writer (``ffmpeg -y``, a re-encode script,
      ``dvc unprotect``) corrupts the only copy of the source dataset;
    - making that hard link read-only (how DVC protects its cache) needs a ``chmod`` of the
      *user's* source file, which this project did not write, changes the source's mode for every
      other tool, and does not stop root (lab GPU containers often run as root) or an owner's
      ``chmod u+w``;
    - a symlink breaks the folder's self-containment (``push_to_hub``, DVC's cache, a ``cp -r``),
      and a write through it reaches the source all the same.

    A reflink (btrfs, XFS, bcachefs, APFS-like Linux file systems with ``FICLONE``) costs no space
    and no time; elsewhere the copy costs the video bytes once more on disk (DVC's cache still
    stores identical files once).
    """
    import fcntl

    dst.parent.mkdir(parents=True, exist_ok=True)
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        try:
            fcntl.ioctl(fout.fileno(), FICLONE, fin.fileno())
            how = "reflink"
        except OSError:
            shutil.copyfileobj(fin, fout, 16 << 20)
            how = "copy"
    shutil.copystat(src, dst)
    return how


def source_camera_stats(reader: DatasetReader, camera: str) -> dict[int, dict[str, np.ndarray]]:
    """Per source episode, lerobot's statistics of ``camera`` (v3.0: ``meta/episodes``; v2.1:
    ``meta/episodes_stats.jsonl``); episodes without them are absent."""
    out: dict[int, dict[str, np.ndarray]] = {}
    root = reader.root
    if reader.info.codebase_version == "v3.0":
        for f in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            names = pq.read_schema(f).names
            cols = [f"stats/{camera}/{k}" for k in STAT_KEYS if f"stats/{camera}/{k}" in names]
            if not cols:
                continue
            t = pq.read_table(f, columns=["episode_index", *cols]).to_pydict()
            for i, ep in enumerate(t["episode_index"]):
                out[int(ep)] = {c.rsplit("/", 1)[1]: np.asarray(t[c][i], dtype=np.float64) for c in cols}
    else:
        path = root / "meta" / "episodes_stats.jsonl"
        if path.is_file():
            for line in path.read_text().splitlines():
                if not line.strip():
                    continue
                rec = json.loads(line)
                stats = (rec.get("stats") or {}).get(camera)
                if stats:
                    out[int(rec["episode_index"])] = {
                        k: np.asarray(v, dtype=np.float64) for k, v in stats.items()
                    }
    return out


@dataclass(frozen=True)
class ReferencePlan:
    """What :func:`attach_reference_videos` adds to a compiled dataset, computed before it is written."""

    links: dict[str, dict[Path, tuple[int, int]]]
    """Per camera, each source video file and its ``(chunk_index, file_index)`` in the compiled dataset."""
    features: dict[str, dict[str, Any]]
    """The camera features of ``meta/info.json``."""
    columns: dict[str, list[Any]]
    """``videos/<cam>/*`` columns of ``meta/episodes``, one value per compiled episode."""
    stats: dict[str, list[dict[str, np.ndarray]]]
    """Per camera with source statistics, each compiled episode's ``stats/<cam>/*``."""

    def episode_columns(self) -> dict[str, list[Any]]:
        """Every column :func:`attach_reference_videos` appends to ``meta/episodes``, in its order, as
        ``pyarrow`` infers them from Python lists (what the direct writer writes)."""
        out = dict(self.columns)
        for cam, rows in self.stats.items():
            for key in STAT_KEYS:
                if key in rows[0]:
                    out[f"stats/{cam}/{key}"] = [r[key].tolist() for r in rows]
        return out


class ReferencePlanner:
    """:func:`plan_reference_videos` one compiled episode at a time, in order, so that a writer can put
    each episode's ``meta/episodes`` columns in its row as it writes it (nothing per episode is held
    but its source episode and frame count): :meth:`add` per compiled episode, then :meth:`plan`.

    A camera's per-episode statistics are written when every one of ``candidates`` (the source
    episodes that may be compiled; default: those added) has them in the source dataset."""

    def __init__(
        self,
        reader: DatasetReader,
        cameras: Sequence[str],
        chunks_size: int = 1000,
        candidates: Sequence[int] | None = None,
    ) -> None:
        src_info = json.loads((reader.root / "meta" / "info.json").read_text())
        self.reader = reader
        self.cameras = list(cameras)
        self.chunks_size = chunks_size
        self._fps = float(reader.info.fps)
        self.links: dict[str, dict[Path, tuple[int, int]]] = {cam: {} for cam in cameras}
        self.features: dict[str, dict[str, Any]] = {}
        self._per_source: dict[str, dict[int, dict[str, np.ndarray]]] = {}
        for cam in cameras:
            self._per_source[cam] = source_camera_stats(reader, cam)
            feature = dict(src_info["features"][cam])
            self.features[cam] = {
                "dtype": "video",
                "shape": list(feature["shape"]),
                "names": feature.get("names") or ["height", "width", "channels"],
                "info": feature.get("info") or {"video.fps": reader.info.fps},
            }
        # the cameras whose per-episode statistics are written, once known (from the candidates)
        self._stats_cameras = None if candidates is None else self._with_stats(candidates)
        self.sources: list[int] = []
        self.lengths: list[int] = []
        self._listed: tuple[int | None, dict[str, dict[str, Any]]] = (None, {})

    def _with_stats(self, episodes: Sequence[int]) -> list[str]:
        return [cam for cam in self.cameras if all(ep in self._per_source[cam] for ep in episodes)]

    def _slot(self, cam: str, ref: VideoRef) -> tuple[int, int]:
        slots = self.links[cam]
        if ref.path not in slots:  # (chunk_index, file_index) of each source file, in first-use order
            k = len(slots)
            slots[ref.path] = (k // self.chunks_size, k % self.chunks_size)
        return slots[ref.path]

    def add(self, source: int, length: int, columns: bool = True) -> dict[str, Any]:
        """The next compiled episode (from source episode ``source``, ``length`` frames): its
        ``meta/episodes`` columns, in :meth:`ReferencePlan.episode_columns`' order and types (with
        ``columns=False``, only its links are planned; nothing is returned)."""
        self.sources.append(source)
        self.lengths.append(length)
        out: dict[str, Any] = {}
        for cam in self.cameras:
            ref = self.reader.video(source, cam)
            chunk, file = self._slot(cam, ref)
            if not columns:
                continue
            start = float(ref.from_timestamp or 0.0)
            out[f"videos/{cam}/chunk_index"] = chunk
            out[f"videos/{cam}/file_index"] = file
            out[f"videos/{cam}/from_timestamp"] = start
            out[f"videos/{cam}/to_timestamp"] = (
                float(ref.to_timestamp)
                if ref.to_timestamp is not None
                else start + self.reader.episode(source).length / self._fps
            )
        if columns and self._stats_cameras is not None:  # else they are known only at the end
            if self._listed[0] != source:  # a source's replicas come one after another
                self._listed = (source, {cam: self._stats_lists(cam, source) for cam in self._stats_cameras})
            for cam, lists in self._listed[1].items():
                for key in STAT_KEYS:
                    if key == "count":
                        out[f"stats/{cam}/count"] = [float(length)]
                    elif key in lists:
                        out[f"stats/{cam}/{key}"] = lists[key]
        return out

    def _stats_lists(self, cam: str, source: int) -> dict[str, Any]:
        """A source episode's camera statistics as the Python lists written (the count aside)."""
        return {k: v.tolist() for k, v in self._per_source[cam][source].items() if k != "count"}

    def _stats_row(self, cam: str, source: int, length: int) -> dict[str, np.ndarray]:
        return {**self._per_source[cam][source], "count": np.asarray([length], dtype=np.float64)}

    def plan(self, columns: bool = True) -> ReferencePlan:
        """The plan of the episodes added (their ``videos/*`` columns too, unless ``columns`` is false:
        a writer that took them from :meth:`add` needs only the links, features and statistics)."""
        cols: dict[str, list[Any]] = {}
        if columns:
            for cam in self.cameras:
                refs = [self.reader.video(ep, cam) for ep in self.sources]
                slots = self.links[cam]
                cols[f"videos/{cam}/chunk_index"] = [slots[r.path][0] for r in refs]
                cols[f"videos/{cam}/file_index"] = [slots[r.path][1] for r in refs]
                cols[f"videos/{cam}/from_timestamp"] = [float(r.from_timestamp or 0.0) for r in refs]
                cols[f"videos/{cam}/to_timestamp"] = [
                    float(r.to_timestamp)
                    if r.to_timestamp is not None
                    else float(r.from_timestamp or 0.0) + self.reader.episode(ep).length / self._fps
                    for r, ep in zip(refs, self.sources, strict=True)
                ]
        stats_rows = {
            cam: [self._stats_row(cam, ep, n) for ep, n in zip(self.sources, self.lengths, strict=True)]
            for cam in (
                self._stats_cameras if self._stats_cameras is not None else self._with_stats(self.sources)
            )
        }
        return ReferencePlan(self.links, self.features, cols, stats_rows)


def plan_reference_videos(
    reader: DatasetReader,
    cameras: Sequence[str],
    sources: Sequence[int],
    lengths: Sequence[int],
    chunks_size: int = 1000,
) -> ReferencePlan:
    """The links, camera features and episode columns that point compiled episode ``i`` (from source
    episode ``sources[i]``, ``lengths[i]`` frames) at its source video (see the module docstring)."""
    planner = ReferencePlanner(reader, cameras, chunks_size)
    for ep, n in zip(sources, lengths, strict=True):
        planner.add(ep, n, columns=False)
    return planner.plan()


def attach_reference_videos(
    root: Path,
    reader: DatasetReader,
    cameras: Sequence[str],
    sources: Sequence[int],
    lengths: Sequence[int],
    plan: ReferencePlan | None = None,
    columns_written: bool = False,
) -> dict[str, Any]:
    """Point the compiled dataset at ``root`` to the source videos (see the module docstring).

    ``sources[i]`` is the source episode of compiled episode ``i`` and ``lengths[i]`` its frame count;
    ``plan`` is :func:`plan_reference_videos`' for them (computed here if not given). With
    ``columns_written``, the dataset's writer already wrote the plan's ``meta/episodes`` columns
    (:meth:`ReferencePlan.episode_columns`), else they are appended here.
    Returns what was linked (for the manifest's backend and the run record).
    """
    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    if plan is None:
        plan = plan_reference_videos(reader, cameras, sources, lengths, int(info.get("chunks_size", 1000)))
    linked: dict[str, Any] = {"files": 0, "bytes": 0, "copies": 0, "reflinks": 0}
    for cam in cameras:
        for path, (chunk, file) in plan.links[cam].items():
            dst = root / VIDEO_PATH.format(video_key=cam, chunk_index=chunk, file_index=file)
            how = clone_or_copy(path, dst)
            linked["files"] += 1
            linked["bytes"] += dst.stat().st_size
            linked["copies"] += how == "copy"
            linked["reflinks"] += how == "reflink"
        info["features"][cam] = plan.features[cam]
    info["video_path"] = VIDEO_PATH
    info_path.write_text(json.dumps(info, indent=4) + "\n")
    if not columns_written:
        _add_episode_columns(root, plan.columns, plan.stats)
    _add_aggregate_stats(root, plan.stats)
    linked["cameras"] = list(cameras)
    linked["stats"] = sorted(plan.stats)
    return linked


def _add_episode_columns(
    root: Path, columns: Mapping[str, list[Any]], stats: Mapping[str, list[dict[str, np.ndarray]]]
) -> None:
    """Append the video and camera-stats columns to every ``meta/episodes`` file, rows in episode order."""
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    offset = 0
    for f in files:
        t = pq.read_table(f)
        n = t.num_rows
        eps = t.column("episode_index").to_numpy()
        if not np.array_equal(eps, np.arange(offset, offset + n)):
            raise InputError(
                f"{f}: episodes are not in order {offset}..{offset + n - 1}; cannot attach the videos"
            )
        for name, values in columns.items():
            typ = pa.int64() if name.endswith("_index") else pa.float64()
            t = t.append_column(name, pa.array(values[offset : offset + n], typ))
        for cam, rows in stats.items():
            for key in STAT_KEYS:
                if key not in rows[0]:
                    continue
                vals = [r[key].tolist() for r in rows[offset : offset + n]]
                t = t.append_column(f"stats/{cam}/{key}", pa.array(vals))
        with atomic_path(f) as tmp:
            pq.write_table(t, tmp)
        offset += n


def _add_aggregate_stats(root: Path, stats: Mapping[str, list[dict[str, np.ndarray]]]) -> None:
    """The cameras' dataset-level statistics (lerobot's own aggregation) in ``meta/stats.json``."""
    if not stats:
        return
    from tasks.dataset.lerobot_v3 import aggregate_stats

    path = root / "meta" / "stats.json"
    doc = json.loads(path.read_text()) if path.is_file() else {}
    for cam, rows in stats.items():
        agg = aggregate_stats([{cam: r} for r in rows])[cam]
        doc[cam] = {k: np.asarray(v).tolist() for k, v in agg.items()}
    path.write_text(json.dumps(doc, indent=4, sort_keys=True))
