"""The compile stage: casual/precision labels + a LeRobot dataset -> an accelerated LeRobot dataset.

    espada stage compile --dataset DIR --labels DIR|FILE --out DIR [--params params.yaml]
    compile_dataset(inputs, params, out_dir) -> StageResult   (tasks.contract)

Per source episode, in order and one at a time (bounded memory): labels -> maximal label runs -> RBD
replicas (:func:`tasks.compile.rbd.plan_replicas`) -> one compiled episode per replica, whose frame ``i``
is the source observation at the ``i``-th kept frame with the action that reaches the next kept frame
(:func:`~tasks.compile.rbd.action_frames`) and the Eq. 4 chunk horizon ``K'``
(:func:`~tasks.compile.rbd.chunk_horizons`). The compiled dataset keeps the source's frame rate: the
policy trained on it runs at the same control rate and so moves faster.

Outputs in ``out_dir`` (the staging folder the contract publishes whole):

* the LeRobot v3.0 dataset (``meta/``, ``data/``, ``videos/``), unless ``write_dataset`` is false;
* ``replicas.parquet`` (schema ``replicas``): one row per compiled frame, mapping it to its source;
* ``compile.json``: counts, speed-up, the recommended ``K'`` and the ``lerobot-train`` flags using it
  (no timings or absolute paths: those go to the run record, so identical runs give identical files).

Memory
    One source episode at a time (the reader holds one data file's numeric columns). With cameras, the
    frames the replicas need are decoded once per episode and camera and held as ``(T, H, W, 3)``
    uint8 (about 370 MB for 400 frames at 480x640), plus lerobot's encoder queue of one replica.

Geometry for Eq. 4
    The paper measures displacement on end-effector positions. The datasets handled here do not carry
    them, so ``x`` is the joint-space ``observation.state`` (all dimensions, grippers included);
    ``compile.json`` records which signal was used.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections.abc import Iterator, Mapping
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tasks.compile.contact import CONTACT, contact_codes, oracle_tool_points
from tasks.compile.labels import LabelsError, load_frame_codes
from tasks.compile.rbd import (
    Replica,
    action_frames,
    chunk_horizons,
    plan_replicas,
    recommend_horizon,
    replica_count,
)
from tasks.compile.reference import ReferencePlan, attach_reference_videos, plan_reference_videos
from tasks.compile.targets import compiled_actions
from tasks.contract import StageInputs, StageResult
from tasks.dataset.reader import (
    ACTION,
    ENV_STATE,
    STATE,
    DatasetError,
    DatasetInfo,
    DatasetReader,
    gripper_dims,
)
from tasks.dataset.writer import EpisodeWriter
from tasks.errors import InputError
from tasks.params import CompileParams, Params
from tasks.progress import Bar, progress_bar
from tasks.schemas import LABELS, REPLICAS_FILE, TableWriter
from tasks.video import VideoDecodeError, check_video, decode_episode_frames

log = logging.getLogger(__name__)

STAGE = "compile"
COMPILE_JSON = "compile.json"
GEOMETRY = STATE


class MissingCameraWarning(UserWarning):
    """A camera is left out of the compiled dataset because its source videos are missing."""


PROVENANCE = {
    "source_episode_index": "the source episode this compiled frame's observation comes from",
    "source_frame_index": "the source frame whose observation this compiled frame is",
    "espada_label": "0 casual, 1 precision (the label that chose the frame's downsampling factor)",
}
"""Per-frame provenance features of a compiled dataset (int64, shape (1,)), visible to any training
script and to ``lerobot-dataset-viz``."""


def compiled_features(
    info: DatasetInfo, cameras: tuple[str, ...], reencode: bool = True
) -> dict[str, dict[str, Any]]:
    """lerobot feature spec of the compiled dataset: the source's state, action and env state, the
    provenance features and (re-encoded) cameras; reference cameras are attached after writing."""
    out: dict[str, dict[str, Any]] = {}
    for key in (STATE, ACTION, ENV_STATE):
        if key in info.features:
            f = info.features[key]
            names = list(f.names) if f.names and len(f.names) == info.dim(key) else None
            out[key] = {"dtype": "float32", "shape": tuple(f.shape), "names": names}
    for key in PROVENANCE:
        out[key] = {"dtype": "int64", "shape": (1,), "names": None}
    if reencode:
        for cam in cameras:
            out[cam] = {
                "dtype": "video",
                "shape": tuple(info.features[cam].shape),
                "names": ["height", "width", "channels"],
            }
    return out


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
                f"{reader.root}: camera {cam!r} left out: {reason}", MissingCameraWarning, stacklevel=3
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
                stacklevel=3,
            )
            continue
        skipped[cam] = reason
        warnings.warn(
            f"{reader.root}: camera {cam!r} left out of the compiled dataset: {reason}; every episode is compiled "
            "without it (compile.missing_video: drop_episodes keeps the camera for the episodes that have it)",
            MissingCameraWarning,
            stacklevel=3,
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


_LABEL_NAMES = pa.array(LABELS, pa.string())


def person_codes(codes: np.ndarray) -> np.ndarray:
    """Label codes as the person's labels: a contact frame (:data:`~tasks.compile.contact.CONTACT`) is a
    precision frame whose factor was refined; ``replicas.parquet``'s ``factor`` column shows it."""
    out = np.asarray(codes).astype(np.int64)
    out[out == CONTACT] = LABELS.index("precision")
    return out


def replica_rows(replica_episode: int, source_episode: int, cr: CompiledReplica) -> pa.Table:
    """Rows of ``replicas.parquet`` for one compiled episode (undefined ``K'`` is null)."""
    rep, kh = cr.replica, cr.chunk_horizon
    n = rep.frames.size
    return pa.table(
        {
            "replica_episode": pa.array(np.full(n, replica_episode, dtype=np.int64)),
            "replica_frame": pa.array(np.arange(n, dtype=np.int64)),
            "source_episode": pa.array(np.full(n, source_episode, dtype=np.int64)),
            "source_frame": pa.array(rep.frames),
            "action_frame": pa.array(cr.action_frames),
            "replica": pa.array(np.full(n, rep.m, dtype=np.int32)),
            "label": _LABEL_NAMES.take(pa.array(person_codes(cr.codes))),
            "factor": pa.array(rep.factors),
            "chunk_horizon": pa.array(kh, mask=kh < 0),
        }
    )


def _episode_task(tasks: tuple[str, ...], episode: int) -> str:
    if not tasks:
        return "unspecified task"
    if len(tasks) > 1:
        log.warning(
            "episode %d lists %d tasks; its compiled replicas carry the first, %r",
            episode,
            len(tasks),
            tasks[0],
        )
    return tasks[0]


def _horizon_summary(hist: np.ndarray, chunk_size: int) -> dict[str, Any]:
    total = int(hist.sum())
    if total == 0:
        return {"frames": 0, "median": None, "mean": None, "p10": None, "p90": None}
    cum = np.cumsum(hist)

    def q(p: float) -> int:
        return int(np.searchsorted(cum, max(1, int(np.ceil(p * total)))))

    return {
        "frames": total,
        "median": recommend_horizon(hist, chunk_size),
        "mean": round(float((np.arange(hist.size) * hist).sum() / total), 3),
        "p10": q(0.10),
        "p90": q(0.90),
    }


@dataclass(frozen=True)
class CompiledReplica:
    """One compiled episode before writing: which source frames, which actions, and ``K'`` per frame."""

    replica: Replica
    action_frames: np.ndarray
    chunk_horizon: np.ndarray
    """``K'`` per kept frame; ``-1`` where undefined (no motion over the original horizon)."""
    codes: np.ndarray
    """Label code per kept frame."""


def plan_episode(
    codes: np.ndarray, state: np.ndarray, factor_of: dict[int, int], params: CompileParams
) -> tuple[list[CompiledReplica], int, int]:
    """Compiled replicas of one source episode, with the counts of replicas left out.

    Returns ``(replicas, empty_or_duplicate, too_short)``: RBD replicas that keep at least
    ``params.min_replica_frames`` frames, each with its stride-end action frames and Eq. 4 ``K'``.
    """
    n = codes.size
    planned = plan_replicas(codes, factor_of)
    skipped = replica_count(codes, factor_of) - len(planned)
    out, short = [], 0
    for rep in planned:
        if rep.frames.size < params.min_replica_frames:
            short += 1
            continue
        out.append(
            CompiledReplica(
                rep,
                action_frames(rep.frames, n),
                chunk_horizons(state, rep.frames, params.chunk_size),
                codes[rep.frames],
            )
        )
    return out, skipped, short


@dataclass
class _Tally:
    """Counts and ``K'`` histograms over the whole run (bounded: one bin per possible ``K'``)."""

    chunk_size: int
    counts: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            (
                "source_episodes",
                "frames_in",
                "frames_out",
                "replicas",
                "replicas_empty_or_duplicate",
                "replicas_too_short",
                "frames_uncovered",
            ),
            0,
        )
    )
    label_in: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABELS, 0))
    label_out: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABELS, 0))
    undefined: int = 0
    contact_in: int = 0
    contact_out: int = 0
    speedup_sum: float = 0.0
    hist: np.ndarray = field(init=False)
    hist_by_label: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        self.hist = np.zeros(self.chunk_size + 1, dtype=np.int64)
        self.hist_by_label = {lab: np.zeros(self.chunk_size + 1, dtype=np.int64) for lab in LABELS}

    def add_episode(
        self, codes: np.ndarray, compiled: list[CompiledReplica], skipped: int, short: int
    ) -> None:
        n = codes.size
        covered = np.zeros(n, dtype=bool)
        for cr in compiled:
            covered[cr.replica.frames] = True
        self.counts["source_episodes"] += 1
        self.counts["frames_in"] += n
        self.counts["replicas_empty_or_duplicate"] += skipped
        self.counts["replicas_too_short"] += short
        self.counts["frames_uncovered"] += int(n - covered.sum())
        self.contact_in += int((codes == CONTACT).sum())
        for code, lab in enumerate(LABELS):
            self.label_in[lab] += int((person_codes(codes) == code).sum())
        for cr in compiled:
            kh, ok = cr.chunk_horizon, cr.chunk_horizon > 0
            self.hist += np.bincount(kh[ok], minlength=self.chunk_size + 1)
            self.contact_out += int((cr.codes == CONTACT).sum())
            pc = person_codes(cr.codes)
            for code, lab in enumerate(LABELS):
                mine = pc == code
                self.hist_by_label[lab] += np.bincount(kh[ok & mine], minlength=self.chunk_size + 1)
                self.label_out[lab] += int(mine.sum())
            self.undefined += int((~ok).sum())
            self.counts["replicas"] += 1
            self.counts["frames_out"] += int(cr.replica.frames.size)
            self.speedup_sum += n / cr.replica.frames.size

    def summary(self) -> dict[str, Any]:
        reps = self.counts["replicas"]
        return {
            **self.counts,
            "label_frames_in": self.label_in,
            "label_frames_out": self.label_out,
            "contact_frames_in": self.contact_in,
            "contact_frames_out": self.contact_out,
            "mean_speedup": round(self.speedup_sum / reps, 4) if reps else None,
            "chunk_horizon": {
                "recommended": recommend_horizon(self.hist, self.chunk_size),
                "rule": "median of the per-frame K' of all compiled frames, rounded, clipped to [1, chunk_size]",
                "undefined_frames": self.undefined,
                **_horizon_summary(self.hist, self.chunk_size),
                "by_label": {
                    lab: _horizon_summary(h, self.chunk_size) for lab, h in self.hist_by_label.items()
                },
            },
        }


def default_repo_id(dataset: Path, origin: Mapping[str, str]) -> str:
    """``NAMESPACE/NAME_espada`` for a hub source (its namespace kept), else ``FOLDER_espada``."""
    source = origin.get("repo_id")
    if source and "/" in source:
        namespace, name = source.split("/", 1)
        return f"{namespace}/{name}_espada"
    return f"{Path(dataset).name}_espada"


def compile_dataset(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Compile an accelerated LeRobot dataset from the ``dataset`` input and its casual/precision ``labels``.

    ``labels`` is a propagate output folder (``frame_labels.parquet`` preferred, else
    ``segments.parquet``) or one segments/frame_labels file. The episodes compiled are those with
    labels (all of ``--episodes`` when given, each labelled on every frame); labelled-but-left-out and
    unlabelled episodes are named in one warning (an error with ``compile.require_all``).
    """
    cp = params.compile
    dataset, labels = inputs["dataset"], inputs["labels"]
    reader = DatasetReader(dataset)
    info = reader.info
    if float(info.fps) != int(info.fps):
        raise DatasetError(f"{dataset}/meta/info.json: fps {info.fps} is not an integer; LeRobot needs one")
    fps = int(info.fps)
    lengths = {i: m.length for i, m in reader.episodes.items()}
    codes, labels_path, labels_schema = load_frame_codes(labels, lengths)
    episodes = select_episodes(dataset, labels_path, sorted(codes), sorted(lengths), inputs.episodes, cp)
    cameras, episodes, skipped_cameras = select_cameras(reader, cp, episodes)
    reference = cp.video == "reference" and bool(cameras)
    if reference and cp.writer != "bulk":
        raise InputError(
            "compile.video: reference keeps each row's source timestamp, which only the bulk writer can write; "
            "set compile.writer: bulk (or compile.video: reencode)"
        )
    factor_of = {LABELS.index(k): int(v) for k, v in cp.factors.items()}
    tools: dict[int, np.ndarray] = {}
    if cp.contact_factor is not None:
        factor_of[CONTACT] = int(cp.contact_factor)
        tools = oracle_tool_points(dataset, {e: lengths[e] for e in episodes})
    grippers = gripper_dims(info) if (cp.action_target != "command" or cp.contact_factor is not None) else ()
    features = compiled_features(info, cameras, reencode=cp.video == "reencode")
    repo_id = cp.repo_id or default_repo_id(dataset, inputs.origins.get("dataset", {}))
    tally = _Tally(cp.chunk_size)
    seconds = dict.fromkeys(("read", "plan", "decode", "write", "finalize", "videos"), 0.0)
    tmp = out_dir
    writer = None
    sources: list[int] = []
    replica_lengths: list[int] = []
    if cp.write_dataset:
        tmp.rmdir()  # LeRobotDataset.create makes its root itself
        writer = EpisodeWriter(
            tmp,
            repo_id,
            fps,
            features,
            robot_type=info.robot_type,
            mode=cp.writer,
            vcodec=cp.vcodec,
            max_episode_frames=max(lengths[e] for e in episodes),
            direct=True,  # no camera to encode: the direct writer (lerobot's files, without its cost)
        )
    reencoded = cameras if cp.video == "reencode" else ()
    with (
        writer or nullcontext(),
        TableWriter(tmp / REPLICAS_FILE, "replicas") as rows,
        progress_bar("compile", len(episodes)) as bar,
    ):
        stream = _timed(reader.iter_episodes(episodes), seconds, "read")
        for ep in _advancing(stream, bar):
            t0 = time.perf_counter()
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
            if compiled:  # one row group per source episode
                rows.write(
                    pa.concat_tables([replica_rows(first + i, ep.index, cr) for i, cr in enumerate(compiled)])
                )
            seconds["plan"] += time.perf_counter() - t0
            if writer is None or not compiled:
                continue

            t0 = time.perf_counter()
            needed = np.unique(np.concatenate([cr.replica.frames for cr in compiled]))
            images = {
                cam: decode_episode_frames(
                    reader.video(ep.index, cam), info.fps, len(ep), needed, info.features[cam].shape
                )
                for cam in reencoded
            }
            seconds["decode"] += time.perf_counter() - t0

            t0 = time.perf_counter()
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
                writer.write_episode(
                    task,
                    columns,
                    {cam: images[cam][kept] for cam in reencoded},
                    timestamps=ep.timestamp[kept] if reference else None,
                )
                sources.append(ep.index)
                replica_lengths.append(n)
            del images
            seconds["write"] += time.perf_counter() - t0
        plan: ReferencePlan | None = None
        if writer is not None and reference and sources:
            t0 = time.perf_counter()
            plan = plan_reference_videos(reader, cameras, sources, replica_lengths, writer.chunks_size)
            if writer.direct:  # its meta/episodes rows carry the video columns: no rewrite afterwards
                writer.add_episode_columns(plan.episode_columns())
            seconds["videos"] += time.perf_counter() - t0
        t0 = time.perf_counter()
    seconds["finalize"] = time.perf_counter() - t0
    if tally.counts["replicas"] == 0:
        raise LabelsError(
            f"{dataset}: no replica keeps at least compile.min_replica_frames={cp.min_replica_frames} "
            "frames; nothing to compile"
        )
    videos: dict[str, Any] = {}
    if writer is not None and reference:
        t0 = time.perf_counter()
        videos = attach_reference_videos(
            tmp, reader, cameras, sources, replica_lengths, plan=plan, columns_written=writer.direct
        )
        seconds["videos"] += time.perf_counter() - t0
    split = write_splits(tmp, sources, cp.val_fraction) if writer is not None else None
    summary = _summary(
        labels_path.name, labels_schema, repo_id, cp, fps, tally, cameras, skipped_cameras, episodes, split
    )
    (tmp / COMPILE_JSON).write_text(json.dumps(summary, indent=2) + "\n")
    outputs = [REPLICAS_FILE, COMPILE_JSON]
    if cp.write_dataset:
        outputs += [p for p in ("meta", "data", "videos") if (tmp / p).exists()]
    import lerobot

    return StageResult(
        outputs=outputs,
        backend={
            "lerobot": lerobot.__version__,
            "writer": cp.writer if cp.write_dataset else None,
            "video": cp.video if cameras else None,
            "vcodec": cp.vcodec if reencoded else None,
        },
        metrics={
            key: summary[key]
            for key in ("source_episodes", "frames_in", "frames_out", "replicas", "mean_speedup")
        }
        | {"chunk_horizon": summary["chunk_horizon"]["recommended"]},
        timings={
            "seconds": {key: round(v, 3) for key, v in seconds.items()},
            "videos": videos,
            "dataset_writer": None if writer is None else ("direct" if writer.direct else "lerobot"),
        },
    )


def write_splits(root: Path, sources: list[int], val_fraction: float) -> dict[str, Any]:
    """``meta/info.json`` ``splits`` with every replica of a source episode on the same side: the last
    ``ceil(val_fraction * sources)`` source episodes' replicas (contiguous, at the end) are ``val``."""
    import math

    order = list(dict.fromkeys(sources))
    n_val = math.ceil(val_fraction * len(order)) if val_fraction > 0 else 0
    if val_fraction > 0 and n_val >= len(order):
        raise InputError(
            f"compile.val_fraction {val_fraction} leaves no source episode for training ({len(order)} in all)"
        )
    val_sources = set(order[len(order) - n_val :])
    first_val = next((i for i, s in enumerate(sources) if s in val_sources), len(sources))
    if any(s not in val_sources for s in sources[first_val:]):
        raise RuntimeError("replicas of one source episode are not contiguous; cannot split without leaking")
    splits = {"train": f"0:{first_val}"}
    if n_val:
        splits["val"] = f"{first_val}:{len(sources)}"
    info_path = root / "meta" / "info.json"
    doc = json.loads(info_path.read_text())
    doc["splits"] = splits
    info_path.write_text(json.dumps(doc, indent=4) + "\n")
    return {
        "splits": splits,
        "train_episodes": list(range(first_val)),
        "val_source_episodes": sorted(val_sources),
    }


def select_episodes(
    dataset: Path,
    labels: Path,
    labelled: list[int],
    available: list[int],
    subset: tuple[int, ...] | None,
    params: CompileParams,
) -> list[int]:
    """The episodes to compile: ``subset`` (each must be labelled) or every labelled one; the dataset's
    other episodes are named in one warning, or refused with ``compile.require_all``."""
    if subset is not None:
        missing = sorted(set(subset) - set(labelled))
        if missing:
            raise LabelsError(
                f"{labels}: --episodes {missing} have no labels (labelled episodes: {_ranges(labelled)})"
            )
        chosen = list(subset)
    else:
        chosen = labelled
    left_out = sorted(set(available) - set(chosen))
    if left_out:
        what = f"{len(left_out)} of {len(available)} episodes of {dataset} are not compiled ({_ranges(left_out)})"
        if params.require_all:
            raise LabelsError(f"{what}: compile.require_all is true; label them or pass --episodes")
        warnings.warn(
            f"{what}: {'not in --episodes' if subset else 'no labels'}", LeftOutWarning, stacklevel=2
        )
    return chosen


class LeftOutWarning(UserWarning):
    """Episodes of the source dataset are not in the compiled one (no labels, or not in --episodes)."""


def _ranges(eps: list[int]) -> str:
    from tasks.dataset.reader import _ranges as ranges

    return ranges(eps)


def _advancing(items: Iterator[Any], bar: Bar) -> Iterator[Any]:
    """``items``, advancing ``bar`` once the loop body is done with each (``continue`` included)."""
    for item in items:
        yield item
        bar.advance()


def _timed(it: Iterator[Any], seconds: dict[str, float], key: str) -> Iterator[Any]:
    """Yield from ``it``, adding the time spent producing each item to ``seconds[key]``."""
    while True:
        t0 = time.perf_counter()
        try:
            item = next(it)
        except StopIteration:
            return
        finally:
            seconds[key] += time.perf_counter() - t0
        yield item


def _summary(
    labels_file: str,
    labels_schema: str,
    repo_id: str,
    params: CompileParams,
    fps: int,
    tally: _Tally,
    cameras: tuple[str, ...],
    skipped_cameras: dict[str, str],
    episodes: list[int],
    split: dict[str, Any] | None = None,
) -> dict[str, Any]:
    body = tally.summary()
    recommended = body["chunk_horizon"]["recommended"]
    k = recommended if recommended is not None else params.chunk_size
    # Flag names checked against lerobot 0.4.4: DatasetConfig.repo_id / root, ACTConfig.chunk_size /
    # n_action_steps (n_action_steps <= chunk_size is enforced by ACTConfig). The dataset root is added
    # where the command is printed (an absolute path is machine-specific: not in this file).
    flags = [
        f"--dataset.repo_id={repo_id}",
        "--policy.type=act",
        f"--policy.chunk_size={k}",
        f"--policy.n_action_steps={k}",
    ]
    if split is not None and "val" in split["splits"]:
        # lerobot-train has no split option: train on the train side's replica episodes only.
        flags.append(f"--dataset.episodes=[{','.join(str(e) for e in split['train_episodes'])}]")
    return {
        "labels": labels_file,
        "labels_schema": labels_schema,
        "fps": fps,
        "factors": dict(params.factors),
        "action_target": {
            "mode": params.action_target,
            "reached_lag": params.reached_lag if params.action_target != "command" else None,
        },
        "contact": None
        if params.contact_factor is None
        else {
            "factor": params.contact_factor,
            "distance_m": params.contact_distance,
            "window_frames": params.contact_window,
            "frames_in": tally.contact_in,
            "frames_out": tally.contact_out,
        },
        "chunk_size": params.chunk_size,
        "episodes": episodes,
        **body,
        "geometry": f"{GEOMETRY} (joint space; no end-effector positions in the dataset)",
        "dataset_written": params.write_dataset,
        "repo_id": repo_id if params.write_dataset else None,
        "cameras": list(cameras),
        "video": params.video if cameras else None,
        "cameras_skipped": skipped_cameras,
        "splits": split["splits"] if split else None,
        "val_source_episodes": split["val_source_episodes"] if split else [],
        "lerobot_train": {"flags": flags},
    }
