"""Offscreen MuJoCo camera for the sample data set: RGB, metric depth and segmentation from one scene.

One colour pass gives both the RGB image and the depth buffer; a second, unlit pass gives per-pixel
geom ids. :func:`camera_model` returns the camera's intrinsics and extrinsics in the OpenCV convention
(x right, y down, z forward; pixel centres at integer coordinates), so a pixel ``(u, v)`` with depth ``Z``
back-projects to ``p_cam = Z K^-1 [u, v, 1]`` and ``p_world = R^T (p_cam - t)`` with
``[R | t] = world_to_camera``.

    cam = SceneCamera(physics.model.ptr, "top", height=480, width=640)
    rgb, depth, seg = cam.render(physics.data.ptr)   # (H,W,3) uint8, (H,W) float32 m, (H,W,2) int32
    stats = mask_stats(seg, depth, geom_ids)        # centroid, bbox, area, median depth
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

# MuJoCo camera frame (x right, y up, looking along -z) to OpenCV's (x right, y down, z forward).
_MJ_TO_CV = np.diag([1.0, -1.0, -1.0])
_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing an array with the enum is elementwise Python


@dataclass(frozen=True)
class CameraModel:
    name: str
    width: int
    height: int
    K: np.ndarray
    world_to_camera: np.ndarray
    """4x4 homogeneous transform taking world points to OpenCV camera coordinates."""

    def to_json(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "world_to_camera": self.world_to_camera.tolist(),
        }


def camera_model(
    model: mujoco.MjModel, data: mujoco.MjData, camera: str, height: int, width: int, name: str | None = None
) -> CameraModel:
    """Pinhole model of a MuJoCo camera at its current pose (call after ``mj_forward``)."""
    cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cam_id < 0:
        raise ValueError(f"camera {camera!r} is not in the model")
    fovy = np.deg2rad(model.cam_fovy[cam_id])
    f = (height / 2.0) / np.tan(fovy / 2.0)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    rot = _MJ_TO_CV @ data.cam_xmat[cam_id].reshape(3, 3).T
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = -rot @ data.cam_xpos[cam_id]
    return CameraModel(name or camera, width, height, K, T)


def _gl_context(width: int, height: int) -> Any:
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        from mujoco.egl import GLContext
    return GLContext(width, height)


class SceneCamera:
    """Renders one fixed camera of a model offscreen (EGL unless ``MUJOCO_GL`` says otherwise).

    Shadows and 4x multisampling are off by default: with software OpenGL (no GPU) they cost about three
    quarters of the frame time, and the shadow map shows blotchy artefacts on the table there anyway.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: str,
        height: int,
        width: int,
        shadows: bool = False,
        multisample: bool = False,
    ) -> None:
        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(
                f"image size {height}x{width} exceeds the model's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        self.model = model
        self.height, self.width = height, width
        self._ctx = _gl_context(width, height)
        self._ctx.make_current()
        self._scene = mujoco.MjvScene(model, maxgeom=10000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        samples = model.vis.quality.offsamples
        if not multisample:
            model.vis.quality.offsamples = 0  # read when the context is made
        try:
            self._mjr = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        finally:
            model.vis.quality.offsamples = samples
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._mjr)
        self._mjr.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam.fixedcamid < 0:
            raise ValueError(f"camera {camera!r} is not in the model")
        extent = model.stat.extent
        self.near = float(model.vis.map.znear * extent)
        self.far = float(model.vis.map.zfar * extent)

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """RGB (H,W,3) uint8, depth (H,W) float32 in metres (NaN on the background), seg (H,W,2) int32."""
        self._ctx.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )
        rgb = np.empty((self.height, self.width, 3), np.uint8)
        zbuf = np.empty((self.height, self.width), np.float32)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(rgb, zbuf, self._rect, self._mjr)
        depth = self._linear_depth(zbuf)

        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        ids = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._mjr)
        mujoco.mjr_readPixels(ids, None, self._rect, self._mjr)
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        seg = self._segmentation(ids)
        # OpenGL rows run bottom-up.
        return np.flipud(rgb).copy(), np.flipud(depth).copy(), np.flipud(seg).copy()

    def _linear_depth(self, zbuf: np.ndarray) -> np.ndarray:
        # Same conversion as mujoco.Renderer for mjDEPTH_ZEROFAR: z-buffer to distance along the optical axis.
        near, far = self.near, self.far
        c = -0.5 * (-(far + near) / (far - near)) - 0.5
        d = -0.5 * (-(2.0 * far * near) / (far - near))
        depth = (d / (zbuf.astype(np.float64) + c)).astype(np.float32)
        depth[depth >= 0.99 * far] = np.nan
        return depth

    def _segmentation(self, ids: np.ndarray) -> np.ndarray:
        code = (
            ids[..., 0].astype(np.int64)
            + ids[..., 1].astype(np.int64) * 256
            + ids[..., 2].astype(np.int64) * 65536
        )
        n = self._scene.ngeom
        table = np.full((n + 1, 2), -1, np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid != -1:
                table[g.segid + 1] = (g.objid, g.objtype)
        return table[np.clip(code, 0, n)]

    def close(self) -> None:
        if self._mjr is not None:
            self._mjr.free()
            self._mjr = None
        if self._ctx is not None:
            self._ctx.free()
            self._ctx = None


MASK_FIELDS = ("centroid_u", "centroid_v", "bbox_x0", "bbox_y0", "bbox_x1", "bbox_y1", "area", "depth")


def mask_stats(seg: np.ndarray, depth: np.ndarray, geom_ids: Iterable[int]) -> dict[str, float | None]:
    """Centroid (u = column, v = row), bbox ``[x0, x1) x [y0, y1)``, area and median depth of a geom mask.

    All values are ``None`` when no pixel of the geoms is visible.
    """
    return entity_mask_stats(seg, depth, [list(geom_ids)])[0]


def entity_mask_stats(
    seg: np.ndarray, depth: np.ndarray, groups: Sequence[Sequence[int]]
) -> list[dict[str, float | None]]:
    """:func:`mask_stats` for several entities (each a group of geom ids) from one labelling pass."""
    lut = np.full(max((max(g) for g in groups if g), default=0) + 2, -1, np.int32)
    for e, group in enumerate(groups):
        lut[np.asarray(group, int)] = e
    objid, objtype = seg[..., 0], seg[..., 1]
    ids = np.where((objtype == _GEOM) & (objid >= 0) & (objid < lut.size - 1), objid, lut.size - 1)
    label = lut[ids]
    out = []
    for e in range(len(groups)):
        rows, cols = np.nonzero(label == e)
        if rows.size == 0:
            out.append(dict.fromkeys(MASK_FIELDS))
            continue
        d = depth[rows, cols]
        d = d[np.isfinite(d)]
        out.append(
            {
                "centroid_u": float(cols.mean()),
                "centroid_v": float(rows.mean()),
                "bbox_x0": float(cols.min()),
                "bbox_y0": float(rows.min()),
                "bbox_x1": float(cols.max() + 1),
                "bbox_y1": float(rows.max() + 1),
                "area": float(rows.size),
                "depth": float(np.median(d)) if d.size else None,
            }
        )
    return out


def back_project(u: np.ndarray, v: np.ndarray, depth: np.ndarray, cam: CameraModel) -> np.ndarray:
    """World points (N, 3) of pixels ``(u, v)`` at optical-axis depth ``depth`` (paper Eq. 1)."""
    uv1 = np.stack([np.asarray(u, float), np.asarray(v, float), np.ones(np.size(u))], axis=-1)
    p_cam = (np.linalg.inv(cam.K) @ uv1.T).T * np.asarray(depth, float)[:, None]
    R, t = cam.world_to_camera[:3, :3], cam.world_to_camera[:3, 3]
    return (p_cam - t) @ R
