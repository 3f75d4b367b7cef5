"""Decode one source episode's camera frames with PyAV, once, keeping only the frames a stage needs.

LeRobot v3.0 packs many episodes into one MP4 per camera and locates an episode by
``[from_timestamp, to_timestamp)``; v2.1 has one MP4 per episode (``to_timestamp`` unknown). Frame
``i`` of the episode is the decoded frame whose presentation time is ``from_timestamp + i / fps``
(matched to the nearest frame period).

    frames = decode_episode_frames(reader.video(ep, cam), fps, length, needed=kept_frames)
    frames[i]  # (H, W, 3) uint8 RGB of episode frame i (zeros where not needed)
"""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np

from tasks.dataset.reader import VideoRef
from tasks.errors import EspadaError


class VideoDecodeError(EspadaError, ValueError):
    """A source video does not hold the frames its metadata promises; names the file and frames."""


def decode_episode_frames(
    ref: VideoRef,
    fps: float,
    length: int,
    needed: np.ndarray | None = None,
    shape: tuple[int, ...] | None = None,
) -> np.ndarray:
    """Frames ``0 .. length-1`` of one episode and camera as ``(length, H, W, 3)`` uint8 RGB.

    Only the frames in ``needed`` (all when ``None``) are converted to RGB and stored; the others are
    decoded (the codec requires it) and discarded. Raises :class:`VideoDecodeError` when a needed frame
    is not in the video, or when the frame size differs from ``shape`` (the dataset's declared
    ``(H, W, C)``).
    """
    path = Path(ref.path)
    want = np.zeros(length, dtype=bool)
    if needed is None:
        want[:] = True
    else:
        want[np.asarray(needed, dtype=np.int64)] = True
    got = np.zeros(length, dtype=bool)
    start = float(ref.from_timestamp or 0.0)
    stop = float(ref.to_timestamp) if ref.to_timestamp is not None else None
    half = 0.5 / fps
    out: np.ndarray | None = None
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if start > 0 and stream.time_base is not None:
            container.seek(int(max(0.0, start - half) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time is None:
                continue
            t = float(frame.time)
            if t < start - half:
                continue
            if stop is not None and t >= stop - half:
                break
            i = round((t - start) * fps)
            if i >= length:
                break
            if not want[i] or got[i]:
                continue
            rgb = frame.to_ndarray(format="rgb24")
            if out is None:
                if shape is not None and tuple(rgb.shape) != tuple(shape):
                    raise VideoDecodeError(
                        f"{path}: frames are {tuple(rgb.shape)} (H, W, C) but the dataset declares {tuple(shape)}"
                    )
                out = np.zeros((length, *rgb.shape), dtype=np.uint8)
            out[i] = rgb
            got[i] = True
            if got[want].all():
                break
    missing = np.flatnonzero(want & ~got)
    if missing.size or out is None:
        first = int(missing[0]) if missing.size else 0
        raise VideoDecodeError(
            f"{path}: camera {ref.camera!r}: {missing.size} needed frame(s) not found (first: frame {first}, "
            f"time {start + first / fps:.3f} s; episode window [{start:.3f}, "
            f"{'end' if stop is None else f'{stop:.3f}'}) s at {fps:g} fps)"
        )
    return out
