"""seed_labels stage: casual/precision segments of the seed episode (paper §A, "Reproducible seed segmentation").

    segment_seed(dataset, relations, out_dir, SeedLabelsParams(...), GripperParams(...)) -> StageManifest
    # writes OUT/segments.parquet (schema segments) for params.seed_episode

``relations`` is the relations stage's folder (``centers.parquet`` + ``relations.parquet``); with
``None`` the segmenter falls back to proprioception only (gripper events and the joint-speed profile),
which the segments' ``note`` and the manifest's ``backend.input`` record. Backends: ``rules``
(:mod:`tasks.seed_labels.rules`); ``llm`` is not part of this build — with ``llm_fallback: rules`` the
stage segments with ``rules`` and records that, with ``fail`` it raises.

:func:`load_evidence` + :func:`tasks.seed_labels.rules.segment_episode` segment any single episode;
``segment_seed(..., episodes=[...])`` labels several episodes, each on its own.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from tasks.dataset.reader import DatasetError, DatasetReader, gripper_dims
from tasks.manifest import StageManifest, code_sha256, input_ref, write_manifest
from tasks.params import GripperParams, SeedLabelsParams
from tasks.relations.compute import CENTERS_FILE, RELATIONS_FILE
from tasks.schemas import TableWriter, read_frame
from tasks.seed_labels.rules import EpisodeEvidence, Segmentation, segment_episode
from tasks.segments import (
    check_cover,
    codes_to_segments,
    force_precision,
    gripper_forcing_windows,
    gripper_groups,
    gripper_range,
    hand_signal,
    normalise_gripper,
    segments_table,
    segments_to_codes,
)

log = logging.getLogger(__name__)

STAGE = "seed_labels"
SEGMENTS_FILE = "segments.parquet"


class RelationsTables:
    """The relations stage's two tables, read once and split per episode on demand."""

    def __init__(self, relations: Path) -> None:
        relations = Path(relations)
        folder = relations if relations.is_dir() else relations.parent
        self.relations_path = folder / RELATIONS_FILE
        self.centers_path = folder / CENTERS_FILE
        self.relations = read_frame(self.relations_path, "relations")
        self.centers = read_frame(self.centers_path, "centers") if self.centers_path.is_file() else None
        self.folder = folder

    def episode(self, episode: int, length: int, fps: float) -> EpisodeEvidence:
        """Distances and gripper positions of ``episode`` on the selected camera of each frame."""
        rel = self.relations.filter(pl.col("episode_index") == episode)
        if rel.height == 0:
            raise ValueError(f"{self.relations_path}: no rows for episode {episode}")
        bad = rel.filter((pl.col("frame_index") < 0) | (pl.col("frame_index") >= length))
        if bad.height:
            raise ValueError(
                f"{self.relations_path}: episode {episode} has frame_index {bad['frame_index'][0]} outside "
                f"[0, {length}) (the dataset's episode length)"
            )
        sel = rel.filter(pl.col("selected"))
        dup = sel.group_by(["frame_index", "gripper", "object"]).len().filter(pl.col("len") > 1)
        if dup.height:
            raise ValueError(
                f"{self.relations_path}: episode {episode}, frame {dup['frame_index'][0]}: more than one "
                "selected camera; expected exactly one per frame (column 'selected')"
            )
        pairs = sorted(set(zip(rel["gripper"].to_list(), rel["object"].to_list(), strict=True)))
        dist = np.full((length, len(pairs)), np.nan)
        index = {p: j for j, p in enumerate(pairs)}
        f = sel["frame_index"].to_numpy()
        j = np.array(
            [index[(g, o)] for g, o in zip(sel["gripper"].to_list(), sel["object"].to_list(), strict=True)],
            dtype=np.int64,
        )
        d = sel["distance"].to_numpy().astype(float)  # nulls become NaN
        dist[f, j] = d
        if not np.isfinite(dist).any():
            raise ValueError(
                f"{self.relations_path}: episode {episode} has no valid gripper–object distance in any frame "
                "(column 'distance' is null throughout); fix the tracks/relations, or run seed_labels without "
                "--relations to segment from proprioception only"
            )
        cam_of_frame = dict(
            zip(
                *sel.select(["frame_index", "camera"])
                .unique(subset="frame_index")
                .to_dict(as_series=False)
                .values(),
                strict=True,
            )
        )
        cams = [cam_of_frame.get(t) for t in range(length)]
        switch = np.array(
            [
                t > 0 and cams[t] is not None and cams[t - 1] is not None and cams[t] != cams[t - 1]
                for t in range(length)
            ]
        )
        entities = tuple(sorted({g for g, _ in pairs})) + tuple(sorted({o for _, o in pairs}))
        pos = np.full((length, len(entities), 3), np.nan)
        if self.centers is not None:
            c = self.centers.filter(
                (pl.col("episode_index") == episode) & pl.col("entity").is_in(list(entities))
            )
            # center_3d on the camera selected at each frame, like the distances
            c = c.join(
                sel.select(["frame_index", "camera"]).unique(), on=["frame_index", "camera"], how="inner"
            )
            if c.height:
                ei = np.array([entities.index(e) for e in c["entity"].to_list()])
                fr = c["frame_index"].to_numpy()
                pos[fr, ei] = c.select(["x", "y", "z"]).to_numpy().astype(float)
        return EpisodeEvidence(
            length,
            fps,
            tuple(pairs),
            dist,
            entities,
            pos if self.centers is not None else None,
            camera_switch=switch,
        )


def proprioception(
    reader: DatasetReader,
    episode: int,
    gripper: GripperParams,
    value_range: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Joint speed of the non-gripper state dims (``(T,)``, units/s) and the normalised gripper command.

    The command is one column per hand (:func:`tasks.segments.hand_signal`): ALOHA's parallel grippers
    as they are, a dexterous hand's finger joints averaged, as the propagate stage does.
    """
    dims = gripper_dims(reader.info, gripper.dims)
    ep = reader.read_episode(episode)
    lo, hi = value_range if value_range is not None else gripper_range(reader, dims)
    command = hand_signal(
        normalise_gripper(ep.action[:, list(dims)], lo, hi), gripper_groups(reader.info, dims)
    )
    arm = [d for d in range(ep.state.shape[1]) if d not in dims]
    q = ep.state[:, arm].astype(float)
    speed = np.zeros(len(ep))
    if len(ep) > 1:
        dq = np.linalg.norm(np.diff(q, axis=0), axis=1) * ep.fps
        speed = np.concatenate([[dq[0]], dq])
    return speed, command


def load_evidence(
    dataset: Path,
    relations: Path | RelationsTables | None,
    episode: int,
    gripper: GripperParams,
    reader: DatasetReader | None = None,
    value_range: tuple[np.ndarray, np.ndarray] | None = None,
) -> EpisodeEvidence:
    """Everything :func:`segment_episode` needs for one episode (relations when given, proprioception always)."""
    reader = reader or DatasetReader(Path(dataset))
    meta = reader.episode(episode)
    speed, command = proprioception(reader, episode, gripper, value_range)
    length = speed.shape[0]
    if length != meta.length:
        log.warning("episode %d: %d rows, metadata length %d; using the rows", episode, length, meta.length)
    if relations is None:
        return EpisodeEvidence(length, reader.info.fps, joint_speed=speed, gripper_command=command)
    tables = relations if isinstance(relations, RelationsTables) else RelationsTables(Path(relations))
    ev = tables.episode(episode, length, reader.info.fps)
    return EpisodeEvidence(
        ev.length,
        ev.fps,
        ev.pairs,
        ev.distances,
        ev.entities,
        ev.positions,
        joint_speed=speed,
        gripper_command=command,
        camera_switch=ev.camera_switch,
    )


def _backend(params: SeedLabelsParams) -> dict[str, Any]:
    if params.backend == "rules":
        return {"name": "rules"}
    if params.llm_fallback == "rules":
        log.warning(
            "seed_labels backend %r is not available in this build; segmenting with 'rules'", params.backend
        )
        return {
            "name": "rules",
            "requested": params.backend,
            "reason": f"backend {params.backend!r} not available in this build (seed_labels.llm_fallback: rules)",
        }
    raise ValueError(
        f"seed_labels backend {params.backend!r} is not available in this build; set seed_labels.backend: rules "
        "or seed_labels.llm_fallback: rules in params.yaml"
    )


def label_episode(
    ev: EpisodeEvidence, params: SeedLabelsParams, gripper: GripperParams, episode: int
) -> tuple[Segmentation, pa.Table]:
    """Segment one episode and return it with its ``segments`` rows (forcing applied when enabled)."""
    seg = segment_episode(ev, params.rules, gripper)
    note = seg.note
    segments = seg.segments
    if params.force_gripper and ev.gripper_command is not None:
        windows = gripper_forcing_windows(ev.gripper_command, gripper, ev.fps)
        codes, _ = force_precision(segments_to_codes(segments, ev.length), windows)
        segments = codes_to_segments(codes)
        note += f"; gripper-event forcing over {len(windows)} window(s)"
    check_cover(segments, ev.length, episode, "seed_labels")
    return seg, segments_table(episode, segments, "rules", seed_episode=episode, note=note)


def segment_seed(
    dataset: Path,
    relations: Path | None,
    out_dir: Path,
    params: SeedLabelsParams,
    gripper: GripperParams,
    episodes: Sequence[int] | None = None,
) -> StageManifest:
    """Run the seed_labels stage on ``params.seed_episode`` (or on each of ``episodes``, independently)."""
    started = time.time()
    dataset, out_dir = Path(dataset), Path(out_dir)
    backend = _backend(params)
    reader = DatasetReader(dataset)
    todo = list(episodes) if episodes is not None else [params.seed_episode]
    for ep in todo:
        reader.episode(ep)  # a clear DatasetError naming the episode and the ones that exist
    try:
        dims = gripper_dims(reader.info, gripper.dims)
    except DatasetError as exc:
        raise DatasetError(
            f"{exc} (gripper dims for seed_labels; params.yaml propagate.gripper.dims)"
        ) from None
    value_range = gripper_range(reader, dims)
    tables = RelationsTables(Path(relations)) if relations is not None else None
    inputs = [input_ref("dataset_meta", dataset / "meta")]
    if tables is not None:
        inputs.append(input_ref("relations", tables.folder))
    per_episode: dict[str, Any] = {}
    with TableWriter(out_dir / SEGMENTS_FILE, "segments") as w:
        for ep in todo:
            ev = load_evidence(dataset, tables, ep, gripper, reader, value_range)
            seg, rows = label_episode(ev, params, gripper, ep)
            w.write(rows)
            per_episode[str(ep)] = {"segments": rows.num_rows, "input": seg.source, "steps": seg.steps}
    sources = sorted({v["input"] for v in per_episode.values()})
    backend.update(
        {
            "input": sources[0] if len(sources) == 1 else sources,
            "proprioception_only": tables is None,
            "gripper_dims": list(dims),
            "force_gripper": params.force_gripper,
        }
    )
    return write_manifest(
        out_dir,
        STAGE,
        [out_dir / SEGMENTS_FILE],
        {"seed_labels": params.model_dump(mode="json"), "gripper": gripper.model_dump(mode="json")},
        code_sha256(Path(__file__).parent, Path(__file__).parents[1] / "segments.py"),
        inputs=inputs,
        backend=backend,
        metrics={"episodes": per_episode},
        started=started,
    )
