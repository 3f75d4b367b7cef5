"""relations stage: ``center_3d`` of every entity (paper Eq. 1) and gripper–object distances (Eq. 2).

    espada stage relations --dataset DIR [--tracks DIR] --out DIR [--episodes 0-9]
    compute_relations(inputs, params, out_dir) -> StageResult   (tasks.contract)
    # writes OUT/centers.parquet (schema centers) and OUT/relations.parquet (schema relations)

Sources (``params.source``):

* ``camera`` — back-project each tracked centroid with its depth, ``p = Z K^{-1} [u, v, 1]^T`` with
  ``Z = z_scale * depth``, in that camera's frame (no extrinsics: the paper relies on the temporal
  trend of ``r_t``, not on a shared frame). ``K`` is ``params.intrinsics`` for every camera, else the
  camera's entry in ``DATASET/sim/cameras.json`` or ``DATASET/meta/cameras.json``, else a calibration in
  the camera's ``meta/info.json`` feature ``info`` (``K``/``intrinsics``/``fx fy cx cy``), else a pinhole
  from ``params.fov_deg`` and the camera's image size. Needs ``tracks`` (the tracks stage's folder), whose
  ``depth`` column the tracks stage samples at each mask (metric, or relative scaled by ``z_scale``).
  Lens distortion: a camera with coefficients has its centroids undistorted first
  (``cv2.undistortPoints`` for the ``opencv`` model, ``cv2.fisheye.undistortPoints`` for ``fisheye``) and
  ``p = Z [x_n, y_n, 1]^T`` from the undistorted normalised coordinates. The coefficients are
  ``params.distortion[camera]``, else a ``"distortion": {"model": "opencv" | "fisheye", "coefficients":
  [...]}`` object in the same camera entry that gave ``K`` (``cameras.json``; in ``meta/info.json`` the
  feature's ``info`` key ``distortion`` or ``video.distortion``); a ``K`` from ``params.intrinsics`` never
  takes the dataset's coefficients, which belong to the dataset's own calibration. Without coefficients
  the camera is pinhole (the simulator's cameras are). The manifest's ``backend.distortion`` records the
  model of every camera.
* ``world`` — the simulator's own 3D positions (``camera == "world"`` rows of
  ``DATASET/sim/oracle.parquet``); one pseudo-camera ``world``.

``r_t(g, o) = ||p_t^(g) - p_t^(o)||_2`` for every gripper ``g`` (``params.grippers``) and every object
``o`` (``params.objects``, or every other entity present), per frame and camera. Every
(frame, camera, entity) and (frame, camera, gripper, object) seen anywhere in the episode gets a row;
an entity that was not detected, or has no positive finite depth, has null coordinates, and every
distance involving it is null: invalid is never written as zero.

Camera selection (``selected``): at each frame exactly one camera is selected — the first of
``params.preferred_cameras`` that is present and has at least one valid relation at that frame;
otherwise the camera with the most valid relations at that frame (ties: preferred order, then name);
when no camera has a valid relation, the first camera in that order (its distances are null).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from tasks.contract import StageInputs, StageResult
from tasks.dataset.cameras import camera_matches
from tasks.errors import InputError, MissingInputError
from tasks.params import Distortion, Params, RelationsParams, parse_distortion
from tasks.schemas import (
    CAMERAS_FILE,
    CENTERS_FILE,
    ORACLE_FILE,
    RELATIONS_FILE,
    TRACKS_FILE,
    WORLD_CAMERA,
    TableWriter,
    read_table,
)

STAGE = "relations"


# -- Eq. 1 ------------------------------------------------------------------------------------------------
# OpenCV's undistortion is a fixed-point iteration; by default it stops after 5 steps, which leaves errors
# of several pixels at the periphery of a wide-angle lens (up to 20 cm at 2 m across a 90 degree 640x480
# lens with k1 = -0.28, measured), so it is run to convergence here. For strong pincushion distortion the
# fixed point does not converge at all, so every result is checked by reprojecting it with OpenCV's
# forward model (``cv2.projectPoints``) and refined by Newton's method (that model's Jacobian) where it
# misses its pixel.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
_NEWTON_STEPS = 30
_REPROJECTION_TOL_PX = 1e-3
"""A pixel whose undistorted ray reprojects farther than this from it is invalid (the lens model does not
invert there: outside the calibrated field, or past the radius where the polynomial folds over)."""


def _project_normalised(xy: np.ndarray, K: np.ndarray, d: Distortion) -> tuple[np.ndarray, np.ndarray]:
    """Distorted pixels ``(N, 2)`` of normalised points ``(x, y)`` and the Jacobian ``(N, 2, 2)``."""
    pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1).reshape(-1, 1, 3)
    zero = np.zeros(3)
    D = np.asarray(d.coefficients, float)
    if d.model == "fisheye":
        uv, jac = cv2.fisheye.projectPoints(pts, zero, zero, K, D)
        cols = [11, 12]  # d(u, v) / d(translation x, y) = d(u, v) / d(x, y) at rotation 0, z = 1
    else:
        uv, jac = cv2.projectPoints(pts, zero, zero, K, D)
        cols = [3, 4]
    return uv.reshape(-1, 2), jac[:, cols].reshape(-1, 2, 2)


def _undistort(uv: np.ndarray, K: np.ndarray, d: Distortion) -> np.ndarray:
    """Normalised undistorted coordinates ``(N, 2)`` of distorted pixels; NaN where the model does not invert."""
    src = uv.reshape(-1, 1, 2)
    D = np.asarray(d.coefficients, float)
    eye = np.eye(3)  # no rectification, normalised output
    if d.model == "fisheye":
        found = cv2.fisheye.undistortPoints(src, K, D, R=eye, P=eye, criteria=_UNDISTORT_CRITERIA)
    else:
        found = cv2.undistortPointsIter(src, K, D, eye, eye, _UNDISTORT_CRITERIA)
    start = np.linalg.solve(K, np.concatenate([uv, np.ones((len(uv), 1))], axis=1).T).T[:, :2]
    xy: np.ndarray = np.asarray(found, float).reshape(-1, 2)
    xy = np.where(np.isfinite(xy), xy, start)
    proj, jac = _project_normalised(xy, K, d)
    res = np.linalg.norm(uv - proj, axis=1)
    for _ in range(_NEWTON_STEPS):
        todo = np.flatnonzero(res > 1e-9)
        if todo.size == 0:
            break
        with np.errstate(all="ignore"):
            step = np.linalg.solve(jac[todo], (uv[todo] - proj[todo])[..., None])[..., 0]
        step = np.where(np.isfinite(step), step, 0.0)
        for _half in range(8):  # backtrack: keep a step only where it brings the pixel closer
            cand = xy[todo] + step
            p2, j2 = _project_normalised(cand, K, d)
            r2 = np.linalg.norm(uv[todo] - p2, axis=1)
            better = r2 < res[todo]
            idx = todo[better]
            xy[idx], proj[idx], jac[idx], res[idx] = cand[better], p2[better], j2[better], r2[better]
            todo, step = todo[~better], step[~better] / 2
            if todo.size == 0:
                break
    xy[~(res <= _REPROJECTION_TOL_PX)] = np.nan
    return xy


def normalised_rays(
    u: npt.ArrayLike, v: npt.ArrayLike, K: np.ndarray, distortion: Distortion | None = None
) -> np.ndarray:
    """``(N, 3)`` rays ``[x_n, y_n, 1]`` of pixels: ``K^{-1} [u, v, 1]^T`` after undistorting ``(u, v)``.

    Non-finite pixels give NaN rays, and so do pixels where the lens model does not invert (their
    undistorted ray would not reproject onto them). ``distortion`` ``None`` or ``model: none`` is a pinhole.
    """
    u, v = np.asarray(u, float).ravel(), np.asarray(v, float).ravel()
    K = np.asarray(K, float)
    if distortion is None or distortion.model == "none" or u.size == 0:
        return np.asarray(np.linalg.solve(K, np.stack([u, v, np.ones_like(u)])).T)
    finite = np.isfinite(u) & np.isfinite(v)
    rays = np.full((u.size, 3), np.nan)
    if finite.any():
        xy = _undistort(np.stack([u[finite], v[finite]], axis=1), K, distortion)
        rays[finite, :2], rays[finite, 2] = xy, 1.0
    return rays


def back_project(
    u: npt.ArrayLike,
    v: npt.ArrayLike,
    depth: npt.ArrayLike,
    K: np.ndarray,
    z_scale: float = 1.0,
    distortion: Distortion | None = None,
) -> np.ndarray:
    """``p = Z K^{-1} [u, v, 1]^T`` for arrays of pixels; ``(N, 3)``, NaN where the input is invalid.

    A pixel is invalid when ``u``, ``v`` or ``depth`` is NaN/inf, or ``depth <= 0``. With ``distortion``
    the pixel is undistorted first (:func:`normalised_rays`). ``depth`` is the Z (optical-axis) depth
    sampled at the pixel as observed: the depth map is registered with the distorted image, so sampling it
    at the distorted mask is right; only the ray direction through the pixel needs undistortion.
    """
    z = np.asarray(depth, float).ravel() * float(z_scale)
    rays = normalised_rays(u, v, K, distortion)
    p = rays * z[:, None]
    bad = ~(np.isfinite(rays).all(axis=1) & np.isfinite(z) & (z > 0))
    p[bad] = np.nan
    return p


def _as_matrix(entry: Any, where: str) -> np.ndarray:
    """A 3x3 camera matrix from one ``cameras.json`` entry (``K``/``intrinsics``/``fx..cy``/``fovy``)."""
    if isinstance(entry, dict):
        for key in ("K", "intrinsics", "camera_matrix"):
            if key in entry:
                return _as_matrix(entry[key], f"{where}.{key}")
        if {"fx", "fy", "cx", "cy"} <= set(entry):
            return np.array([[entry["fx"], 0, entry["cx"]], [0, entry["fy"], entry["cy"]], [0, 0, 1]], float)
        if "fovy" in entry and {"width", "height"} <= set(entry):
            f = 0.5 * float(entry["height"]) / np.tan(np.deg2rad(float(entry["fovy"])) / 2)
            return np.array(
                [[f, 0, (float(entry["width"]) - 1) / 2], [0, f, (float(entry["height"]) - 1) / 2], [0, 0, 1]]
            )
        raise InputError(
            f"{where}: no camera matrix; expected 'K' (3x3), 'fx/fy/cx/cy' or 'fovy' with width/height"
        )
    K = np.asarray(entry, float)
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3) or not np.isfinite(K).all() or abs(np.linalg.det(K)) < 1e-12:
        raise InputError(
            f"{where}: camera matrix must be an invertible 3x3 of finite numbers, got {K.tolist()}"
        )
    return K


@dataclass(frozen=True)
class CameraCalibration:
    """One camera's intrinsics as the relations stage uses them, and where each part came from."""

    K: np.ndarray
    distortion: Distortion | None
    """``None``: pinhole."""
    source: str
    """Where ``K`` came from (``params.yaml relations.intrinsics``, a file and entry, or ``fov_deg``)."""
    distortion_source: str | None = None

    def describe(self) -> dict[str, Any]:
        """The manifest's record: model, coefficients and where they came from."""
        if self.distortion is None or self.distortion.model == "none":
            return {"model": "none", "source": self.distortion_source}
        return {
            "model": self.distortion.model,
            "coefficients": list(self.distortion.coefficients),
            "source": self.distortion_source,
        }


_DISTORTION_KEYS = ("distortion", "video.distortion")


def _entry_distortion(entry: Any, where: str) -> tuple[Distortion | None, str | None]:
    """The ``"distortion"`` object of one camera entry (``None`` when absent), validated strictly."""
    if not isinstance(entry, dict):
        return None, None
    key = next((k for k in _DISTORTION_KEYS if k in entry), None)
    if key is None or entry[key] is None:
        return None, None
    return parse_distortion(entry[key], f"{where}.{key}"), f"{where}.{key}"


def _dataset_calibrations(
    dataset: Path, cameras: list[str], fov_deg: float | None
) -> dict[str, CameraCalibration] | None:
    """``K`` (and distortion) per camera from ``meta/info.json`` (a feature's ``info`` calibration, or
    ``fov_deg`` with the feature's image shape); ``None`` when some camera has neither."""
    info_path = Path(dataset) / "meta" / "info.json"
    if not info_path.is_file():
        return None
    try:
        features = json.loads(info_path.read_text()).get("features", {})
    except json.JSONDecodeError:
        return None
    out = {}
    for cam in cameras:
        key = next((k for k in features if camera_matches(cam, k)), None)
        feat = features.get(key, {}) if key else {}
        info = feat.get("info") or {}
        where = f"{info_path}:features.{key}.info"
        calib = {
            k.removeprefix("video."): v
            for k, v in info.items()
            if k.removeprefix("video.") in ("K", "intrinsics", "camera_matrix", "fx", "fy", "cx", "cy")
        }
        if calib:
            dist, dist_where = _entry_distortion(info, where)
            out[cam] = CameraCalibration(_as_matrix(calib, where), dist, where, dist_where)
            continue
        shape = feat.get("shape")
        if fov_deg is None or not shape or len(shape) < 2:
            return None
        names = feat.get("names") or []
        h, w = (
            (shape[1], shape[2])
            if names[:1] == ["channels"] or names[:1] == ["channel"]
            else (shape[0], shape[1])
        )
        f = 0.5 * float(w) / np.tan(np.deg2rad(fov_deg) / 2)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], float)
        out[cam] = CameraCalibration(K, None, f"params.yaml relations.fov_deg={fov_deg} with {where}")
    return out


def _cameras_file(dataset: Path) -> Path:
    """``sim/cameras.json`` or ``meta/cameras.json``, the first that exists (else the former)."""
    return next(
        (p for p in (Path(dataset) / CAMERAS_FILE, Path(dataset) / "meta" / "cameras.json") if p.is_file()),
        Path(dataset) / CAMERAS_FILE,
    )


def _file_calibrations(
    dataset: Path, cameras: list[str], params: RelationsParams
) -> dict[str, CameraCalibration]:
    path = _cameras_file(dataset)
    if not path.is_file():
        found = _dataset_calibrations(Path(dataset), cameras, params.fov_deg)
        if found is not None:
            return found
        raise MissingInputError(
            f"{path}: no camera intrinsics for cameras {cameras}; set relations.intrinsics (or relations.fov_deg) "
            "in params.yaml, or provide sim/cameras.json"
        )
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON ({exc})") from exc
    entries: dict[str, Any] = {}
    body = raw.get("cameras", raw) if isinstance(raw, dict) else raw
    if isinstance(body, list):
        entries = {str(e.get("name", e.get("camera"))): e for e in body if isinstance(e, dict)}
    elif isinstance(body, dict):
        entries = dict(body)
    out = {}
    for cam in cameras:
        key = next((k for k in entries if camera_matches(cam, k)), None)
        if key is None:
            raise InputError(f"{path}: no entry for camera {cam!r}; entries: {sorted(entries)}")
        where = f"{path}:{key}"
        dist, dist_where = _entry_distortion(entries[key], where)
        out[cam] = CameraCalibration(_as_matrix(entries[key], where), dist, where, dist_where)
    return out


def _params_distortion(cameras: list[str], params: RelationsParams) -> dict[str, Distortion]:
    """``params.distortion`` resolved to the tracked cameras; a key naming no camera is an error."""
    given = params.distortion or {}
    out: dict[str, Distortion] = {}
    for cam in cameras:
        keys = [k for k in given if camera_matches(cam, k)]
        exact = [k for k in keys if k == cam]
        if len(keys) > 1 and not exact:
            raise InputError(
                f"params.yaml relations.distortion: keys {keys} all name camera {cam!r}; keep one"
            )
        if keys:
            out[cam] = given[(exact or keys)[0]]
    unused = [k for k in given if not any(camera_matches(c, k) for c in cameras)]
    if unused:
        raise InputError(
            f"params.yaml relations.distortion: camera(s) {unused} match none of the tracked cameras {cameras}"
        )
    return out


def camera_calibrations(
    dataset: Path, cameras: list[str], params: RelationsParams
) -> dict[str, CameraCalibration]:
    """``K`` and lens distortion per camera (module docstring for the order of sources)."""
    if params.intrinsics is not None:
        K = _as_matrix(params.intrinsics, "params.yaml relations.intrinsics")
        out = {c: CameraCalibration(K, None, "params.yaml relations.intrinsics") for c in cameras}
    else:
        out = _file_calibrations(dataset, cameras, params)
    for cam, dist in _params_distortion(cameras, params).items():
        out[cam] = CameraCalibration(out[cam].K, dist, out[cam].source, "params.yaml relations.distortion")
    return out


def camera_matrices(dataset: Path, cameras: list[str], params: RelationsParams) -> dict[str, np.ndarray]:
    """``K`` per camera: ``params.intrinsics``, else ``sim/cameras.json`` / ``meta/cameras.json``, else
    ``meta/info.json`` (a calibration, or ``params.fov_deg`` with the image size)."""
    return {c: cal.K for c, cal in camera_calibrations(dataset, cameras, params).items()}


# -- per-episode geometry ------------------------------------------------------------------------------
def camera_order(cameras: list[str], preferred: tuple[str, ...]) -> list[str]:
    """Cameras with the preferred ones first (``preferred`` order), then the rest by name."""
    ranked = []
    for p in preferred:
        ranked += [c for c in sorted(cameras) if camera_matches(c, p) and c not in ranked]
    return ranked + [c for c in sorted(cameras) if c not in ranked]


def select_camera(valid: np.ndarray, n_preferred: int) -> np.ndarray:
    """Index of the selected camera per frame from ``valid`` ``(C, F)`` counts, cameras in preference order.

    The first of the ``n_preferred`` leading cameras with any valid relation wins; otherwise the most
    valid relations (first in order on ties); with none valid anywhere, camera 0.
    """
    F = valid.shape[1]
    choice = np.argmax(valid, axis=0)  # first maximum = preference order on ties
    pref_ok = valid[:n_preferred] > 0 if n_preferred else np.zeros((0, F), bool)
    if n_preferred:
        has = pref_ok.any(axis=0)
        choice = np.where(has, np.argmax(pref_ok, axis=0), choice)
    return choice


def _episode_rows(
    ep: int,
    frames: np.ndarray,
    cameras: list[str],
    entities: list[str],
    xyz: np.ndarray,
    grippers: list[str],
    objects: list[str],
    n_preferred: int,
) -> tuple[dict[str, Any], dict[str, Any], int]:
    """centers and relations columns for one episode; ``xyz`` is ``(C, F, E, 3)`` with NaN for invalid."""
    C, F, E = len(cameras), frames.size, len(entities)
    gi = [entities.index(g) for g in grippers]
    oi = [entities.index(o) for o in objects]
    pg, po = xyz[:, :, gi, None, :], xyz[:, :, None, oi, :]
    dist = np.linalg.norm(pg - po, axis=-1)  # (C, F, G, O), NaN propagates
    valid = np.isfinite(dist).reshape(C, F, -1).sum(axis=2)
    chosen = select_camera(valid, n_preferred)
    selected = np.arange(C)[:, None] == chosen[None, :]  # (C, F)
    cam_idx, f_idx, e_idx = np.meshgrid(np.arange(C), np.arange(F), np.arange(E), indexing="ij")
    flat = xyz.reshape(-1, 3)
    ok = np.isfinite(flat).all(axis=1)
    centers = {
        "episode_index": np.full(cam_idx.size, ep, np.int64),
        "frame_index": frames[f_idx.ravel()],
        "camera": pa.array(np.asarray(cameras, object)[cam_idx.ravel()], pa.string()),
        "entity": pa.array(np.asarray(entities, object)[e_idx.ravel()], pa.string()),
        **{k: pa.array(flat[:, j], pa.float64(), mask=~ok) for j, k in enumerate("xyz")},
    }
    n_g, n_o = len(gi), len(oi)
    c2, f2, g2, o2 = np.meshgrid(np.arange(C), np.arange(F), np.arange(n_g), np.arange(n_o), indexing="ij")
    d = dist.ravel()
    relations = {
        "episode_index": np.full(d.size, ep, np.int64),
        "frame_index": frames[f2.ravel()],
        "camera": pa.array(np.asarray(cameras, object)[c2.ravel()], pa.string()),
        "gripper": pa.array(np.asarray(grippers, object)[g2.ravel()], pa.string()),
        "object": pa.array(np.asarray(objects, object)[o2.ravel()], pa.string()),
        "distance": pa.array(d, pa.float64(), mask=~np.isfinite(d)),
        "selected": selected[c2.ravel(), f2.ravel()],
    }
    return centers, relations, int(np.isfinite(dist).any(axis=(0, 2, 3)).sum())


def _positions(
    table: pa.Table,
    ep_rows: np.ndarray,
    cameras: list[str],
    entities: list[str],
    cols: tuple[str, str, str],
) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the episode and a ``(C, F, E, 3)`` array of the given columns (NaN for null)."""
    sub = table.take(pa.array(ep_rows))
    fr = sub.column("frame_index").to_numpy()
    frames = np.unique(fr)
    cam = np.array([cameras.index(c) for c in sub.column("camera").to_pylist()])
    ent_names = sub.column("entity").to_pylist()
    keep = np.array([e in entities for e in ent_names], bool)
    ent = np.array([entities.index(e) if e in entities else -1 for e in ent_names])
    fi = np.searchsorted(frames, fr)
    vals = np.stack([sub.column(c).to_numpy(zero_copy_only=False).astype(float) for c in cols], axis=1)
    out = np.full((len(cameras), frames.size, len(entities), 3), np.nan)
    out[cam[keep], fi[keep], ent[keep]] = vals[keep]
    return frames, out


def _entities(present: set[str], params: RelationsParams, where: str) -> tuple[list[str], list[str]]:
    grippers = [g for g in params.grippers if g in present]
    if not grippers:
        raise InputError(
            f"{where}: none of the gripper entities {list(params.grippers)} (relations.grippers) is present; "
            f"entities: {sorted(present)}"
        )
    if params.objects is not None:
        missing = [o for o in params.objects if o not in present]
        if missing:
            raise InputError(
                f"{where}: object(s) {missing} (relations.objects) absent; entities: {sorted(present)}"
            )
        objects = list(params.objects)
    else:
        objects = sorted(present - set(params.grippers))
    if not objects:
        raise InputError(f"{where}: no object entity besides the grippers; entities: {sorted(present)}")
    return grippers, objects


def compute_relations(inputs: StageInputs, params: Params, out_dir: Path) -> StageResult:
    """Run the relations stage (see the module docstring)."""
    rp = params.relations
    dataset = inputs["dataset"]
    tracks = inputs.get("tracks")
    if rp.source == "world":
        src = dataset / ORACLE_FILE
        table = read_table(src, "oracle")
        table = table.filter(pc.equal(table.column("camera"), WORLD_CAMERA))
        if table.num_rows == 0:
            raise InputError(
                f"{src}: no camera='world' rows; relations.source: world needs simulator positions"
            )
        cols = ("x", "y", "z")
    else:
        if tracks is None:
            raise InputError(
                "relations.source is 'camera' but no tracks were given (--tracks DIR of the tracks stage)"
            )
        src = tracks / TRACKS_FILE if tracks.is_dir() else tracks
        table = read_table(src, "tracks")
        if table.num_rows == 0:
            raise InputError(f"{src}: the tracks table is empty")
        cols = ("centroid_u", "centroid_v", "depth")
    if inputs.episodes is not None:
        have = set(pc.unique(table.column("episode_index")).to_pylist())
        missing = sorted(set(inputs.episodes) - have)
        if missing:
            raise InputError(
                f"{src}: --episodes {missing} have no rows here (episodes present: {sorted(have)})"
            )
        table = table.filter(pc.is_in(table.column("episode_index"), pa.array(inputs.episodes, pa.int64())))
    where = str(src)
    present = set(table.column("entity").to_pylist())
    grippers, objects = _entities(present, rp, where)
    entities = grippers + objects
    cameras = camera_order(sorted(set(table.column("camera").to_pylist())), rp.preferred_cameras)
    n_pref = sum(any(camera_matches(c, p) for p in rp.preferred_cameras) for c in cameras)
    calib = camera_calibrations(dataset, cameras, rp) if rp.source == "camera" else {}

    eps = table.column("episode_index").to_numpy()
    order = np.argsort(eps, kind="stable")
    bounds = np.flatnonzero(np.diff(eps[order])) + 1
    groups = np.split(order, bounds)
    valid_frames: dict[int, int] = {}
    n_frames: dict[int, int] = {}
    with (
        TableWriter(out_dir / CENTERS_FILE, "centers") as wc,
        TableWriter(out_dir / RELATIONS_FILE, "relations") as wr,
    ):
        for rows in groups:
            ep = int(eps[rows[0]])
            frames, vals = _positions(table, rows, cameras, entities, cols)
            if rp.source == "camera":
                xyz = np.full_like(vals, np.nan)
                for ci, cam in enumerate(cameras):
                    v = vals[ci].reshape(-1, 3)
                    cal = calib[cam]
                    xyz[ci] = back_project(
                        v[:, 0], v[:, 1], v[:, 2], cal.K, rp.z_scale, cal.distortion
                    ).reshape(vals[ci].shape)
            else:
                xyz = np.where(np.isfinite(vals).all(axis=-1, keepdims=True), vals, np.nan)
            centers, relations, n_valid = _episode_rows(
                ep, frames, cameras, entities, xyz, grippers, objects, n_pref
            )
            wc.write(centers)
            wr.write(relations)
            valid_frames[ep], n_frames[ep] = n_valid, int(frames.size)
        if not any(valid_frames.values()):
            # Raised inside the writers' context, so neither table is published.
            raise InputError(
                f"{where}: no frame of any episode has a valid gripper–object distance (grippers {grippers}, "
                f"objects {objects}); every detection or depth is missing"
            )
    return StageResult(
        outputs=[CENTERS_FILE, RELATIONS_FILE],
        backend={
            "source": rp.source,
            "cameras": cameras,
            "grippers": grippers,
            "objects": objects,
            "units": "metres" if rp.source == "world" else f"camera depth x z_scale={rp.z_scale}",
            **({"distortion": {c: calib[c].describe() for c in cameras}} if calib else {}),
        },
        metrics={
            "episodes": len(valid_frames),
            "valid_frame_fraction": {
                str(e): valid_frames[e] / max(n_frames[e], 1) for e in sorted(valid_frames)
            },
            "episodes_without_valid_relations": sorted(e for e, n in valid_frames.items() if n == 0),
        },
    )
