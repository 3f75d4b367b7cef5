"""Write episodes as a LeRobot v3.0 dataset (the compile stage and the sample generator share it).

Through lerobot's own API, ``LeRobotDataset.create(..., root=...)``, one ``save_episode`` per episode,
``finalize`` once; or, for a state-only ``bulk`` dataset whose writer is asked for it, straight to
lerobot's files (``direct``, below). Two modes, chosen by ``compile.writer`` in ``params.yaml``, write
datasets that load identically (``tests/tasks/test_compile.py`` checks it):

``add_frame``
    lerobot's recording loop, unchanged: ``add_frame`` per frame, then ``save_episode()``. Camera
    frames go through lerobot's PNG round trip before encoding.
``bulk`` (default)
    Whole columns at once. A state-only episode is handed to ``save_episode(episode_data=buffer)``
    as one buffer of arrays (the public alternative to ``add_frame``). With cameras, frames still enter
    through ``add_frame`` (it is what starts lerobot's encoder for the episode), but the dataset is
    created with lerobot's ``streaming_encoding``, which encodes frames in a thread instead of writing
    and re-reading PNGs; the encoder queue is sized to the longest episode so no frame is ever dropped
    (lerobot drops frames when the queue is full, a live-recording behaviour).
    Also, lerobot 0.4.4's ``save_episode`` runs ``embed_images``, a per-row ``datasets.map`` that only
    does work for ``image``-dtype columns; it cost ~75 % of the time of a state-only episode. The
    compiled dataset never has such a column (cameras are videos, stored outside Parquet), so while
    this writer is open that helper is bypassed, and only when ``hf_features`` holds no ``Image``.
    The Parquet written is the same table (only the ``datasets`` fingerprint in the schema metadata
    differs, a random cache id). Finally ``save_episode`` looks every frame's task up in a pandas
    frame (~0.2 ms a frame); this writer's own metadata object answers repeated look-ups of a task that
    already has an index from a memo (indices never change once assigned; unknown tasks still go to
    lerobot).

``direct`` (``EpisodeWriter(direct=True)``, what compile asks for; ``bulk`` mode, no camera)
    A dataset without cameras (compile's ``video: reference`` and ``none``) is written by
    :class:`tasks.dataset.direct_writer.DirectWriter` instead of lerobot's ``save_episode``: the same
    files, byte for byte, written straight with pyarrow, about 50x faster per episode (see that module;
    ``tests/tasks/test_direct_writer.py`` compares the two). Datasets with cameras to encode,
    ``add_frame`` mode, and a lerobot version the direct writer was not checked against keep lerobot's
    writer. There is no ``LeRobotDataset`` object on this path (``dataset`` is ``None``).

Measured on the 50-episode ALOHA sample (20,000 source frames, 29,326 compiled, state only, 2 busy
cores): lerobot's loop 65 s of writing, ``bulk`` about 10 s; see the commit message for the command.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np

log = logging.getLogger(__name__)

Mode = Literal["bulk", "add_frame"]


def _identity(dataset: Any) -> Any:
    return dataset


@contextlib.contextmanager
def _cheap_fingerprints() -> Iterator[None]:
    """Skip ``datasets``' fingerprint of each episode's in-memory table (a dill pickle of the whole table,
    about a third of ``save_episode``'s time for a short episode). The fingerprint only names ``datasets``'
    cache entries; it is not written to the dataset (the Parquet schema metadata holds the features only),
    so a counter serves."""
    import itertools

    import datasets.arrow_dataset as ad

    original = ad.generate_fingerprint
    counter = itertools.count()
    ad.generate_fingerprint = lambda dataset: f"espada-{next(counter):016x}"
    try:
        yield
    finally:
        ad.generate_fingerprint = original


def canonical_stats(root: Path) -> None:
    """Re-write ``meta/stats.json`` with sorted keys: lerobot 0.4.4 writes it in the iteration order of a
    set of feature names, which depends on the interpreter's hash seed, so two identical runs would
    write the same statistics in a different order (and DVC would see two different outputs)."""
    import json

    path = Path(root) / "meta" / "stats.json"
    if path.is_file():
        doc = json.loads(path.read_text())
        path.write_text(json.dumps(doc, indent=4, sort_keys=True))


def _remove_empty_dirs(root: Path) -> None:
    """Remove ``root`` if the tree under it holds no file."""
    if root.is_dir() and not any(p.is_file() for p in root.rglob("*")):
        shutil.rmtree(root)


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """Hide ``datasets``' per-episode 'Map' progress bars (the stage has its own over episodes)."""
    import datasets

    was = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was:
            datasets.enable_progress_bars()


class EpisodeWriter:
    """One compiled LeRobot dataset being written; use as a context manager (finalizes on success).

    ``features`` uses lerobot's feature spec (``{"dtype", "shape", "names"}``); numeric columns are
    float32, cameras ``video``. ``root`` must not exist yet (lerobot creates it).
    """

    def __init__(
        self,
        root: Path,
        repo_id: str,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        robot_type: str | None = None,
        mode: Mode = "bulk",
        vcodec: str = "libsvtav1",
        max_episode_frames: int = 1,
        direct: bool = False,
        chunks_size: int | None = None,
        data_files_size_in_mb: int | None = None,
    ) -> None:
        from tasks.dataset import direct_writer

        self.mode = mode
        self.fps = int(fps)
        self.features = {k: dict(v) for k, v in features.items()}
        self.video_keys = [k for k, f in self.features.items() if f["dtype"] == "video"]
        self.numeric_keys = [k for k, f in self.features.items() if f["dtype"] != "video"]
        self.episodes = 0
        self.frames = 0
        self._stack = contextlib.ExitStack()
        self._direct: direct_writer.DirectWriter | None = None
        if direct and mode == "bulk" and direct_writer.supports(self.features):
            if direct_writer.lerobot_checked():
                self._direct = direct_writer.DirectWriter(
                    Path(root),
                    repo_id,
                    self.fps,
                    self.features,
                    robot_type=robot_type,
                    chunks_size=chunks_size,
                    data_files_size_in_mb=data_files_size_in_mb,
                )
                self.root = Path(root)
                self.dataset: Any = None  # no LeRobotDataset object on this path
                return
            import lerobot

            log.warning(
                "lerobot %s: the direct writer reproduces lerobot %s's files only; writing through "
                "lerobot's own (slower) writer",
                lerobot.__version__,
                ", ".join(direct_writer.CHECKED_LEROBOT),
            )
        from lerobot.datasets.lerobot_dataset import LeRobotDataset  # torch: not on the direct path

        kwargs: dict[str, Any] = {}
        if mode == "bulk" and self.video_keys:
            kwargs = {"streaming_encoding": True, "encoder_queue_maxsize": int(max_episode_frames) + 1}
        self.dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=self.fps,
            features=self.features,
            root=root,
            robot_type=robot_type,
            use_videos=bool(self.video_keys),
            vcodec=vcodec,
            **kwargs,
        )
        self.root = Path(self.dataset.root)
        if chunks_size is not None or data_files_size_in_mb is not None:
            self.dataset.meta.update_chunk_settings(
                chunks_size=chunks_size, data_files_size_in_mb=data_files_size_in_mb
            )
        if mode == "bulk":
            self._memoise_task_index()

    def _memoise_task_index(self) -> None:
        meta = self.dataset.meta
        lookup = meta.get_task_index
        known: dict[str, int] = {}

        def get_task_index(task: str) -> int | None:
            if task in known:
                return known[task]
            index = lookup(task)
            if index is not None:
                known[task] = index
            return index

        meta.get_task_index = get_task_index

    @property
    def direct(self) -> bool:
        """Whether this dataset is written by the direct writer (else by lerobot's)."""
        return self._direct is not None

    @property
    def direct_cpu_seconds(self) -> dict[str, float] | None:
        """The direct writer's CPU seconds by part (:attr:`~tasks.dataset.direct_writer.DirectWriter.cpu_seconds`);
        ``None`` for lerobot's writer."""
        return None if self._direct is None else dict(self._direct.cpu_seconds)

    @property
    def chunks_size(self) -> int:
        """Files per ``chunk-XXX`` folder (``meta/info.json`` ``chunks_size``)."""
        if self._direct is not None:
            return int(self._direct.info["chunks_size"])
        return int(self.dataset.meta.chunks_size)

    def __enter__(self) -> EpisodeWriter:
        if self._direct is not None:
            return self
        self._stack.enter_context(quiet_datasets())
        if self.mode == "bulk":
            self._stack.enter_context(self._skip_image_embedding())
            self._stack.enter_context(_cheap_fingerprints())
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if self._direct is not None:
            if exc_type is None:
                self._direct.finalize()  # stats.json already canonical
            else:
                self._direct.close()
            return
        try:
            if exc_type is None:
                self.dataset.finalize()
                canonical_stats(Path(self.dataset.root))
                _remove_empty_dirs(Path(self.dataset.root) / "images")  # left by lerobot's PNG path
            else:
                with contextlib.suppress(Exception):
                    self.dataset.clear_episode_buffer(delete_images=False)
                with contextlib.suppress(Exception):
                    self.dataset.finalize()
        finally:
            self._stack.close()

    @contextlib.contextmanager
    def _skip_image_embedding(self) -> Iterator[None]:
        import datasets
        import lerobot.datasets.lerobot_dataset as lds

        has_images = any(isinstance(f, datasets.Image) for f in self.dataset.hf_features.values())
        if has_images or not hasattr(lds, "embed_images"):
            yield
            return
        original = lds.embed_images
        lds.embed_images = _identity
        try:
            yield
        finally:
            lds.embed_images = original

    def _check(self, columns: Mapping[str, np.ndarray], images: Mapping[str, np.ndarray]) -> int:
        if set(columns) != set(self.numeric_keys) or set(images) != set(self.video_keys):
            raise ValueError(
                f"episode has columns {sorted(columns) + sorted(images)}; the dataset was created "
                f"with {sorted(self.features)}"
            )
        sizes = {k: len(v) for k, v in {**columns, **images}.items()}
        n = next(iter(sizes.values()))
        if any(s != n for s in sizes.values()) or n == 0:
            raise ValueError(f"episode columns must have one equal, non-zero length; got {sizes}")
        for k, v in columns.items():
            want = (n, *self.features[k]["shape"])
            dtype = np.dtype(self.features[k]["dtype"])
            if v.shape != want or v.dtype != dtype:
                raise ValueError(f"column {k!r}: got {v.dtype} {v.shape}, expected {dtype} {want}")
        for k, v in images.items():
            want = (n, *self.features[k]["shape"])
            if v.shape != want or v.dtype != np.uint8:
                raise ValueError(f"camera {k!r}: got {v.dtype} {v.shape}, expected uint8 {want} (H, W, C)")
        return n

    def write_episode(
        self,
        task: str,
        columns: Mapping[str, np.ndarray],
        images: Mapping[str, np.ndarray] | None = None,
        timestamps: np.ndarray | None = None,
        episode_columns: Mapping[str, Any] | None = None,
    ) -> None:
        """Append one episode: ``columns`` are ``(n, *shape)`` arrays of their feature's dtype, ``images``
        ``(n, H, W, 3)`` uint8. ``timestamps`` (bulk mode, no images): each row's own timestamp instead of
        ``frame_index / fps`` (compile's reference videos keep the source frames' timestamps).
        ``episode_columns``: extra ``meta/episodes`` columns of this episode (direct writer only; see
        :meth:`tasks.dataset.direct_writer.DirectWriter.write_episode`)."""
        images = dict(images or {})
        n = self._check(columns, images)
        if timestamps is not None and (self.mode != "bulk" or images or len(timestamps) != n):
            raise ValueError("row timestamps are written by the bulk writer, without images, one per row")
        if episode_columns and self._direct is None:
            raise RuntimeError("only the direct writer takes extra episode columns")
        if self._direct is not None:
            self._direct.write_episode(task, columns, timestamps, episode_columns)
            self.episodes += 1
            self.frames += n
            return
        ds = self.dataset
        if self.mode == "add_frame" or images:
            for i in range(n):
                frame: dict[str, Any] = {k: v[i] for k, v in columns.items()}
                frame.update({k: v[i] for k, v in images.items()})
                frame["task"] = task
                ds.add_frame(frame)
            ds.save_episode()
        else:
            buffer = ds.create_episode_buffer()
            buffer["size"] = n
            buffer["task"] = [task] * n
            buffer["frame_index"] = np.arange(n, dtype=np.int64)
            # What add_frame stores: frame_index / fps (cast to the float32 feature on write).
            buffer["timestamp"] = (
                np.arange(n, dtype=np.float64) / self.fps
                if timestamps is None
                else np.asarray(timestamps, dtype=np.float64)
            )
            for k, v in columns.items():
                buffer[k] = np.ascontiguousarray(v)
            ds.save_episode(episode_data=buffer)
        self.episodes += 1
        self.frames += n
