"""What the studio's pages show and change, for one dataset and one labels folder (no HTTP here).

:class:`Studio` holds the dataset reader, the label tables (:mod:`flows.studio.sources`), the coverage
costs and the job queue (:mod:`flows.studio.jobs`); its methods are what the routes of
:mod:`flows.studio.app` call, with request bodies already checked (:mod:`flows.studio.bodies`).

    studio = Studio(StudioPaths.make("~/datasets/g1_pick_bottle"))
    studio.save_labels(1, LabelsBody(mode="seed", segments=[...]))
"""

from __future__ import annotations

import json
import logging
import threading
from dataclasses import asdict
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow.parquet as pq

from flows.studio import coverage as cov
from flows.studio import keyframes as kf
from flows.studio.bodies import KeyframeBody, KeyframeKey, LabelsBody, StudioRequestError
from flows.studio.frames import FrameCache
from flows.studio.jobs import Job, JobQueue, NoSeedError
from flows.studio.labels import SaveMode, parse_segments, sweep_leftovers, update_labels
from flows.studio.propagate import run_propagate_flow
from flows.studio.sources import LabelTables, StudioPaths, load_relations, open_reader, runs, speedup
from tasks.dataset.reader import DatasetError, gripper_dims
from tasks.execution import current
from tasks.gripper import gripper_groups, gripper_range, hand_signal, normalise_gripper
from tasks.schemas import LABELS, TRACKS_FILE
from tasks.segments import Segment

log = logging.getLogger(__name__)


def _round(values: np.ndarray, digits: int = 4) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), digits) for v in np.asarray(values, float)]


def _r3(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


def cost_percentiles(costs: dict[int, cov.Coverage], seeds: set[int]) -> dict[int, float]:
    """Each non-seed episode's alignment cost as a percentile among the non-seed episodes (0: the best
    covered, 100: the worst; ties share their mean rank). Raw costs have no unit a person can read."""
    pool = sorted((c.cost, ep) for ep, c in costs.items() if ep not in seeds)
    if not pool:
        return {}
    if len(pool) == 1:
        return {pool[0][1]: 100.0}
    values = np.array([c for c, _ in pool], dtype=float)
    lo = np.searchsorted(values, values, side="left")
    hi = np.searchsorted(values, values, side="right") - 1
    rank = (lo + hi) / 2.0
    return {ep: round(float(100.0 * r / (len(pool) - 1)), 1) for (_, ep), r in zip(pool, rank, strict=True)}


def frame_size(shape: tuple[int, ...], names: tuple[str, ...] | None) -> tuple[int, int] | None:
    """(width, height) of a camera feature (``[height, width, channel]`` by default, as lerobot writes)."""
    if names and "height" in names and "width" in names and len(names) == len(shape):
        return shape[names.index("width")], shape[names.index("height")]
    if len(shape) == 3:
        return (shape[2], shape[1]) if shape[0] in (1, 3, 4) and shape[2] > 4 else (shape[1], shape[0])
    return None


class Studio:
    """What the pages show and change, for one dataset and one labels folder."""

    def __init__(self, paths: StudioPaths, shards: int = 4, score_on_start: bool = True) -> None:
        self.paths = paths
        self.shards = shards
        self.swept = sweep_leftovers([paths.seed_dir, paths.reviewed_dir])
        for p in self.swept:
            log.info("removed %s (left by a studio stopped mid-save)", p)
        self.reader, self.params = open_reader(paths)
        self.lengths = {i: m.length for i, m in self.reader.episodes.items()}
        self.frames = FrameCache(self.reader)
        self.jobs = JobQueue()
        self._lock = threading.RLock()
        self._overview: bytes | None = None
        self.costs: dict[int, cov.Coverage] | None = None
        self.costs_key: str | None = None
        self.tables = LabelTables.load(paths, self.lengths)
        self.videos = {
            ep: any(ref.exists for ref in m.videos.values()) for ep, m in self.reader.episodes.items()
        }
        self.entities, self.entities_from = self._entities()
        self._gripper: tuple[tuple[int, ...], tuple[np.ndarray, np.ndarray], list[list[int]]] | None = None
        self._restore_costs(score_on_start)

    # -- label tables and costs --------------------------------------------------------------------
    @property
    def seeds(self) -> dict[int, list[Segment]]:
        return self.tables.seed

    def costs_path(self) -> Path:
        return self.paths.labels / ".studio" / "coverage.json"

    def current_key(self) -> str | None:
        if not self.seeds:
            return None
        return cov.coverage_key(self.paths.dataset, self.seeds, self.params.propagate)

    def _restore_costs(self, score: bool) -> None:
        """Costs cached for the current seeds, else (with ``score``) a background job computing them."""
        key = self.current_key()
        if key is None:
            return
        found = cov.load_costs(self.costs_path(), key)
        if found is not None:
            self.costs, self.costs_key = found, key
        elif score:
            self.start_coverage()

    def set_costs(self, costs: dict[int, cov.Coverage], key: str) -> None:
        with self._lock:
            self.costs, self.costs_key = costs, key
            self._overview = None

    def reload(self) -> None:
        with self._lock:
            self.tables = LabelTables.load(self.paths, self.lengths)
            self._overview = None

    def costs_current(self) -> dict[int, cov.Coverage] | None:
        key = self.current_key()
        return self.costs if key is not None and key == self.costs_key else None

    def start_coverage(self) -> Job:
        return self.jobs.start("coverage", lambda job: coverage_job(self, job))

    def start_propagate(self) -> Job:
        return self.jobs.start("propagate", lambda job: propagate_job(self, job))

    def job(self, job_id: int) -> dict[str, Any]:
        job = self.jobs.jobs.get(job_id)
        if job is None:
            raise StudioRequestError(f"no job {job_id}", 404)
        return asdict(job)

    # -- overview ----------------------------------------------------------------------------------
    def overview_json(self) -> bytes:
        with self._lock:
            if self._overview is None:
                self._overview = json.dumps(self.overview()).encode()
            return self._overview

    def overview(self) -> dict[str, Any]:
        t = self.tables
        prop = t.propagated
        costs = self.costs_current()
        pct = cost_percentiles(costs, set(t.seed)) if costs is not None else {}
        factors: dict[str, int] = {str(k): int(v) for k, v in self.params.compile.factors.items()}
        conf_means = self._confidence_means()
        rows = []
        for ep in sorted(self.lengths):
            codes = prop.codes.get(ep) if prop is not None else None
            c = costs.get(ep) if costs is not None else None
            rows.append(
                {
                    "ep": ep,
                    "length": self.lengths[ep],
                    "video": self.videos.get(ep, False),
                    **self._tables_of(ep),
                    "cost": None if c is None else round(c.cost, 6),
                    "cost_pct": pct.get(ep),
                    "best_seed": None if c is None else c.seed,
                    "precision": None if codes is None else round(float(codes.mean()), 4),
                    "confidence": _r3(conf_means.get(ep)),
                    "speedup": None if codes is None else _r3(speedup(codes, factors)),
                }
            )
        return {
            "dataset": str(self.paths.dataset),
            "name": self.paths.dataset.name,
            "fps": self.reader.info.fps,
            "labels_dir": str(self.paths.labels),
            "seed_source": str(t.seed_folder) if t.seed_folder else None,
            "seed_is_person": t.seed_folder == self.paths.seed_dir,
            "propagated_source": str(prop.folder) if prop else None,
            "seeds": sorted(t.seed),
            "factors": factors,
            "compiled_source": str(t.compiled.folder) if t.compiled else None,
            "compiled_factors": t.compiled.factors if t.compiled else None,
            "costs_ready": costs is not None,
            "episodes": rows,
            "labels": list(LABELS),
        }

    def _tables_of(self, ep: int) -> dict[str, Any]:
        t = self.tables
        prop = t.propagated
        return {
            "seed": runs(t.seed[ep]) if ep in t.seed else None,
            "reviewed": runs(t.reviewed[ep]) if ep in t.reviewed else None,
            "truth": runs(t.truth[ep]) if ep in t.truth else None,
            "prop": runs(prop.segments[ep]) if prop is not None and ep in prop.segments else None,
            "forced": prop.forced.get(ep) if prop is not None else None,
            "prop_seed": prop.seed_episode.get(ep) if prop is not None else None,
            "compiled": t.compiled.runs.get(ep) if t.compiled is not None else None,
        }

    # -- one episode -------------------------------------------------------------------------------
    def _gripper_setup(self) -> tuple[tuple[int, ...], tuple[np.ndarray, np.ndarray], list[list[int]]] | None:
        if self._gripper is None:
            try:
                dims = gripper_dims(self.reader.info, self.params.gripper.dims)
            except DatasetError:
                return None
            self._gripper = (dims, gripper_range(self.reader, dims), gripper_groups(self.reader.info, dims))
        return self._gripper

    def _signals(self, ep: int) -> list[dict[str, Any]]:
        data = self.reader.read_episode(ep)
        signals: list[dict[str, Any]] = []
        setup = self._gripper_setup()
        arm = list(range(data.state.shape[1]))
        if setup is not None:
            dims, (lo, hi), groups = setup
            g = hand_signal(normalise_gripper(data.action[:, list(dims)], lo, hi), groups)
            names = self.reader.info.names("action") or ()
            for k, grp in enumerate(groups):
                first = names[dims[grp[0]]].lower() if dims[grp[0]] < len(names) else ""
                side = "left" if "left" in first else "right" if "right" in first else f"dim {dims[grp[0]]}"
                signals.append({"kind": "gripper", "name": f"gripper {side}", "values": _round(g[:, k])})
            if data.state.shape[1] == data.action.shape[1]:
                arm = [d for d in arm if d not in set(dims)]
        q = data.state[:, arm].astype(np.float64)
        speed = np.zeros(len(q))
        if len(q) > 1:
            speed[1:] = np.linalg.norm(np.diff(q, axis=0), axis=1) * self.reader.info.fps
            speed[0] = speed[1]
        signals.append({"kind": "speed", "name": "joint speed", "values": _round(speed)})
        for r in load_relations(self.paths, ep):
            curve = np.full(len(q), np.nan)
            f = np.asarray(r["frames"], dtype=np.int64)
            keep = (f >= 0) & (f < len(q))
            vals = np.array([np.nan if v is None else v for v in r["values"]], dtype=float)
            curve[f[keep]] = vals[keep]
            signals.append({"kind": "relation", "name": r["name"], "values": _round(curve, 5)})
        return signals

    def episode(self, ep: int) -> dict[str, Any]:
        meta = self.reader.episode(ep)  # a clear error for an unknown episode
        cams = self.frames.cameras(ep)
        for i, cam in enumerate(cams):
            cam["index"] = i
            if cam["video"]:
                self.frames.video(ep, str(cam["key"]))  # start decoding now
        costs = self.costs_current()
        c = costs.get(ep) if costs else None
        pct = cost_percentiles(costs, set(self.seeds)) if costs else {}
        return {
            "ep": ep,
            "length": self.lengths[ep],
            "fps": self.reader.info.fps,
            "tasks": list(meta.tasks),
            "cameras": cams,
            "signals": self._signals(ep),
            **self._tables_of(ep),
            "cost": None if c is None else c.cost,
            "cost_pct": pct.get(ep),
            "best_seed": None if c is None else c.seed,
            "compiled_factors": self.tables.compiled.factors if self.tables.compiled else None,
            **self._confidence_of(ep),
            "is_seed": ep in self.seeds,
            "seeds": sorted(self.seeds),
            "labels": list(LABELS),
        }

    def frame(self, ep: int, cam: int, index: int) -> bytes:
        cams = self.frames.cameras(ep)
        if not 0 <= cam < len(cams):
            raise StudioRequestError(f"episode {ep}: camera {cam} out of range (cameras: {len(cams)})", 404)
        if not cams[cam]["video"]:
            raise StudioRequestError(f"episode {ep}: no video on disk for camera {cams[cam]['key']}", 404)
        return self.frames.frame(ep, str(cams[cam]["key"]), index)

    # -- changes -----------------------------------------------------------------------------------
    def save_labels(self, ep: int, body: LabelsBody) -> dict[str, Any]:
        mode = cast(SaveMode, body.mode)
        self.reader.episode(ep)
        segs = None
        if mode != "remove_seed":
            raw = [s.model_dump() for s in body.segments] if body.segments is not None else None
            segs = parse_segments(raw, ep, self.lengths[ep])
        with self._lock:
            if mode == "reviewed":
                folder, current = self.paths.reviewed_dir, self.tables.reviewed
            else:
                folder, current = self.paths.seed_dir, self.tables.seed
            written = update_labels(folder, mode, ep, segs, current, self.paths.dataset, self.lengths)
            self.reload()
        if mode != "reviewed" and self.costs_current() is None:
            self.start_coverage()
        out = {"saved": str(written), "mode": mode, "episode": ep, "seeds": sorted(self.seeds)}
        return out | ({"dvc_yaml": self.refresh_dvc_yaml()} if mode != "reviewed" else {})

    def refresh_dvc_yaml(self) -> str:
        """After a seed or keyframe change in the data folder of the project's pipeline (``data/``, or
        ``data/<name>/`` of the dataset ``params.yaml`` names, see ``espada init``): ``dvc.yaml`` names
        it too (:func:`flows.dvc.refresh_dvc_yaml`); elsewhere (another dataset's folder, which the
        project's ``dvc.yaml`` does not describe) nothing to do."""
        from flows.dvc import refresh_dvc_yaml
        from flows.layout import data_folder

        mine = Path(self.paths.project).resolve() / data_folder(self.params)
        if Path(self.paths.data).resolve() != mine:
            return "left alone"
        return refresh_dvc_yaml(Path(self.paths.project), self.params)

    # -- confidence ----------------------------------------------------------------------------------
    def _confidence_stale(self) -> str | None:
        """Why the propagated labels' confidence cannot rank the episodes now (``None``: it can)."""
        prop = self.tables.propagated
        if prop is None:
            return "no propagated labels yet"
        if not prop.confidence:
            return f"the propagated labels ({prop.folder}) have no confidence column"
        if prop.seeds != set(self.seeds):
            return (
                f"the propagated labels are from seed(s) {sorted(prop.seeds)}, not the current seed(s) "
                f"{sorted(self.seeds)}: propagate again"
            )
        return None

    def _confidence_means(self) -> dict[int, float]:
        """Mean confidence of each propagated episode that has one (empty when stale, see above)."""
        prop = self.tables.propagated
        if prop is None or self._confidence_stale() is not None:
            return {}
        means = {ep: cov.mean_confidence(c) for ep, c in prop.confidence.items()}
        return {ep: m for ep, m in means.items() if m is not None}

    def _confidence_of(self, ep: int) -> dict[str, Any]:
        prop = self.tables.propagated
        c = prop.confidence.get(ep) if prop is not None else None
        return {
            "confidence": None if c is None else _round(c, 3),
            "confidence_mean": _r3(cov.mean_confidence(c)) if c is not None else None,
        }

    def suggest(self, with_video: bool) -> dict[str, Any]:
        """The next seed to label: the lowest mean confidence of the propagated labels of the current
        seeds; without one (no confidence column, or labels of other seeds), the highest alignment cost."""
        if not self.seeds:
            return {"episode": None, "reason": "no seeds yet: label an episode and save it as the seed"}
        pool = {e for e, v in self.videos.items() if v} if with_video else None
        means = self._confidence_means()
        by_conf = cov.suggest_by_confidence(means, self.seeds, pool)
        costs = self.costs_current()
        if by_conf is not None:
            ep, m = by_conf
            others = [v for e, v in means.items() if e not in self.seeds]
            median = float(np.median(others))
            c = costs.get(ep) if costs else None
            return {
                "episode": ep,
                "rule": "confidence",
                "confidence": round(m, 4),
                "median_confidence": round(median, 4),
                "cost": None if c is None else c.cost,
                "best_seed": None if c is None else c.seed,
                "with_video": with_video,
                "reason": f"its propagated labels have the lowest mean confidence, {m:.2f} (median {median:.2f} "
                f"over {len(others)} propagated episodes; 1 = sure)",
            }
        if costs is None:
            return {"job": asdict(self.start_coverage())}
        best = cov.suggest_seed(costs, self.seeds, pool)
        if best is None:
            return {"episode": None, "reason": "every candidate episode is already a seed"}
        ranked = sorted((c.cost for e, c in costs.items() if e not in self.seeds), reverse=True)
        pct = cost_percentiles(costs, set(self.seeds)).get(best.episode)
        median_cost = float(np.median(ranked)) if ranked else None
        why = self._confidence_stale() or "no propagated episode among the candidates has a confidence"
        return {
            "episode": best.episode,
            "rule": "cost",
            "cost": best.cost,
            "cost_pct": pct,
            "best_seed": best.seed,
            "with_video": with_video,
            "median_cost": median_cost,
            "reason": f"the seeds cover it worst: alignment to seed {best.seed} at percentile "
            f"{'?' if pct is None else f'{pct:.0f}'} of the episodes (100 = worst covered), cost {best.cost:.4g}"
            + ("" if median_cost is None else f", median {median_cost:.4g}")
            + f"; by cost because {why}",
        }

    # -- keyframes ---------------------------------------------------------------------------------
    def _entities(self) -> tuple[list[str], str]:
        """The entities a keyframe may name, and where they come from: ``tracks.entities`` when
        params.yaml sets them; else the dataset's own (the tracks stage output's entity names, then the
        keyframes file's); the simulator's defaults only for a simulated dataset (``sim/``)."""
        tracks = self.params.tracks
        if "entities" in tracks.model_fields_set:
            return [e.name for e in tracks.entities], "tracks.entities in params.yaml"
        found = self.paths.pipeline("tracks") / TRACKS_FILE
        if found.is_file():
            names = pq.read_table(found, columns=["entity"]).column("entity").unique().to_pylist()
            if names:
                return sorted(str(n) for n in names), f"entity names of {found}"
        try:
            records = kf.read_records(self.paths.keyframes)
        except Exception as exc:  # shown beside the file name; the page still opens
            log.warning("%s: %s", self.paths.keyframes, exc)
            records = []
        names = sorted({str(r["entity"]) for r in records if isinstance(r.get("entity"), str)})
        if names:
            return names, f"entities of {self.paths.keyframes}"
        if (self.paths.dataset / "sim").is_dir():
            return [e.name for e in tracks.entities], "the simulator's entities (a simulated dataset)"
        return [], "none: set tracks.entities in params.yaml to draw keyframes"

    def keyframes(self, ep: int | None) -> dict[str, Any]:
        records = kf.read_records(self.paths.keyframes)
        if ep is not None:
            records = [r for r in records if r.get("episode") == ep]
        return {
            "file": str(self.paths.keyframes),
            "entities": self.entities,
            "entities_from": self.entities_from,
            "keyframes": records,
        }

    def _check_keyframe(self, body: KeyframeKey) -> None:
        ep, frame = body.episode, body.frame
        meta = self.reader.episode(ep)
        if frame >= self.lengths[ep]:
            raise StudioRequestError(f"episode {ep}: frame {frame} out of range [0, {self.lengths[ep]})")
        if body.entity not in self.entities:
            raise StudioRequestError(
                f"keyframe entity {body.entity!r} is not one of {self.entities} ({self.entities_from})"
            )
        if body.camera is not None and body.camera not in meta.videos:
            raise StudioRequestError(
                f"keyframe camera {body.camera[:80]!r}: episode {ep} has cameras {sorted(meta.videos)}"
            )

    def _check_box(self, body: KeyframeBody) -> list[float]:
        x0, y0, x1, y1 = body.box
        cams = [body.camera] if body.camera is not None else list(self.reader.info.video_cameras)
        sizes = [
            s
            for cam in cams
            if cam in self.reader.info.features
            for s in [frame_size(self.reader.info.features[cam].shape, self.reader.info.features[cam].names)]
            if s is not None
        ]
        w, h = (max(s[0] for s in sizes), max(s[1] for s in sizes)) if sizes else (float("inf"),) * 2
        if not (0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h):
            frame = f"the {w}x{h} frame" if sizes else "the frame"
            raise StudioRequestError(
                f"keyframe box {[round(v, 1) for v in body.box]}: expected [x0, y0, x1, y1] pixels with "
                f"0 <= x0 < x1 and 0 <= y0 < y1, inside {frame} of {body.camera or 'the cameras'}"
            )
        return [x0, y0, x1, y1]

    def save_keyframe(self, body: KeyframeBody) -> dict[str, Any]:
        self._check_keyframe(body)
        box = self._check_box(body)
        with self._lock:
            kf.save_box(
                self.paths.keyframes, self.entities, body.episode, body.frame, body.entity, body.camera, box
            )
            self.refresh_dvc_yaml()
        return self.keyframes(body.episode)

    def delete_keyframe(self, body: KeyframeKey) -> dict[str, Any]:
        self._check_keyframe(body)
        with self._lock:
            kf.delete_box(
                self.paths.keyframes, self.entities, body.episode, body.frame, body.entity, body.camera
            )
            self.refresh_dvc_yaml()
        return self.keyframes(body.episode)


def coverage_job(studio: Studio, job: Job) -> dict[str, Any]:
    """Score every episode's alignment to its best seed and keep the costs (``.studio/coverage.json``)."""
    key = studio.current_key()
    if key is None:
        return {"message": "coverage: no seeds yet"}
    seeds = sorted(studio.seeds)
    job.progress(0, len(studio.lengths), "scoring alignment to the seeds")
    costs = cov.seed_coverage(
        studio.reader,
        seeds,
        studio.params.propagate,
        progress=lambda d, t: job.progress(d, t, f"scoring alignment to seed(s) {seeds}: {d}/{t}"),
        workers=current().workers,
    )
    cov.save_costs(studio.costs_path(), key, costs)
    studio.set_costs(costs, key)
    return {"message": f"coverage: {len(costs)} episodes scored against seed(s) {seeds}"}


def propagate_job(studio: Studio, job: Job) -> dict[str, Any]:
    """Run the propagate flow from the current seeds into ``LABELS/propagated``, then score coverage."""
    paths = studio.paths
    seed = paths.seed_source()
    if seed is None:
        raise NoSeedError(f"no seed labels: save an episode as the seed first (it goes to {paths.seed_dir})")
    record = run_propagate_flow(
        paths.dataset,
        seed,
        paths.propagated_dir,
        paths.params_path,
        paths.project,
        shards=max(1, min(studio.shards, len(studio.lengths))),
        progress=job.progress,
    )
    studio.reload()
    if studio.costs_current() is None:
        job.progress(0, len(studio.lengths), "scoring alignment to the seeds")
        coverage_job(studio, job)
    metrics = record.get("metrics", {})
    return {
        "message": (
            f"propagated from seed(s) {sorted(studio.seeds)} to {metrics.get('episodes')} episodes "
            f"({record['state'].lower()}, {record['seconds']:.1f} s) -> {paths.propagated_dir}"
        ),
        "state": record["state"],
        "seconds": record["seconds"],
        "out": str(paths.propagated_dir),
        "metrics": metrics,
    }
