"""The studio's HTTP server: static pages, a JSON API and a job queue, on 127.0.0.1 only.

Routes (JSON unless noted)::

    GET  /                                   the page (static/index.html)
    GET  /static/NAME                        assets shipped in this package
    GET  /api/overview                       every episode: timelines, cost, speed-up, fractions
    GET  /api/episode/EP                     signals (gripper, joint speed, r_t), label tables, cameras
    GET  /api/frame/EP/CAM/I.jpg             frame I of camera CAM (index into the episode's cameras), JPEG
    POST /api/labels/EP {mode, segments}     mode: seed | add_seed | reviewed | remove_seed
    POST /api/propagate                      queue the propagate flow; returns the job
    POST /api/coverage                       queue the coverage scoring; returns the job
    GET  /api/jobs/ID                        a job's state and progress
    GET  /api/suggest?video=1                the next seed to label (or the job computing it)
    GET  /api/keyframes?episode=EP           keyframes of an episode, the entities and the file
    POST /api/keyframes {episode, frame, entity, camera, box}   add or replace one box
    POST /api/keyframes/delete {episode, frame, entity, camera} remove one

Requests whose ``Host`` is not the loopback address are refused (a page on another site cannot reach the
API through DNS rebinding), and POST bodies must be ``application/json`` (a cross-site form cannot send
one without a CORS preflight, which is never answered).
"""

from __future__ import annotations

import itertools
import json
import logging
import mimetypes
import re
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any, cast
from urllib.parse import parse_qs, urlparse

import numpy as np

from flows.studio import coverage as cov
from flows.studio import keyframes as kf
from flows.studio.frames import FrameCache
from flows.studio.labels import LabelsWriteError, SaveMode, parse_segments, update_labels
from flows.studio.propagate import run_propagate_flow
from flows.studio.sources import LabelTables, StudioPaths, load_relations, open_reader, runs, speedup
from tasks.dataset.reader import DatasetError, gripper_dims
from tasks.execution import current
from tasks.gripper import gripper_groups, gripper_range, hand_signal, normalise_gripper
from tasks.schemas import LABELS, SchemaError
from tasks.segments import Segment, SegmentError

log = logging.getLogger(__name__)

STATIC = Path(__file__).parent / "static"
USER_ERRORS = (
    ValueError,
    SegmentError,
    SchemaError,
    DatasetError,
    LabelsWriteError,
    FileNotFoundError,
    KeyError,
)


# -- jobs ---------------------------------------------------------------------------------------------
@dataclass
class Job:
    id: int
    kind: str
    state: str = "queued"
    """queued, running, done, failed"""
    done: int = 0
    total: int = 0
    message: str = ""
    error: str | None = None
    result: dict[str, Any] = field(default_factory=dict)
    queued: float = field(default_factory=time.time)
    started: float | None = None
    finished: float | None = None

    def progress(self, done: int, total: int, message: str = "") -> None:
        self.done, self.total = done, total
        if message:
            self.message = message


class JobQueue:
    """Jobs run one at a time, in order, on one worker thread (the data folder has one writer)."""

    def __init__(self) -> None:
        self.jobs: dict[int, Job] = {}
        self._fns: dict[int, Callable[[Job], dict[str, Any] | None]] = {}
        self._queue: deque[int] = deque()
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        threading.Thread(target=self._run, name="studio-jobs", daemon=True).start()

    def submit(self, kind: str, fn: Callable[[Job], dict[str, Any] | None]) -> Job:
        with self._cond:
            for job in self.jobs.values():  # the same work already waiting: share it
                if job.kind == kind and job.state == "queued":
                    return job
            job = Job(next(self._ids), kind, message=f"{kind}: queued")
            self.jobs[job.id] = job
            self._fns[job.id] = fn
            self._queue.append(job.id)
            self._cond.notify()
            return job

    def start(self, kind: str, fn: Callable[[Job], dict[str, Any] | None]) -> Job:
        """The job of ``kind`` already queued or running, or a new one (work that reads the current
        tables, such as scoring coverage, needs no second run while one is under way)."""
        with self._cond:
            return self.active(kind) or self.submit(kind, fn)

    def active(self, kind: str) -> Job | None:
        return next(
            (j for j in self.jobs.values() if j.kind == kind and j.state in ("queued", "running")), None
        )

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: bool(self._queue))
                job_id = self._queue.popleft()
            job, fn = self.jobs[job_id], self._fns.pop(job_id)
            job.state, job.started = "running", time.time()
            try:
                job.result = fn(job) or {}
                job.state = "done"
                job.message = job.result.get("message", f"{job.kind}: done")
            except USER_ERRORS as exc:
                job.state, job.error = "failed", str(exc)
            except Exception as exc:  # shown on the page; the traceback goes to the log
                log.error("job %s failed:\n%s", job.kind, traceback.format_exc())
                job.state, job.error = "failed", f"{type(exc).__name__}: {exc}"
            job.finished = time.time()


# -- the studio's state -------------------------------------------------------------------------------
def _round(values: np.ndarray, digits: int = 4) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(v), digits) for v in np.asarray(values, float)]


class Studio:
    """What the pages show and change, for one dataset and one labels folder."""

    def __init__(self, paths: StudioPaths, shards: int = 4, score_on_start: bool = True) -> None:
        self.paths = paths
        self.shards = shards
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
        self._gripper: tuple[tuple[int, ...], tuple[np.ndarray, np.ndarray], list[list[int]]] | None = None
        self._restore_costs(score_on_start)

    # -- label tables and costs --------------------------------------------------------------------
    @property
    def seeds(self) -> dict[int, list[Segment]]:
        return self.tables.seed

    def _costs_path(self) -> Path:
        return self.paths.labels / ".studio" / "coverage.json"

    def _current_key(self) -> str | None:
        if not self.seeds:
            return None
        return cov.coverage_key(self.paths.dataset, self.seeds, self.params.propagate)

    def _restore_costs(self, score: bool) -> None:
        """Costs cached for the current seeds, else (with ``score``) a background job computing them."""
        key = self._current_key()
        if key is None:
            return
        found = cov.load_costs(self._costs_path(), key)
        if found is not None:
            self.costs, self.costs_key = found, key
        elif score:
            self.start_coverage()

    def reload(self) -> None:
        with self._lock:
            self.tables = LabelTables.load(self.paths, self.lengths)
            self._overview = None

    def costs_current(self) -> dict[int, cov.Coverage] | None:
        key = self._current_key()
        return self.costs if key is not None and key == self.costs_key else None

    def start_coverage(self) -> Job:
        return self.jobs.start("coverage", self._coverage_job)

    def _coverage_job(self, job: Job) -> dict[str, Any]:
        key = self._current_key()
        if key is None:
            return {"message": "coverage: no seeds yet"}
        seeds = sorted(self.seeds)
        job.progress(0, len(self.lengths), "scoring alignment to the seeds")
        costs = cov.seed_coverage(
            self.reader,
            seeds,
            self.params.propagate,
            progress=lambda d, t: job.progress(d, t, f"scoring alignment to seed(s) {seeds}: {d}/{t}"),
            workers=current().workers,
        )
        cov.save_costs(self._costs_path(), key, costs)
        with self._lock:
            self.costs, self.costs_key = costs, key
            self._overview = None
        return {"message": f"coverage: {len(costs)} episodes scored against seed(s) {seeds}"}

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
        factors: dict[str, int] = {str(k): int(v) for k, v in self.params.compile.factors.items()}
        rows = []
        for ep in sorted(self.lengths):
            length = self.lengths[ep]
            codes = prop.codes.get(ep) if prop is not None else None
            c = costs.get(ep) if costs is not None else None
            row: dict[str, Any] = {
                "ep": ep,
                "length": length,
                "video": self.videos.get(ep, False),
                "seed": runs(t.seed[ep]) if ep in t.seed else None,
                "reviewed": runs(t.reviewed[ep]) if ep in t.reviewed else None,
                "truth": runs(t.truth[ep]) if ep in t.truth else None,
                "prop": runs(prop.segments[ep]) if prop is not None and ep in prop.segments else None,
                "forced": prop.forced.get(ep) if prop is not None else None,
                "prop_seed": prop.seed_episode.get(ep) if prop is not None else None,
                "cost": None if c is None else round(c.cost, 6),
                "best_seed": None if c is None else c.seed,
                "precision": None if codes is None else round(float(codes.mean()), 4),
                "speedup": None if codes is None else _r3(speedup(codes, factors)),
            }
            rows.append(row)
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
            "costs_ready": costs is not None,
            "episodes": rows,
            "labels": list(LABELS),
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

    def episode(self, ep: int) -> dict[str, Any]:
        self.reader.episode(ep)  # a clear error for an unknown episode
        data = self.reader.read_episode(ep)
        fps = self.reader.info.fps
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
            speed[1:] = np.linalg.norm(np.diff(q, axis=0), axis=1) * fps
            speed[0] = speed[1]
        signals.append({"kind": "speed", "name": "joint speed", "values": _round(speed)})
        for r in load_relations(self.paths, ep):
            curve = np.full(len(q), np.nan)
            f = np.asarray(r["frames"], dtype=np.int64)
            keep = (f >= 0) & (f < len(q))
            vals = np.array([np.nan if v is None else v for v in r["values"]], dtype=float)
            curve[f[keep]] = vals[keep]
            signals.append({"kind": "relation", "name": r["name"], "values": _round(curve, 5)})
        t = self.tables
        prop = t.propagated
        cams = self.frames.cameras(ep)
        for i, cam in enumerate(cams):
            cam["index"] = i
            if cam["video"]:
                self.frames.video(ep, str(cam["key"]))  # start decoding now
        costs = self.costs_current()
        c = costs.get(ep) if costs else None
        return {
            "ep": ep,
            "length": self.lengths[ep],
            "fps": fps,
            "tasks": list(self.reader.episode(ep).tasks),
            "cameras": cams,
            "signals": signals,
            "seed": runs(t.seed[ep]) if ep in t.seed else None,
            "reviewed": runs(t.reviewed[ep]) if ep in t.reviewed else None,
            "truth": runs(t.truth[ep]) if ep in t.truth else None,
            "prop": runs(prop.segments[ep]) if prop is not None and ep in prop.segments else None,
            "forced": prop.forced.get(ep) if prop is not None else None,
            "prop_seed": prop.seed_episode.get(ep) if prop is not None else None,
            "cost": None if c is None else c.cost,
            "best_seed": None if c is None else c.seed,
            "is_seed": ep in t.seed,
            "seeds": sorted(t.seed),
            "labels": list(LABELS),
        }

    # -- changes -----------------------------------------------------------------------------------
    def save_labels(self, ep: int, body: dict[str, Any]) -> dict[str, Any]:
        raw_mode = str(body.get("mode", ""))
        if raw_mode not in ("seed", "add_seed", "reviewed", "remove_seed"):
            raise ValueError(f"mode {raw_mode!r}: expected seed, add_seed, reviewed or remove_seed")
        mode = cast(SaveMode, raw_mode)
        self.reader.episode(ep)
        segs = None if mode == "remove_seed" else parse_segments(body.get("segments"), ep, self.lengths[ep])
        with self._lock:
            if mode == "reviewed":
                folder, current = self.paths.reviewed_dir, self.tables.reviewed
            else:
                folder, current = self.paths.seed_dir, self.tables.seed
            written = update_labels(
                folder,
                mode,
                ep,
                segs,
                current,
                self.paths.dataset,
                self.lengths,
            )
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
        from flows.project import data_folder

        mine = Path(self.paths.project).resolve() / data_folder(self.params)
        if Path(self.paths.data).resolve() != mine:
            return "left alone"
        return refresh_dvc_yaml(Path(self.paths.project), self.params)

    def start_propagate(self) -> Job:
        return self.jobs.start("propagate", self._propagate_job)

    def _propagate_job(self, job: Job) -> dict[str, Any]:
        seed = self.paths.seed_source()
        if seed is None:
            raise ValueError(
                f"no seed labels: save an episode as the seed first (it goes to {self.paths.seed_dir})"
            )
        record = run_propagate_flow(
            self.paths.dataset,
            seed,
            self.paths.propagated_dir,
            self.paths.params_path,
            self.paths.project,
            shards=max(1, min(self.shards, len(self.lengths))),
            progress=job.progress,
        )
        self.reload()
        if self.costs_current() is None:
            job.progress(0, len(self.lengths), "scoring alignment to the seeds")
            self._coverage_job(job)
        metrics = record.get("metrics", {})
        return {
            "message": (
                f"propagated from seed(s) {sorted(self.seeds)} to {metrics.get('episodes')} episodes "
                f"({record['state'].lower()}, {record['seconds']:.1f} s) -> {self.paths.propagated_dir}"
            ),
            "state": record["state"],
            "seconds": record["seconds"],
            "out": str(self.paths.propagated_dir),
            "metrics": metrics,
        }

    def suggest(self, with_video: bool) -> dict[str, Any]:
        if not self.seeds:
            return {"episode": None, "reason": "no seeds yet: label an episode and save it as the seed"}
        costs = self.costs_current()
        if costs is None:
            return {"job": asdict(self.start_coverage())}
        pool = {e for e, v in self.videos.items() if v} if with_video else None
        best = cov.suggest_seed(costs, self.seeds, pool)
        if best is None:
            return {"episode": None, "reason": "every candidate episode is already a seed"}
        ranked = sorted((c.cost for e, c in costs.items() if e not in self.seeds), reverse=True)
        return {
            "episode": best.episode,
            "cost": best.cost,
            "best_seed": best.seed,
            "with_video": with_video,
            "median_cost": float(np.median(ranked)) if ranked else None,
        }

    # -- keyframes ---------------------------------------------------------------------------------
    @property
    def entities(self) -> list[str]:
        return [e.name for e in self.params.tracks.entities]

    def keyframes(self, ep: int | None) -> dict[str, Any]:
        records = kf.read_records(self.paths.keyframes)
        if ep is not None:
            records = [r for r in records if int(r.get("episode", -1)) == ep]
        return {"file": str(self.paths.keyframes), "entities": self.entities, "keyframes": records}

    def save_keyframe(self, body: dict[str, Any], delete: bool = False) -> dict[str, Any]:
        try:
            ep, frame, entity = int(body["episode"]), int(body["frame"]), str(body["entity"])
        except (KeyError, TypeError, ValueError):
            raise ValueError("keyframe: expected episode, frame, entity (and box [x0, y0, x1, y1])") from None
        camera = body.get("camera") or None
        self.reader.episode(ep)
        if not 0 <= frame < self.lengths[ep]:
            raise ValueError(f"episode {ep}: frame {frame} out of range [0, {self.lengths[ep]})")
        with self._lock:
            if delete:
                kf.delete_box(self.paths.keyframes, self.entities, ep, frame, entity, camera)
            else:
                box = body.get("box")
                if not isinstance(box, list) or len(box) != 4:
                    raise ValueError(f"keyframe box {box!r}: expected [x0, y0, x1, y1] in pixels")
                kf.save_box(self.paths.keyframes, self.entities, ep, frame, entity, camera, box)
            self.refresh_dvc_yaml()
        return self.keyframes(ep)


def _r3(v: float | None) -> float | None:
    return None if v is None else round(v, 3)


# -- HTTP ---------------------------------------------------------------------------------------------
FRAME_RE = re.compile(r"^/api/frame/(\d+)/(\d+)/(\d+)\.jpg$")
EPISODE_RE = re.compile(r"^/api/episode/(\d+)$")
LABELS_RE = re.compile(r"^/api/labels/(\d+)$")
JOB_RE = re.compile(r"^/api/jobs/(\d+)$")


class StudioHandler(BaseHTTPRequestHandler):
    server: StudioServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s - %s", self.address_string(), format % args)

    # -- responses ---------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=3600" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, doc: Any, status: int = 200) -> None:
        self._send(status, json.dumps(doc, default=str).encode(), "application/json")

    def _error(self, status: int, message: str) -> None:
        self._json({"error": message}, status)

    def _host_ok(self) -> bool:
        host = (self.headers.get("Host") or "").rsplit(":", 1)[0].strip("[]")
        return host in ("127.0.0.1", "localhost", "::1")

    def _guard(self, fn: Callable[[], None]) -> None:
        if not self._host_ok():
            self._error(HTTPStatus.FORBIDDEN, "the studio answers only on 127.0.0.1")
            return
        try:
            fn()
        except USER_ERRORS as exc:
            self._error(HTTPStatus.BAD_REQUEST, str(exc).strip("'\""))
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as exc:
            log.error("%s %s:\n%s", self.command, self.path, traceback.format_exc())
            self._error(HTTPStatus.INTERNAL_SERVER_ERROR, f"{type(exc).__name__}: {exc}")

    def _body(self) -> dict[str, Any]:
        if not (self.headers.get("Content-Type") or "").startswith("application/json"):
            raise ValueError("POST bodies must be application/json")
        n = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(n) if n else b"{}"
        try:
            doc = json.loads(raw or b"{}")
        except json.JSONDecodeError as exc:
            raise ValueError(f"request body is not JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise ValueError("request body must be a JSON object")
        return doc

    # -- routes ------------------------------------------------------------------------------------
    def do_GET(self) -> None:
        self._guard(self._get)

    def do_POST(self) -> None:
        self._guard(self._post)

    def _get(self) -> None:
        studio = self.server.studio
        url = urlparse(self.path)
        path, query = url.path, parse_qs(url.query)
        if path in ("/", "/index.html"):
            return self._static("index.html")
        if path.startswith("/static/"):
            return self._static(path[len("/static/") :])
        if path == "/api/overview":
            return self._send(200, studio.overview_json(), "application/json")
        if m := EPISODE_RE.match(path):
            return self._json(studio.episode(int(m.group(1))))
        if m := FRAME_RE.match(path):
            ep, cam, i = (int(g) for g in m.groups())
            cams = studio.frames.cameras(ep)
            if not 0 <= cam < len(cams):
                raise ValueError(f"episode {ep}: camera {cam} out of range (cameras: {len(cams)})")
            return self._send(
                200, studio.frames.frame(ep, str(cams[cam]["key"]), i), "image/jpeg", cache=True
            )
        if m := JOB_RE.match(path):
            job = studio.jobs.jobs.get(int(m.group(1)))
            if job is None:
                return self._error(HTTPStatus.NOT_FOUND, f"no job {m.group(1)}")
            return self._json(asdict(job))
        if path == "/api/suggest":
            return self._json(studio.suggest(query.get("video", ["0"])[0] in ("1", "true")))
        if path == "/api/keyframes":
            ep_arg = query.get("episode", [None])[0]
            return self._json(studio.keyframes(int(ep_arg) if ep_arg is not None else None))
        self._error(HTTPStatus.NOT_FOUND, f"no route {path}")

    def _post(self) -> None:
        studio = self.server.studio
        path = urlparse(self.path).path
        body = self._body()
        if m := LABELS_RE.match(path):
            return self._json(studio.save_labels(int(m.group(1)), body))
        if path == "/api/propagate":
            return self._json(asdict(studio.start_propagate()))
        if path == "/api/coverage":
            return self._json(asdict(studio.start_coverage()))
        if path == "/api/keyframes":
            return self._json(studio.save_keyframe(body))
        if path == "/api/keyframes/delete":
            return self._json(studio.save_keyframe(body, delete=True))
        self._error(HTTPStatus.NOT_FOUND, f"no route {path}")

    def _static(self, name: str) -> None:
        target = (STATIC / name).resolve()
        if STATIC.resolve() not in target.parents or not target.is_file():
            return self._error(HTTPStatus.NOT_FOUND, f"no static file {name}")
        ctype = mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        if ctype.startswith("text/") or ctype.endswith("javascript"):
            ctype += "; charset=utf-8"
        self._send(200, target.read_bytes(), ctype)


class StudioServer(ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, studio: Studio, port: int = 0) -> None:
        super().__init__(("127.0.0.1", port), StudioHandler)
        self.studio = studio

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/"

    def server_close(self) -> None:
        super().server_close()
        self.studio.frames.close()


def make_server(paths: StudioPaths, port: int = 0, shards: int = 4) -> StudioServer:
    """A studio server bound to 127.0.0.1 (``port`` 0 picks a free one); call ``serve_forever``."""
    return StudioServer(Studio(paths, shards=shards), port)
