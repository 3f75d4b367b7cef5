"""Decoding an episode's camera frames with PyAV: the one video module (tracks, compile, the VLM, the studio).

Frame ``i`` of an episode is the decoded frame whose presentation time is ``from_timestamp + i / fps``
(LeRobot v3.0 packs many episodes into one MP4 per camera and locates one by
``[from_timestamp, to_timestamp)``; v2.1 has one MP4 per episode), matched to the nearest frame
period. Every reader below walks the same :func:`_episode_frames` generator; they differ only in what
they keep and in how strict they are about gaps:

    for chunk in iter_frame_chunks(ref, fps, length, chunk=32): ...   # every frame, in order; a gap is an error
    frames = sample_frames(ref, fps, length, [0, 40, 80])            # {index: (H, W, 3)}, only those
    frames = decode_episode_frames(ref, fps, length, needed=kept)    # (length, H, W, 3), zeros where not needed

A frame missing from the video where it is needed is a :class:`VideoDecodeError` naming the file,
camera and frame.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import av.logging
import numpy as np

from tasks.dataset.reader import VideoRef
from tasks.errors import EspadaError


class VideoDecodeError(EspadaError, ValueError):
    """A video does not hold the frames its metadata promises; names the file, camera and frame."""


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


def _pixel_format(stream: Any, depth: bool) -> str:
    if not depth:
        return "rgb24"
    fmt = stream.codec_context.pix_fmt or ""
    return "gray16le" if ("16" in fmt or "12" in fmt or "10" in fmt) else "gray"


def _episode_frames(
    ref: VideoRef, fps: float, end: int, depth: bool = False
) -> Iterator[tuple[int, Any, str]]:
    """``(frame_index, av frame, pixel format)`` for the decoded frames of the episode window with
    index ``< end``, in order, each index once (duplicate timestamps dropped)."""
    start = float(ref.from_timestamp or 0.0)
    to = float(ref.to_timestamp) if ref.to_timestamp is not None else None
    half = 0.5 / fps
    last = -1
    quiet_libav_logging()
    with av.open(str(ref.path)) as container:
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
                return
            i = round((t - start) * fps)
            if i >= end:
                return
            if i <= last:
                continue
            last = i
            yield i, frame, fmt


def iter_decoded(
    ref: VideoRef, fps: float, length: int, stop: int | None = None, depth: bool = False
) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame_index, image)`` for every frame ``0 .. min(length, stop) - 1`` in order; a gap is an error."""
    end = length if stop is None else min(length, stop)
    if end <= 0:
        return
    start = float(ref.from_timestamp or 0.0)
    expected = 0
    for i, frame, fmt in _episode_frames(ref, fps, end, depth):
        if i > expected:
            raise VideoDecodeError(
                f"{ref.path}: camera {ref.camera!r}: frame {expected} (time {start + expected / fps:.3f} s) is "
                f"missing; the next decoded frame is {i}"
            )
        yield i, frame.to_ndarray(format=fmt)
        expected += 1
    if expected < end:
        raise VideoDecodeError(
            f"{ref.path}: camera {ref.camera!r}: the video ends after {expected} frame(s); the episode has "
            f"{length} (needed frames 0..{end - 1} at {fps:g} fps from {start:.3f} s)"
        )


def iter_frame_chunks(
    ref: VideoRef, fps: float, length: int, chunk: int = 32, stop: int | None = None, depth: bool = False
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


def _missing(ref: VideoRef, fps: float, missing: np.ndarray) -> VideoDecodeError:
    start = float(ref.from_timestamp or 0.0)
    stop = ref.to_timestamp
    first = int(missing[0])
    return VideoDecodeError(
        f"{ref.path}: camera {ref.camera!r}: {missing.size} needed frame(s) not found (first: frame {first}, "
        f"time {start + first / fps:.3f} s; episode window [{start:.3f}, "
        f"{'end' if stop is None else f'{float(stop):.3f}'}) s at {fps:g} fps)"
    )


def sample_frames(ref: VideoRef, fps: float, length: int, indices: Iterable[int]) -> dict[int, np.ndarray]:
    """Only the frames ``indices`` of the episode (decoded in one pass, only those converted)."""
    want = sorted({int(i) for i in indices})
    if not want:
        return {}
    if want[0] < 0 or want[-1] >= length:
        raise VideoDecodeError(f"{ref.path}: frames {want} requested; the episode has frames 0..{length - 1}")
    wanted = set(want)
    out = {}
    for i, frame, fmt in _episode_frames(ref, fps, want[-1] + 1):
        if i in wanted:
            out[i] = frame.to_ndarray(format=fmt)
    missing = np.array([i for i in want if i not in out], dtype=np.int64)
    if missing.size:
        raise _missing(ref, fps, missing)
    return out


def decode_episode_frames(
    ref: VideoRef,
    fps: float,
    length: int,
    needed: np.ndarray | None = None,
    shape: tuple[int, ...] | None = None,
) -> np.ndarray:
    """Frames ``0 .. length-1`` of one episode and camera as ``(length, H, W, 3)`` uint8 RGB.

    Only the frames in ``needed`` (all when ``None``) are converted to RGB and stored (zeros elsewhere);
    the others are decoded (the codec requires it) and dropped. A needed frame absent from the video, or a
    frame size other than ``shape`` (the dataset's declared ``(H, W, C)``), is a :class:`VideoDecodeError`.
    """
    want = np.zeros(length, dtype=bool)
    if needed is None:
        want[:] = True
    else:
        want[np.asarray(needed, dtype=np.int64)] = True
    got = np.zeros(length, dtype=bool)
    out: np.ndarray | None = None
    last = int(np.flatnonzero(want)[-1]) + 1 if want.any() else 0
    for i, frame, fmt in _episode_frames(ref, fps, last):
        if not want[i]:
            continue
        rgb = frame.to_ndarray(format=fmt)
        if out is None:
            if shape is not None and tuple(rgb.shape) != tuple(shape):
                raise VideoDecodeError(
                    f"{ref.path}: frames are {tuple(rgb.shape)} (H, W, C) but the dataset declares {tuple(shape)}"
                )
            out = np.zeros((length, *rgb.shape), dtype=np.uint8)
        out[i] = rgb
        got[i] = True
    missing = np.flatnonzero(want & ~got)
    if missing.size or out is None:
        raise _missing(ref, fps, missing if missing.size else np.zeros(1, dtype=np.int64))
    return out


def evenly_spaced(length: int, n: int) -> list[int]:
    """``n`` frame indices spread evenly over ``0 .. length-1``, first and last included (fewer if short)."""
    if length <= 0:
        return []
    n = max(1, min(n, length))
    if n == 1:
        return [0]
    return sorted({int(v) for v in np.rint(np.linspace(0, length - 1, n))})


__all__ = [
    "FrameChunk",
    "VideoDecodeError",
    "decode_episode_frames",
    "evenly_spaced",
    "iter_decoded",
    "iter_frame_chunks",
    "quiet_libav_logging",
    "sample_frames",
]


def check_video(path: Path, camera: str, fps: float, end: float) -> None:
    """Raise :class:`VideoDecodeError` unless ``path`` is a video that decodes up to ``end`` seconds.

    What compile checks before it links or re-encodes a source video (a truncated or random-byte file
    would otherwise be linked into the compiled dataset with its camera kept): the container header
    opens and has a video stream, its duration reaches ``end`` (the latest episode end that uses the
    file: ``from_timestamp + length / fps``), and the frame at ``end - 1 / fps`` decodes. Only the last
    group of pictures is decoded, so this costs milliseconds, not a decode of the episode.
    """
    half = 0.5 / fps
    target = max(0.0, end - 1.0 / fps)
    where = f"{path}: camera {camera!r}"
    quiet_libav_logging()
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise VideoDecodeError(f"{where}: the file has no video stream")
            stream = container.streams.video[0]
            duration = None
            if container.duration:
                duration = container.duration / 1_000_000
            elif stream.duration and stream.time_base is not None:
                duration = float(stream.duration * stream.time_base)
            if duration is None or duration < end - 1.5 / fps:
                lasts = "has no duration" if duration is None else f"lasts {duration:.3f} s"
                raise VideoDecodeError(
                    f"{where}: the video {lasts} but its episodes need {end:.3f} s at {fps:g} fps "
                    "(truncated, or the metadata's lengths are wrong)"
                )
            if stream.time_base is not None:
                container.seek(int(max(0.0, target - half) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.time is not None and float(frame.time) >= target - half:
                    return
    except (av.FFmpegError, OSError, UnicodeDecodeError) as e:
        raise VideoDecodeError(f"{where}: not a readable video ({type(e).__name__}: {e})") from e
    raise VideoDecodeError(f"{where}: the frame at {target:.3f} s does not decode (the file is truncated)")
