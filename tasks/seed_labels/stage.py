"""seed_labels stage: casual/precision segments of the seed episode (paper §A, "Reproducible seed segmentation").

    espada stage seed_labels --dataset DIR [--relations DIR] --out DIR [--episodes 0-19]
    segment_seed(inputs, params, out_dir) -> StageResult   (tasks.contract; reads seed_labels + gripper)
    # writes OUT/segments.parquet (schema segments) for seed_labels.seed_episode (default: the first)

``relations`` is the relations stage's folder (``centers.parquet`` + ``relations.parquet``); with
``None`` the segmenter falls back to proprioception only (gripper events and the joint-speed profile),
which the segments' ``note`` and the manifest's ``backend.input`` record. Backends:

* ``rules`` (:mod:`tasks.seed_labels.rules`): the deterministic segmenter.
* ``llm`` (:mod:`tasks.seed_labels.llm`): a VLM summary of the episode (:mod:`tasks.seed_labels.vlm`,
  ``OUT/vlm_summary.json``) and the frame-wise 3D relations go to an OpenAI-compatible chat model; its
  ranges are validated and gap-filled like ``rules``. Every exchange is in ``OUT/llm_exchanges.jsonl``
  (:mod:`tasks.seed_labels.chat`), and the manifest's backend records the model and the prompt hash.
  Configuration (endpoint, model names, weight folders) is checked before any work and is an error when
  missing. When an episode gets no valid answer (endpoint down, timeouts, invalid answers after the
  retries, no relations), ``llm_fallback: rules`` segments it with ``rules`` and records which episodes
  fell back and why; ``fail`` raises (the exchanges are still written, for the audit).

:func:`load_evidence` + :func:`tasks.seed_labels.rules.segment_episode` segment any single episode;
``--episodes`` labels several episodes, each on its own.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc

from tasks.contract import StageInputs, StageResult, failure_dir
from tasks.dataset.reader import DatasetError, DatasetReader, gripper_dims
from tasks.errors import InputError
from tasks.gripper import (
    force_precision,
    gripper_forcing_windows,
    gripper_groups,
    gripper_range,
    hand_signal,
    normalise_gripper,
)
from tasks.params import GripperParams, Params, SeedLabelsParams
from tasks.propagate.seeds import read_seed_labels
from tasks.schemas import CENTERS_FILE, RELATIONS_FILE, SEGMENTS_FILE, TableWriter, read_frame
from tasks.seed_labels.chat import (
    EXCHANGES_FILE,
    ChatClient,
    ExchangeLog,
    LlmError,
    resolve_endpoint,
    sha256_json,
)
from tasks.seed_labels.rules import EpisodeEvidence, Segmentation, segment_episode
from tasks.segments import (
    check_cover,
    codes_to_segments,
    read_segments,
    segments_path,
    segments_table,
    segments_to_codes,
)

log = logging.getLogger(__name__)

STAGE = "seed_labels"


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

    def selected_cameras(self, episode: int) -> list[str]:
        """Cameras selected at the frames of ``episode``, most often selected first."""
        sel = self.relations.filter((pl.col("episode_index") == episode) & pl.col("selected"))
        counts = (
            sel.unique(subset=["frame_index"])
            .group_by("camera")
            .len()
            .sort(["len", "camera"], descending=[True, False])
        )
        return [str(c) for c in counts["camera"].to_list()]

    def episode(self, episode: int, length: int, fps: float) -> EpisodeEvidence:
        """Distances and gripper positions of ``episode`` on the selected camera of each frame."""
        rel = self.relations.filter(pl.col("episode_index") == episode)
        if rel.height == 0:
            raise InputError(f"{self.relations_path}: no rows for episode {episode}")
        bad = rel.filter((pl.col("frame_index") < 0) | (pl.col("frame_index") >= length))
        if bad.height:
            raise InputError(
                f"{self.relations_path}: episode {episode} has frame_index {bad['frame_index'][0]} outside "
                f"[0, {length}) (the dataset's episode length)"
            )
        sel = rel.filter(pl.col("selected"))
        dup = sel.group_by(["frame_index", "gripper", "object"]).len().filter(pl.col("len") > 1)
        if dup.height:
            raise InputError(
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
            raise InputError(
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


class LlmBackend:
    """The ``llm`` backend's clients and logs for one stage run; built (and checked) before any work."""

    def __init__(self, params: SeedLabelsParams) -> None:
        self.params = params
        self.log = ExchangeLog.open(params.llm.replay, params.llm.offline)
        endpoint = resolve_endpoint(params.llm)
        options = {
            "temperature": params.llm.temperature,
            "max_tokens": params.llm.max_tokens,
            "response_format": {"type": "json_object"} if params.llm.json_mode else None,
        }
        self.client = ChatClient(endpoint, self.log, options)
        vlm = params.vlm
        if vlm.backend == "internvl":
            from tasks.tracks.weights import resolve_weights

            resolve_weights("vlm", vlm.model)
        elif vlm.backend == "openai":
            resolve_endpoint(params.llm, vlm.base_url, vlm.model, "ESPADA_VLM_MODEL", "seed_labels.vlm")
        self.summaries: list[dict[str, Any]] = []
        self.episodes: dict[str, dict[str, Any]] = {}

    def segment(
        self, reader: DatasetReader, tables: RelationsTables | None, ev: EpisodeEvidence, episode: int
    ) -> tuple[Segmentation, dict[str, Any]]:
        """Summary + LLM segmentation of one episode; :class:`LlmError` when it cannot give one."""
        from tasks.seed_labels.llm import llm_segment
        from tasks.seed_labels.vlm import summarise_episode, summary_camera

        if tables is None:
            raise LlmError(
                f"episode {episode}: the llm backend needs relations (--relations), none were given"
            )
        meta = reader.episode(episode)
        task = meta.tasks[0] if meta.tasks else None
        summary = None
        info: dict[str, Any] = {}
        if self.params.vlm.backend != "none":
            camera = summary_camera(reader, tables.selected_cameras(episode), self.params.vlm)
            try:
                s, vinfo = summarise_episode(reader, episode, ev, camera, task, self.params, self.log)
            except DatasetError as exc:
                raise LlmError(f"episode {episode}: VLM summary: {exc}") from None
            summary = s.model_dump(mode="json")
            self.summaries.append({"episode": episode, **vinfo, "summary": summary})
            info["vlm"] = {k: v for k, v in vinfo.items() if k != "errors"} | {
                "errors": vinfo.get("errors", [])
            }
        seg, linfo = llm_segment(ev, episode, task, summary, self.params, self.client)
        info.update(linfo)
        return seg, info

    def write(self, out_dir: Path) -> list[Path]:
        """``llm_exchanges.jsonl`` and (when a VLM ran) ``vlm_summary.json`` in ``out_dir``."""
        from tasks.atomic import atomic_path
        from tasks.seed_labels.vlm import SUMMARY_FILE

        out = [self.log.write(Path(out_dir) / EXCHANGES_FILE)]
        if self.summaries:
            with atomic_path(Path(out_dir) / SUMMARY_FILE) as tmp:
                tmp.write_text(json.dumps({"summaries": self.summaries}, indent=2, sort_keys=True))
            out.append(Path(out_dir) / SUMMARY_FILE)
        return out


def finish_episode(
    seg: Segmentation,
    ev: EpisodeEvidence,
    params: SeedLabelsParams,
    gripper: GripperParams,
    episode: int,
    source: str = "rules",
) -> pa.Table:
    """A segmentation's ``segments`` rows (gripper forcing applied when enabled), checked to cover the episode."""
    note = seg.note
    segments = seg.segments
    if params.force_gripper and ev.gripper_command is not None:
        windows = gripper_forcing_windows(ev.gripper_command, gripper, ev.fps)
        codes, _ = force_precision(segments_to_codes(segments, ev.length), windows)
        segments = codes_to_segments(codes)
        note += f"; gripper-event forcing over {len(windows)} window(s)"
    check_cover(segments, ev.length, episode, "seed_labels")
    return segments_table(episode, segments, source, seed_episode=episode, note=note)


def label_episode(
    ev: EpisodeEvidence, params: SeedLabelsParams, gripper: GripperParams, episode: int
) -> tuple[Segmentation, pa.Table]:
    """Segment one episode with ``rules`` and return it with its ``segments`` rows."""
    seg = segment_episode(ev, params.rules, gripper)
    return seg, finish_episode(seg, ev, params, gripper, episode, "rules")


def seed_episodes(
    reader: DatasetReader, params: SeedLabelsParams, episodes: tuple[int, ...] | None
) -> list[int]:
    """The episodes to segment: ``--episodes`` when given, else ``seed_episode`` (default: the first)."""
    if episodes is not None:
        todo = list(episodes)
    elif params.seed_episode is not None:
        todo = [params.seed_episode]
    else:
        todo = reader.episode_indices[:1]
    for ep in todo:
        reader.episode(ep)  # a clear DatasetError naming the episode and the ones that exist
    return todo


def person_seed(inputs: StageInputs, out_dir: Path) -> StageResult:
    """A person's seed labels (the ``manual`` input), validated like ``--seed-labels`` and published as
    they are: the labels a person gave are the truth. ``--episodes`` keeps only those episodes."""
    manual = inputs["manual"]
    reader = DatasetReader(inputs["dataset"])
    lengths = {i: m.length for i, m in reader.episodes.items()}
    by_ep = read_seed_labels(manual, lengths)
    table = read_segments(manual)
    if inputs.episodes is not None:
        absent = sorted(set(inputs.episodes) - set(by_ep))
        if absent:
            raise InputError(
                f"{segments_path(manual)}: --episodes {absent} have no labels (labelled: {sorted(by_ep)})"
            )
        table = table.filter(
            pc.is_in(table.column("episode_index"), pa.array(list(inputs.episodes), pa.int64()))
        )
    order = pc.sort_indices(table, sort_keys=[("episode_index", "ascending"), ("start", "ascending")])
    with TableWriter(out_dir / SEGMENTS_FILE, "segments") as w:
        w.write(table.take(order))
    episodes = sorted(set(table.column("episode_index").to_pylist()))
    return StageResult(
        outputs=[SEGMENTS_FILE],
        backend={"name": "manual", "input": "a person's labels", "episodes": episodes},
        metrics={"episodes": {str(e): {"segments": len(by_ep[e]), "input": "manual"} for e in episodes}},
    )


def segment_seed(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """The seed_labels stage: segment ``seed_labels.seed_episode`` (or each of ``--episodes``, independently),
    or publish a person's seed labels (the ``manual`` input) as they are."""
    if inputs.get("manual") is not None:
        return person_seed(inputs, out_dir)
    sp, gripper = params.seed_labels, params.gripper
    dataset, relations = inputs["dataset"], inputs.get("relations")
    llm = LlmBackend(sp) if sp.backend == "llm" else None  # configuration errors: before any work
    reader = DatasetReader(dataset)
    todo = seed_episodes(reader, sp, inputs.episodes)
    try:
        dims = gripper_dims(reader.info, gripper.dims)
    except DatasetError as exc:
        raise DatasetError(f"{exc} (gripper dims for seed_labels; params.yaml gripper.dims)") from None
    value_range = gripper_range(reader, dims)
    tables = RelationsTables(relations) if relations is not None else None
    per_episode: dict[str, Any] = {}
    fallbacks: dict[str, str] = {}
    extra: list[str] = []
    timings: dict[str, Any] = {}
    failed = failure_dir(out_dir) / f"{time.strftime('%Y%m%d-%H%M%S')}-{EXCHANGES_FILE}"
    try:
        with TableWriter(out_dir / SEGMENTS_FILE, "segments") as w:
            for ep in todo:
                ev = load_evidence(dataset, tables, ep, gripper, reader, value_range)
                info: dict[str, Any] = {}
                if llm is None:
                    seg, rows = label_episode(ev, sp, gripper, ep)
                else:
                    try:
                        seg, info = llm.segment(reader, tables, ev, ep)
                        rows = finish_episode(seg, ev, sp, gripper, ep, "llm")
                    except LlmError as exc:
                        if sp.llm_fallback == "fail":
                            failed.parent.mkdir(parents=True, exist_ok=True)
                            llm.log.write(failed)
                            raise LlmError(
                                f"seed_labels llm: {exc} (seed_labels.llm_fallback: fail; nothing was published; "
                                f"the exchanges are in {failed})"
                            ) from None
                        log.warning("seed_labels llm: %s; segmenting episode %d with 'rules'", exc, ep)
                        fallbacks[str(ep)] = str(exc)
                        seg, rows = label_episode(ev, sp, gripper, ep)
                        info = {"fallback": "rules", "reason": str(exc)}
                w.write(rows)
                per_episode[str(ep)] = {
                    "segments": rows.num_rows,
                    "input": seg.source,
                    "steps": seg.steps,
                    **info,
                }
    finally:
        if llm is not None and out_dir.is_dir():
            extra = [p.name for p in llm.write(out_dir)]
            timings = llm.log.timings()
    backend = _backend_record(sp, llm, per_episode, fallbacks)
    sources = sorted({v["input"] for v in per_episode.values()})
    backend.update(
        {
            "input": sources[0] if len(sources) == 1 else sources,
            "proprioception_only": tables is None,
            "gripper_dims": list(dims),
            "force_gripper": sp.force_gripper,
            "episodes": todo,
        }
    )
    return StageResult(
        outputs=[SEGMENTS_FILE, *extra],
        backend=backend,
        metrics={"episodes": per_episode},
        timings=timings,
    )


def _backend_record(
    params: SeedLabelsParams, llm: LlmBackend | None, per_episode: dict[str, Any], fallbacks: dict[str, str]
) -> dict[str, Any]:
    """The manifest's ``backend``: which segmenter ran, and for ``llm`` the model and the prompt hash(es)."""
    if llm is None:
        return {"name": "rules"}
    hashes = {ep: v["prompt_sha256"] for ep, v in per_episode.items() if "prompt_sha256" in v}
    record: dict[str, Any] = {
        "name": "llm" if hashes else "rules",
        "requested": "llm",
        "model": llm.client.endpoint.model,
        "base_url": llm.client.endpoint.base_url,
        "prompt_sha256": next(iter(hashes.values()))
        if len(hashes) == 1
        else (sha256_json(hashes) if hashes else None),
        "exchanges": EXCHANGES_FILE,
        "replay": llm.log.source,
        "vlm": {"backend": params.vlm.backend, "model": params.vlm.model or None},
        "fallback": "rules" if fallbacks else None,
        "fallback_episodes": fallbacks,
    }
    if fallbacks and not hashes:
        record["reason"] = "; ".join(fallbacks.values())
    vlm_models = [v["vlm"].get("model") for v in per_episode.values() if "vlm" in v]
    if vlm_models:
        record["vlm"]["model"] = vlm_models[0]
    return record


def preview_llm_prompt(
    dataset: Path,
    relations: Path,
    params: SeedLabelsParams,
    gripper: GripperParams,
    episode: int | None = None,
    summary: Path | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The ``llm`` backend's prompt for one episode, built offline (no endpoint, no VLM) with its size
    statistics: what ``espada llm-prompt`` prints. ``summary`` is an earlier ``vlm_summary.json``."""
    from tasks.seed_labels.llm import build_messages

    reader = DatasetReader(Path(dataset))
    ep = episode if episode is not None else seed_episodes(reader, params, None)[0]
    meta = reader.episode(ep)
    tables = RelationsTables(Path(relations))
    ev = load_evidence(Path(dataset), tables, ep, gripper, reader)
    attached = None
    if summary is not None:
        data = json.loads(Path(summary).read_text())
        found = [s["summary"] for s in data.get("summaries", []) if s.get("episode") == ep]
        if not found:
            raise InputError(f"{summary}: no summary for episode {ep}")
        attached = found[0]
    messages, stats = build_messages(ev, ep, meta.tasks[0] if meta.tasks else None, attached, params)
    return messages, {"episode": ep, **stats}
