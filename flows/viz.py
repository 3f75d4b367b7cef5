"""``espada viz DATASET --episode N``: one episode in rerun, where LeRobot users look at their data.

Logged (entity paths in brackets): every camera as the episode's own video file with a frame reference
per row (``cameras/<key>``, nothing re-encoded), ``observation.state`` and ``action`` (one series per
joint name), the environment state where the dataset has one, ``espada_label`` (0 casual, 1 precision),
``source_episode_index`` / ``source_frame_index`` of a compiled dataset, and the relations stage's
``r_t(g, o)`` (paper Eq. 2) per gripper-object pair on the selected camera. Timelines: ``frame_index``,
``timestamp`` and, where the dataset has them, ``espada_label`` and ``source_frame_index``, so a person
can scrub by label or by the source frame a compiled frame came from.

``--save FILE.rrd`` writes a recording (``rerun FILE.rrd`` opens it); without it the recording is served
(gRPC plus the web viewer) until Ctrl-C. The relations table is found through the lineage of a compile
output, or given with ``--relations``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from tasks.errors import InputError, MissingInputError

LABEL_COLUMNS = ("espada_label", "source_episode_index", "source_frame_index")
TIMELINE_COLUMNS = ("espada_label", "source_frame_index")
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
"""LeRobot's automatic columns: timelines, not series."""


def episode_rows(root: Path, episode: int) -> tuple[Any, dict[str, np.ndarray]]:
    """The episode's metadata and its numeric columns (rows in frame order)."""
    from tasks.dataset.reader import DatasetReader

    reader = DatasetReader(root)
    if episode not in reader.episodes:
        raise InputError(f"{root}: no episode {episode}; episodes: {reader.episode_indices[:20]}")
    meta = reader.episode(episode)
    table = pq.read_table(meta.data_file)
    table = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
    columns: dict[str, np.ndarray] = {}
    for name in table.column_names:
        col = table[name]
        if name == "task_index":
            continue
        try:
            values = np.asarray(col.to_pylist(), dtype=np.float64)
        except (TypeError, ValueError):
            continue
        columns[name] = values
    return reader, columns


def find_relations(root: Path) -> Path | None:
    """``relations.parquet`` upstream of a compile output (through its lineage), else ``None``."""
    from flows.lineage import upstream

    node = upstream(root, "relations")
    path = None if node is None else Path(node.path) / "relations.parquet"
    return path if path is not None and path.is_file() else None


def relation_series(relations: Path, episode: int, frames: np.ndarray) -> dict[str, np.ndarray]:
    """``r_t`` per ``gripper-object`` pair of source ``episode`` on the selected camera, at ``frames``
    (NaN where the relation is invalid)."""
    if relations.is_dir():
        relations = relations / "relations.parquet"
    if not relations.is_file():
        raise MissingInputError(f"{relations}: no relations table (a relations stage output)")
    t = pq.read_table(relations, filters=[("episode_index", "=", episode), ("selected", "=", True)])
    out: dict[str, np.ndarray] = {}
    d = t.to_pydict()
    pairs = sorted({(g, o) for g, o in zip(d["gripper"], d["object"], strict=True)})
    for g, o in pairs:
        by_frame = {
            f: (np.nan if v is None else v)
            for f, gg, oo, v in zip(d["frame_index"], d["gripper"], d["object"], d["distance"], strict=True)
            if gg == g and oo == o
        }
        out[f"{g}-{o}"] = np.asarray([by_frame.get(int(f), np.nan) for f in frames], dtype=np.float64)
    return out


def log_episode(
    root: Path, episode: int, relations: Path | None = None, save: Path | None = None
) -> tuple[Any, dict[str, Any]]:
    """Log ``episode`` of the dataset at ``root`` to a new rerun recording (saved to ``save`` when
    given); return the recording and a summary of what was logged."""
    try:
        import rerun as rr
    except ImportError:
        raise MissingInputError(
            "espada viz needs rerun-sdk (a lerobot dependency): pip install rerun-sdk"
        ) from None

    from tasks.dataset.hub import resolve_dataset

    root, _ = resolve_dataset(root)
    reader, cols = episode_rows(root, episode)
    info = reader.info
    rec = rr.RecordingStream("espada", recording_id=f"{root.name}-episode-{episode}")
    if save is not None:
        save = Path(save)
        if save.suffix != ".rrd":
            raise InputError(f"--save {save}: a rerun recording file ends in .rrd")
        save.parent.mkdir(parents=True, exist_ok=True)
        rec.save(save)
    frames = cols["frame_index"].astype(np.int64)
    times = [
        rr.TimeColumn("frame_index", sequence=frames),
        rr.TimeColumn("timestamp", duration=cols["timestamp"]),
        *(rr.TimeColumn(c, sequence=cols[c].astype(np.int64)) for c in TIMELINE_COLUMNS if c in cols),
    ]
    logged: dict[str, Any] = {"frames": len(frames), "series": [], "cameras": [], "skipped": {}}
    for key, feature in info.features.items():
        if feature.dtype in ("video", "image") or key in BOOKKEEPING:
            continue
        data = _vector(root, reader, episode, key)
        if data is None:
            continue
        names = list(feature.names or [f"{key}[{i}]" for i in range(data.shape[1])])
        if len(names) != data.shape[1]:
            names = [f"{key}[{i}]" for i in range(data.shape[1])]
        rec.log(key, rr.SeriesLines(names=names), static=True)
        rec.send_columns(key, indexes=times, columns=rr.Scalars.columns(scalars=data))
        logged["series"].append(key)
    if "espada_label" in cols:
        rec.log("espada_label", rr.SeriesLines(names=["precision (1) / casual (0)"]), static=True)
    for cam in info.cameras:
        meta = reader.episode(episode)
        ref = meta.videos.get(cam)
        if ref is None or not ref.exists:
            logged["skipped"][cam] = "video absent on disk" if ref is not None else "no video file (images)"
            continue
        entity = f"cameras/{cam}"
        rec.log(entity, rr.AssetVideo(path=ref.path), static=True)
        seconds = ref.from_timestamp + cols["timestamp"]
        rec.send_columns(
            entity,
            indexes=times,
            columns=rr.VideoFrameReference.columns(timestamp=(np.round(seconds * 1e9)).astype(np.int64)),
        )
        logged["cameras"].append(cam)
    relations = relations if relations is not None else find_relations(root)
    if relations is not None:
        source_episode = int(cols["source_episode_index"][0]) if "source_episode_index" in cols else episode
        source_frames = cols["source_frame_index"] if "source_frame_index" in cols else cols["frame_index"]
        for pair, series in relation_series(Path(relations), source_episode, source_frames).items():
            rec.send_columns(f"r_t/{pair}", indexes=times, columns=rr.Scalars.columns(scalars=series))
            logged["series"].append(f"r_t/{pair}")
    logged["relations"] = str(relations) if relations is not None else None
    rec.flush()
    return rec, logged


def _vector(root: Path, reader: Any, episode: int, key: str) -> np.ndarray | None:
    """The episode's values of feature ``key`` as a (T, D) float array, or ``None`` for a non-numeric one."""
    meta = reader.episode(episode)
    table = pq.read_table(meta.data_file, columns=["episode_index", "frame_index", key])
    table = table.filter(pc.equal(table["episode_index"], episode)).sort_by("frame_index")
    try:
        values = np.asarray(table[key].to_pylist(), dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if values.ndim == 1:
        values = values[:, None]
    return values.reshape(values.shape[0], -1)


def serve(rec: Any, web_port: int | None = None) -> str:
    """Serve ``rec`` over gRPC with rerun's web viewer; return the viewer's URL."""
    import rerun as rr

    url = rec.serve_grpc()
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
    return f"http://localhost:{web_port or 9090}/?url={url}"
