"""Depth for back-projection: where it comes from and how its per-mask samples are smoothed over time.

    key = depth_stream(reader.info, camera, params.depth)      # the dataset's depth video, or None
    smooth_depth(samples, params.depth)                         # (T,) with NaN kept as NaN

The tracks stage samples depth at each mask while the frame and the mask are in memory (median inside
the mask; :mod:`tasks.tracks.models`) and writes only that number, in the tracks table's ``depth``
column; the relations stage back-projects with it (paper Eq. 1). Maps are never stored.

Temporal smoothing acts on those per-entity samples, not on the maps: monocular depth flickers from
frame to frame (what Video Depth Anything addresses with a temporal model), and smoothing the samples
removes that at no memory cost. ``median`` is a centred running median over ``window`` frames (robust to
single-frame outliers and it keeps the steps of a real depth change); ``ema`` a causal exponential
average. Missing samples are skipped and stay missing: smoothing never invents a depth.
"""

from __future__ import annotations

import numpy as np

from tasks.dataset.reader import DatasetInfo
from tasks.errors import InputError
from tasks.params import DepthParams


def depth_stream(info: DatasetInfo, camera: str, params: DepthParams) -> str:
    """The dataset's depth video key for ``camera`` (``params.stream``, else the one marked as depth)."""
    videos = list(info.video_cameras)
    if params.stream is not None:
        if params.stream not in videos:
            raise InputError(
                f"{info.root}: tracks.depth.stream {params.stream!r} is not a video feature; videos: {videos}"
            )
        return params.stream
    marked = [k for k in videos if is_depth_stream(info, k)]
    short = camera.rsplit(".", 1)[-1]
    match = [k for k in marked if short in k.rsplit(".", 1)[-1]]
    if len(match) == 1:
        return match[0]
    if len(marked) == 1 and not match:
        return marked[0]
    raise InputError(
        f"{info.root}: tracks.depth.source is 'dataset' but no single depth video matches camera {camera!r} "
        f"(videos marked video.is_depth_map: {marked or 'none'}); set tracks.depth.stream"
    )


def is_depth_stream(info: DatasetInfo, key: str) -> bool:
    """A video feature whose ``info`` marks it as a depth map (LeRobot's ``video.is_depth_map``)."""
    import json

    raw = json.loads((info.root / "meta" / "info.json").read_text())
    feat = raw.get("features", {}).get(key, {})
    return bool((feat.get("info") or {}).get("video.is_depth_map", False))


def smooth_depth(samples: np.ndarray, params: DepthParams) -> np.ndarray:
    """Temporal smoothing of one entity's per-frame depth samples (module docstring); NaN stays NaN."""
    x = np.asarray(samples, dtype=float)
    ok = np.isfinite(x)
    if params.smoothing == "none" or ok.sum() < 2:
        return x.copy()
    out = np.full_like(x, np.nan)
    if params.smoothing == "median":
        half = params.window // 2
        for t in np.flatnonzero(ok):
            win = x[max(0, t - half) : t + half + 1]
            out[t] = np.median(win[np.isfinite(win)])
        return out
    state = None
    for t in range(x.size):
        if ok[t]:
            state = x[t] if state is None else params.alpha * x[t] + (1 - params.alpha) * state
            out[t] = state
    return out
