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
from collections.abc import Iterator, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from tasks.compile.cameras import MissingCameraWarning, _ranges, select_cameras, unreadable_videos
from tasks.compile.contact import CONTACT, ToolPoints, contact_codes, describe, load_tool_points
from tasks.compile.labels import LabelsError, load_frame_codes
from tasks.compile.plan import CompiledReplica, _Tally, person_codes, plan_episode, replica_rows
from tasks.compile.reference import (
    ReferencePlan,
    ReferencePlanner,
    attach_reference_videos,
    plan_reference_videos,
)
from tasks.compile.summary import GEOMETRY, _summary, stage_metrics, write_splits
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
from tasks.video import decode_episode_frames

log = logging.getLogger(__name__)

__all__ = [  # what this module held before its parts moved out (tasks.compile.cameras, .plan, .summary)
    "COMPILE_JSON",
    "GEOMETRY",
    "PROVENANCE",
    "REPLICAS_FILE",
    "STAGE",
    "CompiledReplica",
    "LeftOutWarning",
    "MissingCameraWarning",
    "compile_dataset",
    "compiled_features",
    "default_repo_id",
    "person_codes",
    "plan_episode",
    "replica_rows",
    "select_cameras",
    "select_episodes",
    "unreadable_videos",
    "write_splits",
]

STAGE = "compile"
COMPILE_JSON = "compile.json"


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


def default_repo_id(dataset: Path, origin: Mapping[str, str]) -> str:
    """``NAMESPACE/NAME_espada`` for a hub source (its namespace kept), else ``FOLDER_espada``."""
    source = origin.get("repo_id")
    if source and "/" in source:
        namespace, name = source.split("/", 1)
        return f"{namespace}/{name}_espada"
    return f"{Path(dataset).name}_espada"


@dataclass(frozen=True)
class _Setup:
    """What compile decides before reading any episode (:func:`_set_up`)."""

    dataset: Path
    reader: DatasetReader
    fps: int
    lengths: dict[int, int]
    codes: dict[int, np.ndarray]
    labels_path: Path
    labels_schema: str
    episodes: list[int]
    cameras: tuple[str, ...]
    skipped_cameras: dict[str, str]
    reference: bool
    """``compile.video: reference`` with a camera kept: the source videos are referenced, not re-encoded."""
    reencoded: tuple[str, ...]
    factor_of: dict[int, int]
    tools: dict[int, np.ndarray]
    grippers: tuple[int, ...]
    features: dict[str, dict[str, Any]]
    repo_id: str
    contact: dict[str, Any]
    """Where the contact refinement's tool points came from (:func:`~tasks.compile.contact.describe`)."""


def compile_dataset(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Compile an accelerated LeRobot dataset from the ``dataset`` input and its casual/precision ``labels``.

    ``labels`` is a propagate output folder (``frame_labels.parquet`` preferred, else
    ``segments.parquet``) or one segments/frame_labels file. The episodes compiled are those with
    labels (all of ``--episodes`` when given, each labelled on every frame); labelled-but-left-out and
    unlabelled episodes are named in one warning (an error with ``compile.require_all``).

    Steps: :func:`_set_up` (episodes, cameras, factors), :func:`_open_writer`, then per source episode
    :func:`_episode_codes`, :func:`~tasks.compile.plan.plan_episode` and :func:`_write_replicas`, and
    :func:`_finish` (reference videos, splits, ``compile.json``).
    """
    cp = params.compile
    setup = _set_up(inputs, cp)
    tally = _Tally(cp.chunk_size)
    seconds = dict.fromkeys(("read", "plan", "decode", "write", "finalize", "videos"), 0.0)
    writer = _open_writer(out_dir, setup, cp)
    sources: list[int] = []
    replica_lengths: list[int] = []
    # the direct writer puts each episode's video columns in its meta/episodes row as it writes it
    planner = None
    if writer is not None and setup.reference and writer.direct:
        planner = ReferencePlanner(setup.reader, setup.cameras, writer.chunks_size, candidates=setup.episodes)
    with (
        writer or nullcontext(),
        TableWriter(out_dir / REPLICAS_FILE, "replicas") as rows,
        progress_bar("compile", len(setup.episodes)) as bar,
    ):
        stream = _timed(setup.reader.iter_episodes(setup.episodes), seconds, "read")
        for ep in _advancing(stream, bar):
            t0 = time.perf_counter()
            c = _episode_codes(setup, ep, cp)
            compiled, skipped, short = plan_episode(c, ep.state, setup.factor_of, cp)
            first = tally.counts["replicas"]
            tally.add_episode(c, compiled, skipped, short)
            if compiled:  # one row group per source episode
                rows.write(
                    pa.concat_tables([replica_rows(first + i, ep.index, cr) for i, cr in enumerate(compiled)])
                )
            seconds["plan"] += time.perf_counter() - t0
            if writer is None or not compiled:
                continue
            written = _write_replicas(writer, setup, ep, compiled, cp, seconds, planner)
            sources += [ep.index] * len(written)
            replica_lengths += written
        plan: ReferencePlan | None = None
        if writer is not None and setup.reference and sources:
            t0 = time.perf_counter()
            plan = (
                planner.plan(columns=False)  # the rows carry the video columns: no rewrite afterwards
                if planner is not None
                else plan_reference_videos(
                    setup.reader, setup.cameras, sources, replica_lengths, writer.chunks_size
                )
            )
            seconds["videos"] += time.perf_counter() - t0
        t0 = time.perf_counter()
    seconds["finalize"] = time.perf_counter() - t0
    return _finish(out_dir, setup, cp, tally, writer, sources, replica_lengths, plan, seconds)


def replica_factors(
    dataset: Path,
    relations: Path | None,
    cp: CompileParams,
    info: Any,
    lengths: Mapping[int, int],
    episodes: Sequence[int],
) -> tuple[dict[int, int], ToolPoints | None, tuple[int, ...]]:
    """The factor of each label code (``compile.factors``, and the contact code's with
    ``compile.contact_factor``), the tool points the contact refinement reads for ``episodes`` (``None``
    without it) and the gripper dimensions the action targets and the refinement read; the same for an
    unsharded compile and each shard."""
    factor_of = {LABELS.index(k): int(v) for k, v in cp.factors.items()}
    points = None
    if cp.contact_factor is not None:
        factor_of[CONTACT] = int(cp.contact_factor)
        points = load_tool_points(
            dataset, relations, cp.contact_source, {e: lengths[e] for e in episodes}, cp.contact_max_gap
        )
    needs_grippers = cp.action_target != "command" or cp.contact_factor is not None
    return factor_of, points, tuple(gripper_dims(info)) if needs_grippers else ()


def _set_up(inputs: StageInputs, cp: CompileParams) -> _Setup:
    """Read the dataset's metadata and the labels; choose the episodes, cameras and factors."""
    dataset, labels = inputs["dataset"], inputs["labels"]
    reader = DatasetReader(dataset)
    info = reader.info
    if float(info.fps) != int(info.fps):
        raise DatasetError(f"{dataset}/meta/info.json: fps {info.fps} is not an integer; LeRobot needs one")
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
    factor_of, points, grippers = replica_factors(
        dataset, inputs.get("relations"), cp, info, lengths, episodes
    )
    tools = points.tools if points is not None else {}
    contact = describe([points]) if points is not None else {}
    return _Setup(
        dataset=dataset,
        reader=reader,
        fps=int(info.fps),
        lengths=lengths,
        codes=codes,
        labels_path=labels_path,
        labels_schema=labels_schema,
        episodes=episodes,
        cameras=cameras,
        skipped_cameras=skipped_cameras,
        reference=reference,
        reencoded=cameras if cp.video == "reencode" else (),
        factor_of=factor_of,
        tools=tools,
        grippers=grippers,
        features=compiled_features(info, cameras, reencode=cp.video == "reencode"),
        repo_id=cp.repo_id or default_repo_id(dataset, inputs.origins.get("dataset", {})),
        contact=contact,
    )


def _open_writer(out_dir: Path, setup: _Setup, cp: CompileParams) -> EpisodeWriter | None:
    """The dataset writer into ``out_dir`` (``None`` with ``compile.write_dataset: false``)."""
    if not cp.write_dataset:
        return None
    out_dir.rmdir()  # LeRobotDataset.create makes its root itself
    return EpisodeWriter(
        out_dir,
        setup.repo_id,
        setup.fps,
        setup.features,
        robot_type=setup.reader.info.robot_type,
        mode=cp.writer,
        vcodec=cp.vcodec,
        max_episode_frames=max(setup.lengths[e] for e in setup.episodes),
        direct=True,  # no camera to encode: the direct writer (lerobot's files, without its cost)
    )


def _episode_codes(setup: _Setup, ep: Any, cp: CompileParams) -> np.ndarray:
    """One source episode's label codes, checked against its length; contact frames refined."""
    c = setup.codes[ep.index]
    if c.size != len(ep):
        raise LabelsError(
            f"{setup.dataset}: episode {ep.index} has {len(ep)} rows but its labels cover {c.size} frames"
        )
    if cp.contact_factor is not None:
        c = contact_codes(
            c,
            setup.tools[ep.index],
            ep.action[:, list(setup.grippers)],
            cp.contact_distance,
            cp.contact_window,
        )
    return c


def _write_replicas(
    writer: EpisodeWriter,
    setup: _Setup,
    ep: Any,
    compiled: list[CompiledReplica],
    cp: CompileParams,
    seconds: dict[str, float],
    planner: ReferencePlanner | None = None,
) -> list[int]:
    """Decode the frames the replicas of one source episode keep, and write each replica as an episode
    (with its ``meta/episodes`` video columns from ``planner``, when given); the replicas' lengths."""
    info = setup.reader.info
    t0 = time.perf_counter()
    needed = np.unique(np.concatenate([cr.replica.frames for cr in compiled]))
    images = {
        cam: decode_episode_frames(
            setup.reader.video(ep.index, cam), info.fps, len(ep), needed, info.features[cam].shape
        )
        for cam in setup.reencoded
    }
    seconds["decode"] += time.perf_counter() - t0

    t0 = time.perf_counter()
    task = _episode_task(ep.meta.tasks, ep.index)
    written = []
    for cr in compiled:
        kept = cr.replica.frames
        n = kept.size
        columns = {
            STATE: ep.state[kept],
            ACTION: compiled_actions(
                ep.action, ep.state, cr.action_frames, cp.action_target, cp.reached_lag, setup.grippers
            ),
            "source_episode_index": np.full((n, 1), ep.index, dtype=np.int64),
            "source_frame_index": kept.astype(np.int64).reshape(n, 1),
            "espada_label": person_codes(cr.codes).reshape(n, 1),
        }
        if ENV_STATE in setup.features:
            assert ep.env_state is not None
            columns[ENV_STATE] = ep.env_state[kept]
        writer.write_episode(
            task,
            columns,
            {cam: images[cam][kept] for cam in setup.reencoded},
            timestamps=ep.timestamp[kept] if setup.reference else None,
            episode_columns=None if planner is None else planner.add(ep.index, n),
        )
        written.append(n)
    del images
    seconds["write"] += time.perf_counter() - t0
    return written


def _finish(
    out_dir: Path,
    setup: _Setup,
    cp: CompileParams,
    tally: _Tally,
    writer: EpisodeWriter | None,
    sources: list[int],
    replica_lengths: list[int],
    plan: ReferencePlan | None,
    seconds: dict[str, float],
) -> StageResult:
    """Attach the reference videos, write the splits and ``compile.json``; the stage's result."""
    if tally.counts["replicas"] == 0:
        raise LabelsError(
            f"{setup.dataset}: no replica keeps at least compile.min_replica_frames={cp.min_replica_frames} "
            "frames; nothing to compile"
        )
    videos: dict[str, Any] = {}
    if writer is not None and setup.reference:
        t0 = time.perf_counter()
        videos = attach_reference_videos(
            out_dir,
            setup.reader,
            setup.cameras,
            sources,
            replica_lengths,
            plan=plan,
            columns_written=writer.direct,
        )
        seconds["videos"] += time.perf_counter() - t0
    split = write_splits(out_dir, sources, cp.val_fraction) if writer is not None else None
    summary = _summary(
        setup.labels_path.name,
        setup.labels_schema,
        setup.repo_id,
        cp,
        setup.fps,
        tally,
        setup.cameras,
        setup.skipped_cameras,
        setup.episodes,
        split,
        tool_points=setup.contact,
    )
    (out_dir / COMPILE_JSON).write_text(json.dumps(summary, indent=2) + "\n")
    outputs = [REPLICAS_FILE, COMPILE_JSON]
    if cp.write_dataset:
        outputs += [p for p in ("meta", "data", "videos") if (out_dir / p).exists()]
    import lerobot

    return StageResult(
        outputs=outputs,
        backend={
            "lerobot": lerobot.__version__,
            "writer": cp.writer if cp.write_dataset else None,
            "video": cp.video if setup.cameras else None,
            "vcodec": cp.vcodec if setup.reencoded else None,
        },
        metrics=stage_metrics(summary),
        timings={
            "seconds": {key: round(v, 3) for key, v in seconds.items()},
            "videos": videos,
            "dataset_writer": None if writer is None else ("direct" if writer.direct else "lerobot"),
            "dataset_writer_cpu_s": None
            if writer is None or writer.direct_cpu_seconds is None
            else {k: round(v, 3) for k, v in writer.direct_cpu_seconds.items()},
        },
    )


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
            f"{what}: {'not in --episodes' if subset else 'no labels'}", LeftOutWarning, stacklevel=3
        )
    return chosen


class LeftOutWarning(UserWarning):
    """Episodes of the source dataset are not in the compiled one (no labels, or not in --episodes)."""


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
