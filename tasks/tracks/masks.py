"""Binary masks: compact storage (COCO RLE), geometry (bbox, centroid, area), overlaps, depth at a mask.

    rle = encode_rle(mask)             # str: pycocotools compressed counts, with the size, as JSON
    mask = decode_rle(rle)             # (H, W) bool
    geometry(mask)                     # MaskGeometry(bbox, centroid, area) or None when empty
    box_iou(a, b)                      # (N, M) IoU of xyxy boxes
    mask_depth(depth_map, mask)        # median depth inside the mask (NaN when none is valid)

The ``mask_rle`` column of the tracks table holds ``{"size": [H, W], "counts": "..."}`` as compact JSON,
exactly what ``pycocotools.mask.decode`` takes back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np
from pycocotools import mask as mask_utils

from tasks.errors import InputError


@dataclass(frozen=True)
class MaskGeometry:
    bbox: tuple[float, float, float, float]
    """``(x0, y0, x1, y1)`` in pixels; ``x1``/``y1`` exclusive (one past the last mask pixel)."""
    centroid: tuple[float, float]
    """``(u, v)``: mean pixel column and row of the mask."""
    area: int


def encode_rle(mask: np.ndarray) -> str:
    """COCO RLE (compressed counts) of a 2D boolean mask, as compact JSON text."""
    m = np.asfortranarray(np.asarray(mask, dtype=np.uint8))
    if m.ndim != 2:
        raise InputError(f"encode_rle: expected a 2D mask, got shape {m.shape}")
    rle = mask_utils.encode(m)
    return json.dumps(
        {"size": [int(s) for s in rle["size"]], "counts": rle["counts"].decode("ascii")},
        separators=(",", ":"),
    )


def decode_rle(text: str) -> np.ndarray:
    """The ``(H, W)`` boolean mask of an :func:`encode_rle` string."""
    rle = json.loads(text)
    return mask_utils.decode({"size": rle["size"], "counts": rle["counts"].encode("ascii")}).astype(bool)


def geometry(mask: np.ndarray) -> MaskGeometry | None:
    """Bounding box, centroid and area of a boolean mask; ``None`` when it is empty.

    ``cv2.boundingRect`` of the nonzero pixels, then ``cv2.moments`` of the binary image inside that box
    only (``m00`` the area, ``m10 / m00`` and ``m01 / m00`` the mean column and row, offset by the box
    corner): a small object in a large frame costs a small box. A Fortran-ordered mask (what
    :func:`decode_rle` returns) is read through its C-ordered transpose, with the axes swapped back, rather
    than copied. :func:`geometry_numpy` is the reference this replaced (``benchmarks/opencv.py`` times both).
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"geometry: expected a 2D mask, got shape {m.shape}")
    transposed = m.flags.f_contiguous and not m.flags.c_contiguous
    if transposed:
        m = m.T
    u8 = np.ascontiguousarray(m if m.dtype == np.bool_ else m != 0).view(np.uint8)
    x, y, w, h = cv2.boundingRect(u8)
    if w == 0 or h == 0:
        return None
    mom = cv2.moments(u8[y : y + h, x : x + w], binaryImage=True)
    area = mom["m00"]
    cx, cy = x + mom["m10"] / area, y + mom["m01"] / area
    if transposed:
        return MaskGeometry((float(y), float(x), float(y + h), float(x + w)), (cy, cx), int(area))
    return MaskGeometry((float(x), float(y), float(x + w), float(y + h)), (cx, cy), int(area))


def geometry_numpy(mask: np.ndarray) -> MaskGeometry | None:
    """:func:`geometry` in plain NumPy (the reference implementation, kept for tests and the benchmark)."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    vv, uu = np.nonzero(mask)
    return MaskGeometry(
        (float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)),
        (float(uu.mean()), float(vv.mean())),
        int(vv.size),
    )


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box in ``a`` ``(N, 4)`` with every box in ``b`` ``(M, 4)`` (xyxy); ``(N, M)``."""
    a = np.asarray(a, dtype=float).reshape(-1, 4)
    b = np.asarray(b, dtype=float).reshape(-1, 4)
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    union = area_a[:, None] + area_b[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / union, 0.0)


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two boolean masks of the same shape (0 when both are empty)."""
    inter = np.logical_and(a, b).sum()
    union = np.logical_or(a, b).sum()
    return float(inter / union) if union else 0.0


def points_inside(points: np.ndarray, labels: np.ndarray, mask: np.ndarray) -> float:
    """Fraction of the positive points (label 1) that fall inside ``mask`` (0 when there are none)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)[np.asarray(labels).reshape(-1) == 1]
    if pts.size == 0:
        return 0.0
    h, w = mask.shape
    u = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    return float(mask[v, u].mean())


def mask_depth(depth: np.ndarray, mask: np.ndarray) -> float:
    """Median of the positive finite depth values inside ``mask``; NaN when there is none.

    The median (not the mean) keeps the estimate on the object when the mask bleeds onto the background
    at its border.
    """
    vals = depth[mask]
    vals = vals[np.isfinite(vals) & (vals > 0)]
    return float(np.median(vals)) if vals.size else float("nan")
