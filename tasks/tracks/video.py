"""Decode one episode's camera video in chunks of frames, so memory does not grow with the episode.

    for chunk in iter_frame_chunks(reader.video(ep, cam), fps, length, chunk=32):
        chunk.frame_index  # (n,) episode frame indices, consecutive
        chunk.frames       # (n, H, W, 3) uint8 RGB (or (n, H, W) for depth streams)

    frames = sample_frames(ref, fps, length, [0, 40, 80])   # {frame_index: (H, W, 3)}, only those kept

Frame ``i`` of the episode is the decoded frame whose presentation time is ``from_timestamp + i / fps``
(LeRobot v3.0 packs many episodes into one file; v2.1 has one file per episode), matched to the nearest
frame period, as in :mod:`tasks.compile.video`. A frame missing from the video inside the requested
range is an error naming the file and the frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import av.logging
import numpy as np

from tasks.dataset.reader import VideoRef
from tasks.errors import EspadaError


class VideoDecodeError(EspadaError, ValueError):
    """A video does not hold the frames its metadata promises; names the file and the frame."""


@dataclass(frozen=True)
class FrameChunk:
    frame_index: np.ndarray
    frames: np.ndarray


def quiet_libav_logging() -> None:
    """Drop FFmpeg's log messages in C, without taking the GIL.

    Importing torchvision turns PyAV's Python log callback on (``av.logging.set_level(ERROR)``); FFmpeg's
    decoder threads then take the GIL to log, and closing a container (which joins those threads) while
    holding the GIL deadlocks. lerobot restores the C callback for the same reason.
    """
    if av.logging.get_level() is not None:
        av.logging.set_level(None)


def _pixel_format(stream: av.video.stream.VideoStream, depth: bool) -> str:
    if not depth:
        return "rgb24"
    fmt = stream.codec_context.pix_fmt or ""
    return "gray16le" if ("16" in fmt or "12" in fmt or "10" in fmt) else "gray"


def iter_decoded(
    ref: VideoRef, fps: float, length: int, stop: int | None = None, depth: bool = False
) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame_index, image)`` for frames ``0 .. min(length, stop) - 1`` in order, one at a time."""
    path = Path(ref.path)
    end = length if stop is None else min(length, stop)
    start = float(ref.from_timestamp or 0.0)
    to = float(ref.to_timestamp) if ref.to_timestamp is not None else None
    half = 0.5 / fps
    expected = 0
    if end <= 0:
        return
    quiet_libav_logging()
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        fmt = _pixel_format(stream, depth)
        if start > 0 and stream.time_base is not None:
            container.seek(int(max(0.0, start - half) / stream.time_base), stream=stream, backward=True)
        for frame in container.decode(stream):
            if frame.time is None:
                continue
            t = float(frame.time)
            if t < start - half:
                continue
            if to is not None and t >= to - half:
                break
            i = round((t - start) * fps)
            if i < expected:
                continue  # a duplicate timestamp
            if i > expected:
                raise VideoDecodeError(
                    f"{path}: camera {ref.camera!r}: frame {expected} (time {start + expected / fps:.3f} s) is "
                    f"missing; the next decoded frame is {i}"
                )
            yield i, frame.to_ndarray(format=fmt)
            expected += 1
            if expected >= end:
                return
    if expected < end:
        raise VideoDecodeError(
            f"{path}: camera {ref.camera!r}: the video ends after {expected} frame(s); the episode has "
            f"{length} (needed frames 0..{end - 1} at {fps:g} fps from {start:.3f} s)"
        )


def iter_frame_chunks(
    ref: VideoRef,
    fps: float,
    length: int,
    chunk: int = 32,
    stop: int | None = None,
    depth: bool = False,
) -> Iterator[FrameChunk]:
    """Consecutive chunks of at most ``chunk`` frames; at most one chunk is held at a time."""
    if chunk < 1:
        raise ValueError(f"chunk must be at least 1 frame, got {chunk}")
    idx: list[int] = []
    imgs: list[np.ndarray] = []
    for i, img in iter_decoded(ref, fps, length, stop, depth):
        idx.append(i)
        imgs.append(img)
        if len(idx) == chunk:
            yield FrameChunk(np.asarray(idx, dtype=np.int64), np.stack(imgs))
            idx, imgs = [], []
    if idx:
        yield FrameChunk(np.asarray(idx, dtype=np.int64), np.stack(imgs))


def sample_frames(ref: VideoRef, fps: float, length: int, indices: Iterable[int]) -> dict[int, np.ndarray]:
    """Only the frames ``indices`` of the episode (decoded in one pass, the others dropped at once)."""
    want = sorted({int(i) for i in indices})
    if not want:
        return {}
    if want[0] < 0 or want[-1] >= length:
        raise VideoDecodeError(f"{ref.path}: frames {want} requested; the episode has frames 0..{length - 1}")
    wanted = set(want)
    out = {}
    for i, img in iter_decoded(ref, fps, length, stop=want[-1] + 1):
        if i in wanted:
            out[i] = img
    return out


def evenly_spaced(length: int, n: int) -> list[int]:
    """``n`` frame indices spread evenly over ``0 .. length-1``, first and last included (fewer if short)."""
    if length <= 0:
        return []
    n = max(1, min(n, length))
    if n == 1:
        return [0]
    return sorted({int(v) for v in np.rint(np.linspace(0, length - 1, n))})
