"""The compile stage's camera/video policy: which cameras a compiled dataset keeps, for which episodes.

lerobot needs every episode of a dataset to have every camera. :func:`select_cameras` checks each source
camera's videos (present, and decoding to the end: :func:`unreadable_videos`) for the episodes compiled,
and ``compile.missing_video`` decides what a gap costs: the camera, those episodes, or the run.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.params import CompileParams
from tasks.video import VideoDecodeError, check_video


class MissingCameraWarning(UserWarning):
    """A camera is left out of the compiled dataset because its source videos are missing."""


def select_cameras(
    reader: DatasetReader, params: CompileParams, episodes: list[int]
) -> tuple[tuple[str, ...], list[int], dict[str, str]]:
    """Cameras of the compiled dataset, the episodes compiled, and what was left out (with the reason).

    lerobot needs every episode to have every camera: when some compiled episodes have no video of a
    camera, ``compile.missing_video`` says whether the camera (``drop_camera``) or those episodes
    (``drop_episodes``) are left out, or the compile fails; the choice is named in one warning line.
    ``image``-dtype cameras (frames inside Parquet) are not supported.
    """
    info = reader.info
    skipped: dict[str, str] = {}
    if not params.write_dataset:
        return (), episodes, {cam: "compile.write_dataset is false" for cam in info.cameras}
    if params.video == "none":
        return (), episodes, {cam: "compile.video is none" for cam in info.cameras}
    keep: list[str] = []
    chosen = list(episodes)
    for cam in info.cameras:
        if info.features[cam].dtype != "video":
            reason = "image-dtype camera (frames stored in Parquet) is not supported by compile"
            warnings.warn(
                f"{reader.root}: camera {cam!r} left out: {reason}", MissingCameraWarning, stacklevel=4
            )
            skipped[cam] = reason
            continue
        missing = [
            e
            for e in chosen
            if cam not in reader.episodes[e].videos or not reader.episodes[e].videos[cam].exists
        ]
        broken = unreadable_videos(reader, cam, [e for e in chosen if e not in set(missing)])
        if not missing and not broken:
            keep.append(cam)
            continue
        parts = []
        if missing:
            ex = reader.episodes[missing[0]].videos.get(cam)
            where = (
                ex.path.relative_to(reader.root).as_posix() if ex else "not listed in the episode metadata"
            )
            parts.append(
                f"source video missing for {len(missing)} of {len(chosen)} compiled episodes "
                f"(episodes {_ranges(missing)}; first: {where})"
            )
        if broken:
            parts.append(
                f"source video unreadable for {len(broken)} of {len(chosen)} compiled episodes "
                f"(episodes {_ranges(sorted(broken))}; first: {broken[min(broken)]})"
            )
        reason = "; ".join(parts)
        missing = sorted({*missing, *broken})
        if params.missing_video == "fail" or (
            params.missing_video == "drop_episodes" and len(missing) == len(chosen)
        ):
            raise DatasetError(
                f"{reader.root}: camera {cam!r}: {reason}; compile.missing_video is {params.missing_video}"
            )
        if params.missing_video == "drop_episodes":
            chosen = [e for e in chosen if e not in set(missing)]
            keep.append(cam)
            skipped[f"{cam}:episodes"] = reason
            warnings.warn(
                f"{reader.root}: camera {cam!r}: {reason}; those episodes are left out (compile.missing_video: "
                f"drop_episodes), {len(chosen)} compiled with the camera",
                MissingCameraWarning,
                stacklevel=4,
            )
            continue
        skipped[cam] = reason
        warnings.warn(
            f"{reader.root}: camera {cam!r} left out of the compiled dataset: {reason}; every episode is compiled "
            "without it (compile.missing_video: drop_episodes keeps the camera for the episodes that have it)",
            MissingCameraWarning,
            stacklevel=4,
        )
    return tuple(keep), chosen, skipped


def unreadable_videos(reader: DatasetReader, camera: str, episodes: list[int]) -> dict[int, str]:
    """The episodes among ``episodes`` whose ``camera`` video does not decode, each with why.

    Each source file is checked once (:func:`tasks.video.check_video`: header, duration against the
    latest episode end in it, the last frame decodes); a v3.0 file shared by many episodes is checked
    up to the end of the last of them.
    """
    fps = float(reader.info.fps)
    by_file: dict[Path, list[int]] = {}
    for e in episodes:
        by_file.setdefault(reader.episodes[e].videos[camera].path, []).append(e)
    broken: dict[int, str] = {}
    for path, eps in by_file.items():
        end = max(
            float(reader.episodes[e].videos[camera].from_timestamp or 0.0) + reader.episodes[e].length / fps
            for e in eps
        )
        try:
            check_video(path, camera, fps, end)
        except VideoDecodeError as e:
            broken.update({ep: str(e) for ep in eps})
    return broken


def _ranges(eps: list[int]) -> str:
    from tasks.dataset.reader import _ranges as ranges

    return ranges(eps)
