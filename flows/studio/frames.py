"""Camera frames for the episode view, as JPEGs, frame-accurate.

An episode's video is decoded once, front to back, with PyAV (:func:`tasks.video.iter_decoded`:
frame ``i`` is the frame at ``from_timestamp + i / fps``, so v2.1 and v3.0 files both work), each frame
encoded to JPEG (OpenCV, :func:`tasks.dataset.frames.encode_jpeg`) as it arrives. A request for a frame waits only until the decoder reaches
it; later requests are served from memory. The most recently used ``max_videos`` episode-cameras are
kept (a 400-frame 480x640 episode is about 10 MB of JPEG).
"""

from __future__ import annotations

import atexit
import threading
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from tasks.dataset.frames import encode_jpeg as frame_jpeg
from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.errors import EspadaError
from tasks.video import iter_decoded

JPEG_QUALITY = 85


class FrameError(DatasetError):
    """A frame the episode's video cannot give (out of range, or the file is shorter or unreadable)."""

    status = 404


class FramesUnavailable(EspadaError):
    """The frame cache is closing, or the decoder has not reached the frame in time: ask again later."""

    status = 503


def encode_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """A frame as the page shows it: :func:`tasks.dataset.frames.encode_jpeg`, 16-bit depth streams scaled
    to 8 bits first."""
    img = rgb[..., 0] if rgb.ndim == 3 and rgb.shape[2] == 1 else rgb
    if img.dtype != np.uint8:
        img = (img.astype(np.float32) * (255.0 / max(float(img.max()), 1.0))).astype(np.uint8)
    return frame_jpeg(img, quality)


@dataclass
class EpisodeVideo:
    """The JPEG frames of one episode and camera, filled by a decoding thread."""

    length: int
    frames: list[bytes | None] = field(default_factory=list)
    error: str | None = None
    done: bool = False
    closed: bool = False
    cond: threading.Condition = field(default_factory=threading.Condition)

    def get(self, i: int, timeout: float = 30.0) -> bytes:
        with self.cond:
            ok = self.cond.wait_for(lambda: self.frames[i] is not None or self.done, timeout)
            img = self.frames[i]
            if img is not None:
                return img
            if not ok:
                raise FramesUnavailable(f"frame {i} not decoded after {timeout:.0f} s")
            if self.closed:
                raise FramesUnavailable("the studio is stopping: its frame cache was closed")
            raise FrameError(self.error or f"frame {i} is not in the video")


_OPEN: weakref.WeakSet[FrameCache] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """Stop and join every decoding thread before the interpreter finalises: a daemon thread killed
    inside FFmpeg's C++ aborts the process ("terminate called without an active exception")."""
    for cache in list(_OPEN):
        cache.close()


class FrameCache:
    def __init__(self, reader: DatasetReader, max_videos: int = 8) -> None:
        self.reader = reader
        self.max_videos = max_videos
        self._videos: OrderedDict[tuple[int, str], EpisodeVideo] = OrderedDict()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        _OPEN.add(self)

    def close(self, timeout: float = 10.0) -> None:
        """Stop the decoding threads (each finishes the frame it is on) and wait for them."""
        self._stop.set()
        for t in list(self._threads):
            t.join(timeout)

    def cameras(self, episode: int) -> list[dict[str, object]]:
        """Every camera of the episode and whether its video is on disk."""
        meta = self.reader.episode(episode)
        return [{"key": cam, "video": ref.exists} for cam, ref in meta.videos.items()]

    def video(self, episode: int, camera: str) -> EpisodeVideo:
        key = (episode, camera)
        with self._lock:
            v = self._videos.get(key)
            if v is not None:
                self._videos.move_to_end(key)
                return v
            ref = self.reader.video(episode, camera)  # raises naming the file when absent
            length = self.reader.episode(episode).length
            v = EpisodeVideo(length, [None] * length)
            self._videos[key] = v
            while len(self._videos) > self.max_videos:
                self._videos.popitem(last=False)
        t = threading.Thread(
            target=self._decode, args=(v, ref, length), name=f"decode-{episode}-{camera}", daemon=True
        )
        with self._lock:
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()
        return v

    def _decode(self, v: EpisodeVideo, ref: object, length: int) -> None:
        try:
            for i, img in iter_decoded(ref, self.reader.info.fps, length):  # type: ignore[arg-type]
                if self._stop.is_set():
                    v.error, v.closed = "the frame cache was closed", True
                    break
                jpg = encode_jpeg(img)
                with v.cond:
                    v.frames[i] = jpg
                    v.cond.notify_all()
        except Exception as exc:  # reported to every waiting request, naming the file
            v.error = str(exc)
        finally:
            with v.cond:
                v.done = True
                v.cond.notify_all()

    def frame(self, episode: int, camera: str, index: int) -> bytes:
        v = self.video(episode, camera)
        if not 0 <= index < v.length:
            raise FrameError(f"episode {episode}: frame {index} out of range [0, {v.length})")
        return v.get(index)
