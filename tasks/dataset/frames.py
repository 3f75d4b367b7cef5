"""Frame operations for pages and models, with OpenCV: resize to a longest side, JPEG encoding.

    small = resize_longest(frame, 448)       # (h, w, 3) uint8 RGB, longer side <= 448, never enlarged
    data = encode_jpeg(small, quality=90)    # JPEG bytes
    url = jpeg_data_url(small)               # "data:image/jpeg;base64,..."

Frames are RGB ``uint8`` arrays as the video decoder returns them (``(H, W, 3)``, or ``(H, W)`` grey).
Downscaling uses ``cv2.INTER_AREA`` (pixel-area averaging: no aliasing when shrinking by large factors);
OpenCV's encoder takes BGR, so colour frames are converted before ``cv2.imencode``. ``benchmarks/opencv.py``
times both against the PIL code they replace.
"""

from __future__ import annotations

import base64

import cv2
import numpy as np


def fit_longest(height: int, width: int, longest: int) -> tuple[int, int]:
    """``(height, width)`` scaled so that the longer side is at most ``longest`` (unchanged if it fits)."""
    if longest < 1:
        raise ValueError(f"longest side must be >= 1 pixel, got {longest}")
    scale = longest / max(height, width)
    if scale >= 1:
        return height, width
    return max(1, round(height * scale)), max(1, round(width * scale))


def _check_frame(image: np.ndarray, what: str) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3))):
        raise ValueError(
            f"{what}: expected an (H, W, 3) RGB or (H, W) grey uint8 frame, got {img.dtype} {img.shape}"
        )
    return img


def resize_longest(image: np.ndarray, longest: int) -> np.ndarray:
    """The frame downscaled (``cv2.INTER_AREA``) so its longer side is at most ``longest``; never enlarged.

    A frame that already fits is returned as it is (not copied).
    """
    img = _check_frame(image, "resize_longest")
    h, w = img.shape[:2]
    nh, nw = fit_longest(h, w, longest)
    if (nh, nw) == (h, w):
        return img
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    return out.reshape(nh, nw, *img.shape[2:])  # cv2 drops a trailing channel axis of 1


def encode_jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    """JPEG bytes of an RGB (or grey) frame (``cv2.imencode``; 4:2:0 chroma, like PIL's default)."""
    img = _check_frame(image, "encode_jpeg")
    if not 1 <= quality <= 100:
        raise ValueError(f"encode_jpeg: quality must be in 1..100, got {quality}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"encode_jpeg: OpenCV could not encode a {img.shape} frame")
    return buf.tobytes()


def jpeg_data_url(image: np.ndarray, quality: int = 90) -> str:
    """A ``data:image/jpeg;base64,...`` URL of the frame (for web pages and vision endpoints)."""
    return "data:image/jpeg;base64," + base64.b64encode(encode_jpeg(image, quality)).decode("ascii")
