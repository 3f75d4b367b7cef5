"""Sharded compile: each shard compiles a contiguous episode range into its own part folder, and one
merge writes the LeRobot v3.0 dataset, byte for byte the files an unsharded compile writes.

A flow fans compile out (``espada run --shards N``, any task runner: threads, processes, a Dask
cluster) through the stage contract (:mod:`tasks.stages`: ``shardable``, ``merge``); the flow runs
:func:`shard_part` per shard and :func:`merge_parts` once, into the contract's staging folder, so
nothing is published until the merge has written everything::

    shard_part(StageInputs(paths, episodes=(0, 1, 2)), params, part_dir, stage_episodes=None)
    merge_parts([part_0, part_1], params, staging, backend)

What a shard does (the work that grows with the episodes): it makes the whole stage's selection, the
episodes and cameras an unsharded compile would choose (:func:`~tasks.compile.stage.select_episodes`,
:func:`~tasks.compile.stage.select_cameras` over ``stage_episodes``, so a camera missing in another
shard is dropped here too), then for its own episodes, in order, plans the RBD replicas and their
actions as :func:`~tasks.compile.stage.compile_dataset` does and writes, into its part folder:

``replicas.parquet``
    its rows of the replica index, replicas numbered from 0 within the shard (one row group per
    source episode);
``frames.parquet``
    each compiled episode's columns (state, action, env state, provenance, the row timestamps of
    reference videos), one row group per compiled episode;
``episode_stats.parquet``
    lerobot's per-episode statistics of those columns (:func:`tasks.dataset.direct_writer.episode_stats`,
    the costly part of writing), each array kept with its exact dtype and shape;
``shard.json``
    the selection, the counts and ``K'`` histograms of its episodes, and per compiled episode its
    source episode, length and task.

What the merge does (serial, linear in the frames): renumbers the replicas by the shards' replica
counts; feeds every compiled episode, in order, to the direct writer with the shard's statistics, so
only the columns the merge numbers (``episode_index``, ``index``, ``task_index``) get their statistics
computed here and the data files, ``meta/episodes``, ``stats.json`` (lerobot's episode-by-episode
aggregation, :class:`~tasks.dataset.direct_writer.StatsFold`), ``tasks.parquet`` and ``info.json``
come out of the same code as unsharded (each ``meta/episodes`` row with its video columns from a
:class:`~tasks.compile.reference.ReferencePlanner`, streamed as it is written); then the reference videos, the splits and ``compile.json``
from the summed counts. ``tests/tasks/test_compile_shards.py`` compares every file with an unsharded
compile.

Not sharded (:func:`shard_refusal`; the flow then runs compile whole): ``compile.video: reencode``
and ``compile.writer: add_frame`` (lerobot's own writer encodes or writes episode by episode), and a
lerobot version the direct writer was not checked against.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from tasks.compile.contact import contact_codes, describe, shard_facts
from tasks.compile.labels import LabelsError, load_frame_codes
from tasks.compile.reference import ReferencePlan, ReferencePlanner, attach_reference_videos
from tasks.compile.stage import (
    COMPILE_JSON,
    ENV_STATE,
    REPLICAS_FILE,
    _advancing,
    _episode_task,
    _summary,
    _Tally,
    compiled_features,
    default_repo_id,
    person_codes,
    plan_episode,
    replica_factors,
    replica_rows,
    select_cameras,
    select_episodes,
    write_splits,
)
from tasks.compile.summary import stage_metrics
from tasks.compile.targets import compiled_actions
from tasks.contract import StageInputs, StageResult
from tasks.dataset.direct_stats import episode_stats
from tasks.dataset.direct_writer import STATS_BATCH, DirectWriter, lerobot_checked
from tasks.dataset.reader import ACTION, STATE, DatasetError, DatasetReader
from tasks.errors import EspadaError
from tasks.params import Params
from tasks.progress import progress_bar
from tasks.schemas import LABELS, TableWriter

SHARD_JSON = "shard.json"
FRAMES_FILE = "frames.parquet"
STATS_FILE = "episode_stats.parquet"
RENUMBERED = ("episode_index", "index", "task_index")
"""Columns whose values depend on the episodes before a shard's: the merge computes their statistics."""
TIMESTAMP = "timestamp"


class ShardError(EspadaError, RuntimeError):
    """Shard parts that cannot be merged (missing, or made by different selections)."""


def shard_refusal(params: Params) -> str | None:
    """Why compile with these parameters cannot be sharded (``None``: it can)."""
    cp = params.compile
    if not cp.write_dataset:
        return None
    if cp.video == "reencode":
        return "compile.video is reencode: lerobot's writer encodes the kept frames episode by episode"
    if cp.writer != "bulk":
        return f"compile.writer is {cp.writer}: lerobot's writer writes the dataset episode by episode"
    if not lerobot_checked():
        return "the installed lerobot is not one the direct writer reproduces, so lerobot's writer is used"
    return None


# -- per-episode statistics, exactly ------------------------------------------------------------------
_STATS_SCHEMA = pa.schema(
    [
        ("episode", pa.int64()),
        ("feature", pa.string()),
        ("stat", pa.string()),
        ("dtype", pa.string()),
        ("shape", pa.list_(pa.int64())),
        ("scalar", pa.bool_()),
        ("data", pa.binary()),
    ]
)


def _stats_rows(first: int, stats: Sequence[Mapping[str, Mapping[str, Any]]]) -> pa.Table:
    cols: dict[str, list[Any]] = {f.name: [] for f in _STATS_SCHEMA}
    for i, episode in enumerate(stats):
        for feature, values in episode.items():
            for stat, value in values.items():
                arr = np.asarray(value)
                cols["episode"].append(first + i)
                cols["feature"].append(feature)
                cols["stat"].append(stat)
                cols["dtype"].append(arr.dtype.str)
                cols["shape"].append(list(arr.shape))
                cols["scalar"].append(isinstance(value, np.generic))
                cols["data"].append(np.ascontiguousarray(arr).tobytes())
    return pa.table(cols, schema=_STATS_SCHEMA)


def read_episode_stats(path: Path) -> list[dict[str, dict[str, Any]]]:
    """The per-episode statistics a shard wrote, with their dtypes, shapes and key order."""
    t = pq.read_table(path).to_pydict()
    out: list[dict[str, dict[str, Any]]] = []
    for ep, feature, stat, dtype, shape, scalar, data in zip(
        t["episode"], t["feature"], t["stat"], t["dtype"], t["shape"], t["scalar"], t["data"], strict=True
    ):
        while len(out) <= ep:
            out.append({})
        arr = np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
        out[ep].setdefault(feature, {})[stat] = arr[()] if scalar else arr
    return out


def _buffer(columns: Mapping[str, np.ndarray], features: Sequence[str], n: int, fps: int, ts: Any) -> dict:
    """The direct writer's episode buffer of the columns a shard knows (its order, dtypes and copies)."""
    buffer: dict[str, np.ndarray] = {}
    for key in features:
        if key == TIMESTAMP:
            buffer[key] = np.arange(n, dtype=np.float64) / fps if ts is None else np.asarray(ts, np.float64)
        elif key == "frame_index":
            buffer[key] = np.arange(n, dtype=np.int64)
        elif key not in RENUMBERED:
            buffer[key] = np.array(columns[key], order="C")
    return buffer


# -- a shard --------------------------------------------------------------------------------------------
def shard_part(
    inputs: StageInputs, params: Params, out_dir: Path, stage_episodes: Sequence[int] | None
) -> StageResult:
    """Compile ``inputs.episodes`` (this shard's range) into the part folder ``out_dir``.

    ``stage_episodes`` is the whole stage's ``--episodes`` (``None``: every labelled episode): the
    selection of episodes and cameras is made over it, as the unsharded compile makes it.
    """
    from tasks.dataset.lerobot_v3 import DEFAULT_FEATURES

    t_start = time.perf_counter()
    cp = params.compile
    dataset, labels = inputs["dataset"], inputs["labels"]
    reader = DatasetReader(dataset)
    info = reader.info
    if float(info.fps) != int(info.fps):
        raise DatasetError(f"{dataset}/meta/info.json: fps {info.fps} is not an integer; LeRobot needs one")
    fps = int(info.fps)
    lengths = {i: m.length for i, m in reader.episodes.items()}
    codes, labels_path, labels_schema = load_frame_codes(labels, lengths)
    subset = tuple(sorted(stage_episodes)) if stage_episodes is not None else None
    episodes = select_episodes(dataset, labels_path, sorted(codes), sorted(lengths), subset, cp)
    cameras, episodes, skipped_cameras = select_cameras(reader, cp, episodes)
    mine_set = set(inputs.episodes or ())
    mine = [e for e in episodes if e in mine_set]
    reference = cp.video == "reference" and bool(cameras)
    factor_of, points, grippers = replica_factors(dataset, inputs.get("relations"), cp, info, lengths, mine)
    tools = points.tools if points is not None else {}
    contact = shard_facts(points) if points is not None else None
    features = compiled_features(info, cameras, reencode=False)
    known = [k for k in {**features, **DEFAULT_FEATURES} if k not in RENUMBERED]
    tally = _Tally(cp.chunk_size)
    speedups: list[float] = []
    compiled_eps: list[list[Any]] = []  # [source episode, frames, task] per compiled episode
    pending: list[dict[str, np.ndarray]] = []
    frames_writer: pq.ParquetWriter | None = None
    with (
        TableWriter(out_dir / REPLICAS_FILE, "replicas") as rows,
        pq.ParquetWriter(out_dir / STATS_FILE, _STATS_SCHEMA) as stats_writer,
        progress_bar("compile shard", len(mine)) as bar,
    ):

        def flush_stats() -> None:
            if pending:
                stats_writer.write_table(
                    _stats_rows(len(compiled_eps) - len(pending), episode_stats(pending))
                )
                pending.clear()

        for ep in _advancing(reader.iter_episodes(mine), bar):
            c = codes[ep.index]
            if c.size != len(ep):
                raise LabelsError(
                    f"{dataset}: episode {ep.index} has {len(ep)} rows but its labels cover {c.size} frames"
                )
            if cp.contact_factor is not None:
                c = contact_codes(
                    c, tools[ep.index], ep.action[:, list(grippers)], cp.contact_distance, cp.contact_window
                )
            compiled, skipped, short = plan_episode(c, ep.state, factor_of, cp)
            first = tally.counts["replicas"]
            tally.add_episode(c, compiled, skipped, short)
            speedups += [c.size / cr.replica.frames.size for cr in compiled]
            if compiled:
                rows.write(
                    pa.concat_tables([replica_rows(first + i, ep.index, cr) for i, cr in enumerate(compiled)])
                )
            if not cp.write_dataset or not compiled:
                continue
            task = _episode_task(ep.meta.tasks, ep.index)
            for cr in compiled:
                kept = cr.replica.frames
                n = kept.size
                columns = {
                    STATE: ep.state[kept],
                    ACTION: compiled_actions(
                        ep.action, ep.state, cr.action_frames, cp.action_target, cp.reached_lag, grippers
                    ),
                    "source_episode_index": np.full((n, 1), ep.index, dtype=np.int64),
                    "source_frame_index": kept.astype(np.int64).reshape(n, 1),
                    "espada_label": person_codes(cr.codes).reshape(n, 1),
                }
                if ENV_STATE in features:
                    assert ep.env_state is not None
                    columns[ENV_STATE] = ep.env_state[kept]
                ts = ep.timestamp[kept] if reference else None
                table = _frames_table(features, columns, ts)
                if frames_writer is None:
                    frames_writer = pq.ParquetWriter(out_dir / FRAMES_FILE, table.schema)
                frames_writer.write_table(table)
                pending.append(_buffer(columns, known, n, fps, ts))
                compiled_eps.append([ep.index, n, task])
                if len(pending) >= STATS_BATCH:
                    flush_stats()
        flush_stats()
    if frames_writer is not None:
        frames_writer.close()
    doc = {
        "dataset": str(Path(dataset).resolve()),
        "repo_id": cp.repo_id or default_repo_id(dataset, inputs.origins.get("dataset", {})),
        "labels": {"file": labels_path.name, "schema": labels_schema},
        "episodes": [int(e) for e in mine],
        "selection": {
            "episodes": [int(e) for e in episodes],
            "cameras": list(cameras),
            "skipped_cameras": skipped_cameras,
        },
        "tally": _tally_json(tally),
        "speedups": speedups,
        "compiled": compiled_eps,
        "contact": contact,
    }
    (out_dir / SHARD_JSON).write_text(json.dumps(doc) + "\n")
    return StageResult(
        outputs=[SHARD_JSON],
        backend=_backend(params, bool(cameras)),
        timings={"seconds": round(time.perf_counter() - t_start, 3)},
    )


def _frames_table(features: Mapping[str, Any], columns: Mapping[str, np.ndarray], ts: Any) -> pa.Table:
    arrays, names = [], []
    for key, f in features.items():
        value = np.ascontiguousarray(columns[key])
        flat = pa.array(value.reshape(-1))
        arrays.append(pa.FixedSizeListArray.from_arrays(flat, int(np.prod(f["shape"]))))
        names.append(key)
    if ts is not None:
        arrays.append(pa.array(np.asarray(ts, dtype=np.float64)))
        names.append(TIMESTAMP)
    return pa.Table.from_arrays(arrays, names=names)


def _tally_json(t: _Tally) -> dict[str, Any]:
    return {
        "counts": t.counts,
        "label_in": t.label_in,
        "label_out": t.label_out,
        "undefined": t.undefined,
        "contact_in": t.contact_in,
        "contact_out": t.contact_out,
        "hist": t.hist.tolist(),
        "hist_by_label": {k: v.tolist() for k, v in t.hist_by_label.items()},
    }


def _merged_tally(chunk_size: int, docs: Sequence[Mapping[str, Any]]) -> _Tally:
    """The shards' counts and histograms summed (integers), the speed-up summed replica by replica in
    order as the unsharded compile sums it (a float sum depends on its order)."""
    tally = _Tally(chunk_size)
    for doc in docs:
        t = doc["tally"]
        for key, v in t["counts"].items():
            tally.counts[key] += int(v)
        for lab in LABELS:
            tally.label_in[lab] += int(t["label_in"][lab])
            tally.label_out[lab] += int(t["label_out"][lab])
            tally.hist_by_label[lab] += np.asarray(t["hist_by_label"][lab], dtype=np.int64)
        tally.undefined += int(t["undefined"])
        tally.contact_in += int(t["contact_in"])
        tally.contact_out += int(t["contact_out"])
        tally.hist += np.asarray(t["hist"], dtype=np.int64)
        for s in doc["speedups"]:
            tally.speedup_sum += float(s)
    return tally


def _backend(params: Params, cameras: bool) -> dict[str, Any]:
    import lerobot

    cp = params.compile
    return {
        "lerobot": lerobot.__version__,
        "writer": cp.writer if cp.write_dataset else None,
        "video": cp.video if cameras else None,
        "vcodec": None,
    }


# -- the merge ----------------------------------------------------------------------------------------
class MergeWriter(DirectWriter):
    """The direct writer fed with the shards' per-episode statistics: it computes only those of the
    columns the merge numbers (:data:`RENUMBERED`) and folds each episode's as the writer folds them."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._known: list[Mapping[str, Any]] = []

    def write_known(
        self,
        task: str,
        columns: Mapping[str, np.ndarray],
        timestamps: np.ndarray | None,
        stats: Mapping[str, Any],
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        self._known.append(stats)
        self.write_episode(task, columns, timestamps, extra)

    def _pending_stats(self) -> list[dict[str, dict[str, np.ndarray]]]:
        fresh = episode_stats([{k: b[k] for k in RENUMBERED} for b in self._pending])
        out = [
            {k: new[k] if k in new else known[k] for k in self.features}
            for known, new in zip(self._known, fresh, strict=True)
        ]
        self._known.clear()
        return out


def _episode_columns(table: pa.Table, features: Mapping[str, Any]) -> dict[str, np.ndarray]:
    out = {}
    for key, f in features.items():
        col = table.column(key).combine_chunks()
        out[key] = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), *f["shape"])
    return out


def _feed(
    writer: MergeWriter,
    part: Path,
    doc: Mapping[str, Any],
    features: Mapping[str, Any],
    reference: bool,
    bar: Any,
    planner: ReferencePlanner | None,
) -> None:
    """A shard's compiled episodes, in order, into the merged dataset (each ``meta/episodes`` row with
    its video columns from ``planner``, when given)."""
    stats = read_episode_stats(part / STATS_FILE)
    pf = pq.ParquetFile(part / FRAMES_FILE)
    if pf.num_row_groups != len(doc["compiled"]) or len(stats) != len(doc["compiled"]):
        raise ShardError(
            f"{part}: {pf.num_row_groups} episodes in {FRAMES_FILE}, {len(stats)} in {STATS_FILE}, "
            f"{len(doc['compiled'])} in {SHARD_JSON}; run the stage again"
        )
    for i, (source, n, task) in enumerate(doc["compiled"]):
        table = pf.read_row_group(i)
        if table.num_rows != n:
            raise ShardError(f"{part}/{FRAMES_FILE}: episode {i} has {table.num_rows} rows, not {n}")
        ts = table.column(TIMESTAMP).to_numpy() if reference else None
        extra = None if planner is None else planner.add(int(source), int(n))
        writer.write_known(task, _episode_columns(table, features), ts, stats[i], extra)
        bar.advance()


def merge_parts(parts: Sequence[Path], params: Params, out_dir: Path, backend: dict[str, Any]) -> StageResult:
    """The compiled dataset of shard parts (disjoint, increasing episode ranges, in order), written into
    the staging folder ``out_dir``: the files of an unsharded compile of their episodes."""
    t_start = time.perf_counter()
    cp = params.compile
    if not parts:
        raise ShardError("compile: nothing to merge (no shards)")
    docs = []
    for part in parts:
        try:
            docs.append(json.loads((Path(part) / SHARD_JSON).read_text()))
        except (OSError, ValueError) as exc:
            raise ShardError(
                f"{part}/{SHARD_JSON}: unreadable shard part ({exc}); run the stage again"
            ) from exc
    first = docs[0]
    for part, doc in zip(parts, docs, strict=True):
        if any(doc[k] != first[k] for k in ("dataset", "repo_id", "selection", "labels")):
            raise ShardError(
                f"{part}: made for another dataset or selection than {parts[0]}; run the stage again"
            )
    seen = [e for doc in docs for e in doc["episodes"]]
    if seen != sorted(set(seen)):
        raise ShardError(f"compile: shard episode ranges overlap or are out of order ({parts})")
    dataset = Path(first["dataset"])
    reader = DatasetReader(dataset)
    info = reader.info
    fps = int(info.fps)
    selection = first["selection"]
    cameras = tuple(selection["cameras"])
    episodes = list(selection["episodes"])
    reference = cp.video == "reference" and bool(cameras)
    features = compiled_features(info, cameras, reencode=False)
    repo_id = str(first["repo_id"])
    tally = _merged_tally(cp.chunk_size, docs)
    seconds = dict.fromkeys(("replicas", "write", "videos", "finalize"), 0.0)

    sources: list[int] = []
    replica_lengths: list[int] = []
    plan: ReferencePlan | None = None
    writer_cpu: dict[str, float] | None = None
    if cp.write_dataset:
        t0 = time.perf_counter()
        out_dir.rmdir()  # the writer makes the dataset root itself, as in the unsharded compile
        writer = MergeWriter(out_dir, repo_id, fps, features, robot_type=info.robot_type)
        try:
            # each episode's video columns go in its meta/episodes row as it is written (as unsharded)
            planner = (
                ReferencePlanner(reader, cameras, int(writer.info["chunks_size"]), candidates=episodes)
                if reference
                else None
            )
            total = sum(len(doc["compiled"]) for doc in docs)
            with progress_bar("compile merge", total) as bar:
                for part, doc in zip(parts, docs, strict=True):
                    if doc["compiled"]:
                        _feed(writer, Path(part), doc, features, reference, bar, planner)
                        sources += [int(c[0]) for c in doc["compiled"]]
                        replica_lengths += [int(c[1]) for c in doc["compiled"]]
            if planner is not None and sources:
                t1 = time.perf_counter()
                plan = planner.plan(columns=False)  # the rows carry the video columns already
                seconds["videos"] += time.perf_counter() - t1
            writer.finalize()
            writer_cpu = {k: round(v, 3) for k, v in writer.cpu_seconds.items()}
        except BaseException:
            writer.close()
            raise
        seconds["write"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    offset = 0
    with TableWriter(out_dir / REPLICAS_FILE, "replicas") as rows:
        for part, doc in zip(parts, docs, strict=True):
            pf = pq.ParquetFile(Path(part) / REPLICAS_FILE)
            for rg in range(pf.num_row_groups):
                t = pf.read_row_group(rg)
                i = t.schema.get_field_index("replica_episode")
                renumbered = pa.array(t.column(i).to_numpy() + offset)
                rows.write(t.set_column(i, "replica_episode", renumbered))
            offset += int(doc["tally"]["counts"]["replicas"])
    seconds["replicas"] = time.perf_counter() - t0
    if tally.counts["replicas"] == 0:
        raise LabelsError(
            f"{dataset}: no replica keeps at least compile.min_replica_frames={cp.min_replica_frames} "
            "frames; nothing to compile"
        )
    videos: dict[str, Any] = {}
    if cp.write_dataset and reference:
        t0 = time.perf_counter()
        videos = attach_reference_videos(
            out_dir, reader, cameras, sources, replica_lengths, plan=plan, columns_written=True
        )
        seconds["videos"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    split = write_splits(out_dir, sources, cp.val_fraction) if cp.write_dataset else None
    summary = _summary(
        first["labels"]["file"],
        first["labels"]["schema"],
        repo_id,
        cp,
        fps,
        tally,
        cameras,
        selection["skipped_cameras"],
        episodes,
        split,
        tool_points=describe([d["contact"] for d in docs if d.get("contact")]),
    )
    (out_dir / COMPILE_JSON).write_text(json.dumps(summary, indent=2) + "\n")
    seconds["finalize"] = time.perf_counter() - t0
    outputs = [REPLICAS_FILE, COMPILE_JSON]
    if cp.write_dataset:
        outputs += [p for p in ("meta", "data", "videos") if (out_dir / p).exists()]
    return StageResult(
        outputs=outputs,
        backend=dict(backend) or _backend(params, bool(cameras)),
        metrics=stage_metrics(summary),
        timings={
            "merge_seconds": {key: round(v, 3) for key, v in seconds.items()},
            "total": round(time.perf_counter() - t_start, 3),
            "shards": len(parts),
            "videos": videos,
            "dataset_writer": "direct" if cp.write_dataset else None,
            "dataset_writer_cpu_s": writer_cpu,
        },
    )
