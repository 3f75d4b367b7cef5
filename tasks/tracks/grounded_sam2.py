"""The ``grounded_sam2`` tracks backend: open-vocabulary tracks with depth from demonstration videos (paper §A).

    run = grounded_sam2_backend(dataset, TracksParams(backend="grounded_sam2", ...), episodes, keyframes)
    for table in run.episodes: ...        # one tracks table per episode, streamed
    run.info, run.metrics, run.timings    # manifest backend (model identities), metrics, run record

Per episode and camera the video is decoded in chunks of ``grounded_sam2.chunk_frames`` frames
(:mod:`tasks.video`); each frame goes through :class:`tasks.tracks.tracker.MultiTracker`
(keyframes, detection by Grounding DINO on the entity prompts, SAM2 propagation, keep-alive); then the
chunk's masks get their depth in batches (:mod:`tasks.tracks.models`, :mod:`tasks.tracks.depth`) and are
written as COCO RLE with bbox, centroid, area and score. Memory is bounded by the chunk, not by the
episode. Every model folder is resolved and loaded before the first frame is decoded.

Rows: one per (frame, camera, entity), in ``params.entities`` order. ``source`` is ``grounded_sam2`` (a
mask from detection/propagation, or null geometry when lost), ``keyframe`` (the frame of a user
keyframe) or ``keep_alive`` (the last geometry held through a short outage; no mask, null score).
The manifest reports the fraction of rows tracked automatically (paper: about 89%).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tasks.dataset.reader import DatasetReader
from tasks.errors import InputError
from tasks.params import TracksParams
from tasks.schemas import TRACKS
from tasks.tracks.backend import BackendRun
from tasks.tracks.depth import depth_stream, is_depth_stream, smooth_depth
from tasks.tracks.keyframes import Keyframes, load_keyframes
from tasks.tracks.masks import encode_rle
from tasks.tracks.models import (
    DepthAnythingEstimator,
    GroundingDinoDetector,
    Sam2Segmenter,
    stream_depth_at_masks,
)
from tasks.tracks.tracker import MultiTracker, Observation
from tasks.tracks.weights import model_identity, pick_device, resolve_weights, torch_dtype
from tasks.video import iter_frame_chunks

log = logging.getLogger(__name__)

SOURCES = ("grounded_sam2", "keyframe", "keep_alive")


@dataclass
class Models:
    detector: GroundingDinoDetector
    segmenter: Sam2Segmenter
    depth: DepthAnythingEstimator | None
    device: str
    identities: dict[str, Any]


def load_models(params: TracksParams) -> Models:
    """Resolve every weight folder first (a missing one fails before anything loads), then load them."""
    g = params.grounded_sam2
    paths = {
        "grounding_dino": resolve_weights("grounding_dino", g.detector),
        "sam2": resolve_weights("sam2", g.segmenter),
    }
    if params.depth.source == "depth_anything":
        paths["depth"] = resolve_weights("depth", params.depth.model)
    device = pick_device(g.device)
    dtype = torch_dtype(g.dtype)
    prompts = [e.prompt for e in params.entities]
    detector = GroundingDinoDetector.load(paths["grounding_dino"], prompts, device)
    segmenter = Sam2Segmenter.load(paths["sam2"], device, dtype, g.mask_threshold)
    depth = (
        DepthAnythingEstimator.load(paths["depth"], device, dtype, params.depth.batch_size)
        if "depth" in paths
        else None
    )
    identities = {k: model_identity(p) for k, p in paths.items()}
    if depth is not None:
        identities["depth"]["kind"] = depth.kind
    return Models(detector, segmenter, depth, device, identities)


def _episodes(
    reader: DatasetReader, episodes: Sequence[int] | None, camera_keys: list[str]
) -> tuple[list[int], dict[str, str]]:
    """Episodes to track and the ones skipped (with why): explicit ones must have their videos."""
    skipped: dict[str, str] = {}
    if episodes is not None:
        for ep in episodes:
            for cam in camera_keys:
                reader.video(ep, cam)  # DatasetError naming the path when absent
        return list(episodes), skipped
    todo = []
    for ep, meta in reader.episodes.items():
        missing = [c for c in camera_keys if c not in meta.videos or not meta.videos[c].exists]
        if missing:
            skipped[str(ep)] = f"no video for {missing}"
        else:
            todo.append(ep)
    if not todo:
        raise InputError(
            f"{reader.root}: no episode has videos for cameras {camera_keys} (tracks.cameras); "
            "the grounded_sam2 backend needs the camera videos"
        )
    return sorted(todo), skipped


def _rows(
    episode: int, camera: str, frames: list[int], obs: list[list[Observation]], depth: list[list[float]]
) -> dict[str, list[Any]]:
    cols: dict[str, list[Any]] = {k: [] for k in TRACKS.names}
    for t, frame_obs, frame_depth in zip(frames, obs, depth, strict=True):
        for o, d in zip(frame_obs, frame_depth, strict=True):
            g = o.geometry
            cols["episode_index"].append(episode)
            cols["frame_index"].append(t)
            cols["camera"].append(camera)
            cols["entity"].append(o.entity)
            cols["track_id"].append(o.track_id)
            for k, v in zip(
                ("bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1"), g.bbox if g else (None,) * 4, strict=True
            ):
                cols[k].append(v)
            cols["centroid_u"].append(g.centroid[0] if g else None)
            cols["centroid_v"].append(g.centroid[1] if g else None)
            cols["area"].append(float(g.area) if g else None)
            cols["depth"].append(d)
            cols["score"].append(o.score if o.mask is not None else None)
            cols["mask_rle"].append(encode_rle(o.mask) if o.mask is not None else None)
            cols["source"].append(o.source)
    return cols


def _finish_depth(cols: dict[str, list[Any]], n_entities: int, params: TracksParams) -> None:
    """Smooth each entity's measured depth over time; held (keep-alive) rows take the last measured value."""
    n = len(cols["depth"]) // n_entities
    raw = np.array([np.nan if d is None else d for d in cols["depth"]], float).reshape(n, n_entities)
    src = np.array(cols["source"], object).reshape(n, n_entities)
    measured = np.where(src != "keep_alive", raw, np.nan)
    out = np.full_like(raw, np.nan)
    for e in range(n_entities):
        sm = smooth_depth(measured[:, e], params.depth)
        last = np.nan
        for t in range(n):
            if src[t, e] == "keep_alive":
                out[t, e] = last
            else:
                out[t, e] = sm[t]
                if np.isfinite(sm[t]):
                    last = sm[t]
                elif cols["centroid_u"][t * n_entities + e] is None:
                    last = np.nan  # lost: nothing to hold any more
    cols["depth"] = [None if not np.isfinite(v) else float(v) for v in out.ravel()]


def track_episode(
    reader: DatasetReader,
    episode: int,
    camera: str,
    models: Models,
    params: TracksParams,
    keyframes: Keyframes,
) -> tuple[pa.Table, dict[str, Any]]:
    """Track every entity through one episode's camera video; the tracks rows and the episode's counts."""
    started = time.perf_counter()
    ref = reader.video(episode, camera)
    fps = reader.info.fps
    length = reader.episode(episode).length
    entities = [e.name for e in params.entities]
    models.segmenter.cache.clear_all()
    tracker = MultiTracker(
        entities, models.segmenter, models.detector, params.grounded_sam2, keyframes.at(episode, camera)
    )
    chunk = params.grounded_sam2.chunk_frames
    depth_chunks = None
    if params.depth.source == "dataset":
        key = depth_stream(reader.info, camera, params.depth)
        depth_chunks = iter_frame_chunks(
            reader.video(episode, key), fps, length, chunk, params.max_frames, depth=True
        )
    frames: list[int] = []
    obs: list[list[Observation]] = []
    depth: list[list[float]] = []
    try:
        for ch in iter_frame_chunks(ref, fps, length, chunk, params.max_frames):
            chunk_obs = [
                tracker.process(int(t), img) for t, img in zip(ch.frame_index, ch.frames, strict=True)
            ]
            masks = [[o.mask for o in fo if o.mask is not None] for fo in chunk_obs]
            if models.depth is not None:
                sampled = models.depth.at_masks(ch.frames, masks)
            elif depth_chunks is not None:
                dch = next(depth_chunks, None)
                if dch is None or not np.array_equal(dch.frame_index, ch.frame_index):
                    raise InputError(
                        f"episode {episode}: the depth stream's frames do not line up with camera {camera!r} at "
                        f"frames {int(ch.frame_index[0])}..{int(ch.frame_index[-1])}"
                    )
                sampled = stream_depth_at_masks(dch.frames, masks, params.depth.stream_scale)
            else:
                sampled = [[float("nan")] * len(m) for m in masks]
            for fo, values in zip(chunk_obs, sampled, strict=True):
                it = iter(values)
                depth.append([next(it) if o.mask is not None else float("nan") for o in fo])
            frames.extend(int(t) for t in ch.frame_index)
            obs.extend(chunk_obs)
    finally:
        tracker.close()
    cols = _rows(episode, camera, frames, obs, depth)
    if frames:
        _finish_depth(cols, len(entities), params)
    table = pa.table(cols)
    src = np.array(cols["source"], object)
    has_mask = np.array([m is not None for m in cols["mask_rle"]])
    n = max(len(src), 1)
    wall = time.perf_counter() - started
    stats = {
        "frames": len(frames),
        "rows": len(src),
        "tracked_fraction": float(((src == "grounded_sam2") & has_mask).sum() / n),
        "keyframe_fraction": float((src == "keyframe").sum() / n),
        "keep_alive_fraction": float((src == "keep_alive").sum() / n),
        "lost_fraction": float(((src == "grounded_sam2") & ~has_mask).sum() / n),
        "tracked_fraction_by_entity": {
            e: float(((src == "grounded_sam2") & has_mask)[np.array(cols["entity"]) == e].mean())
            if frames
            else 0.0
            for e in entities
        },
        "frames_per_second": len(frames) / wall if wall > 0 else None,
        "never_found": [
            e for e in entities if all(o.track_id < 0 for fo in obs for o in fo if o.entity == e)
        ],
        "tracker": tracker.stats.as_dict(),
        "label_map": tracker.stats.history,
    }
    return table, stats


def _summary(per_episode: dict[str, dict[str, Any]]) -> dict[str, Any]:
    rows = sum(v["rows"] for v in per_episode.values())
    out: dict[str, Any] = {"episodes_tracked": len(per_episode)}
    for k in ("tracked_fraction", "keyframe_fraction", "keep_alive_fraction", "lost_fraction"):
        out[k] = sum(v[k] * v["rows"] for v in per_episode.values()) / rows if rows else 0.0
    frames = sum(v["frames"] for v in per_episode.values())
    out["frames"] = frames
    return out


def grounded_sam2_backend(
    dataset: Path,
    params: TracksParams,
    episodes: Sequence[int] | None = None,
    keyframes_file: Path | None = None,
) -> BackendRun:
    """Set up the backend (weights, cameras, episodes, keyframes: every check before any frame is decoded)."""
    import torch

    from tasks.tracks.backend import select_cameras

    dataset = Path(dataset)
    reader = DatasetReader(dataset)
    colour = [c for c in reader.info.video_cameras if not is_depth_stream(reader.info, c)]
    cameras = select_cameras(colour, params.cameras, f"{dataset}/meta/info.json")
    if params.depth.source == "dataset":
        for cam in cameras:
            depth_stream(reader.info, cam, params.depth)
    entities = [e.name for e in params.entities]
    keyframes = load_keyframes(str(keyframes_file) if keyframes_file else None, entities)
    todo, skipped = _episodes(reader, episodes, cameras)
    models = load_models(params)
    info: dict[str, Any] = {
        "name": "grounded_sam2",
        "models": models.identities,
        "device": models.device,
        "dtype": params.grounded_sam2.dtype,
        "cameras": cameras,
        "entities": entities,
        "prompts": {e.name: e.prompt for e in params.entities},
        "depth": {
            "source": params.depth.source,
            "units": models.depth.units
            if models.depth is not None
            else ("dataset stream x stream_scale" if params.depth.source == "dataset" else None),
            "smoothing": params.depth.smoothing,
        },
        "keyframes": len(keyframes),
        "skipped_episodes": skipped,
    }
    metrics: dict[str, Any] = {}
    timings: dict[str, Any] = {}

    def tables() -> Iterator[pa.Table]:
        per_episode: dict[str, dict[str, Any]] = {}
        cuda = models.device.startswith("cuda")
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        started = time.perf_counter()
        for ep in todo:
            tables = []
            for cam in cameras:
                table, stats = track_episode(reader, ep, cam, models, params, keyframes)
                log.info(
                    "tracks grounded_sam2: episode %d %s: %d frames, tracked %.1f%%",
                    ep,
                    cam,
                    stats["frames"],
                    100 * stats["tracked_fraction"],
                )
                per_episode[f"{ep}:{cam}" if len(cameras) > 1 else str(ep)] = stats
                tables.append(table)
            yield pa.concat_tables(tables)
        wall = time.perf_counter() - started
        metrics.update(_summary(per_episode))
        timings["frames_per_second"] = metrics["frames"] / wall if wall > 0 else None
        timings["gpu_peak_memory_gib"] = torch.cuda.max_memory_allocated() / 2**30 if cuda else None
        metrics["per_episode"] = {
            k: {kk: vv for kk, vv in v.items() if kk != "label_map"} for k, v in per_episode.items()
        }
        metrics["label_map"] = {k: v["label_map"] for k, v in per_episode.items()}

    return BackendRun(tables(), info, metrics, timings)
