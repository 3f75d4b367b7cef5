"""OpenCV frame operations: mask geometry (``cv2.moments`` / ``cv2.boundingRect``) against the NumPy
reference, resizing to a longest side and JPEG encoding for the VLM and pages."""

from __future__ import annotations

import base64
import io

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from tasks.dataset.frames import encode_jpeg, fit_longest, jpeg_data_url, resize_longest
from tasks.tracks.masks import decode_rle, encode_rle, geometry, geometry_numpy


# -- mask geometry ----------------------------------------------------------------------------------------
@st.composite
def masks(draw: st.DrawFn) -> np.ndarray:
    """Blobs like a tracker's: filled ellipses and polygons (some touching the border), holes, specks."""
    h, w = draw(st.integers(1, 120)), draw(st.integers(1, 160))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    m = np.zeros((h, w), np.uint8)
    for _ in range(draw(st.integers(0, 4))):
        kind = rng.integers(3)
        if kind == 0:
            c = (int(rng.integers(-10, w + 10)), int(rng.integers(-10, h + 10)))
            axes = (int(rng.integers(0, w)), int(rng.integers(0, h)))
            cv2.ellipse(m, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        elif kind == 1:
            pts = rng.integers([-5, -5], [w + 5, h + 5], size=(int(rng.integers(3, 8)), 2)).astype(np.int32)
            cv2.fillPoly(m, [pts], 1)
        else:
            m[rng.random((h, w)) < rng.uniform(0, 0.05)] = 1
        if rng.random() < 0.3:  # a hole
            cv2.circle(m, (int(rng.integers(w)), int(rng.integers(h))), int(rng.integers(1, 10)), 0, -1)
    return m.astype(bool)


@settings(max_examples=300, deadline=None)
@given(m=masks())
def test_opencv_mask_geometry_equals_the_numpy_reference(m: np.ndarray) -> None:
    ref, got = geometry_numpy(m), geometry(m)
    if ref is None:
        assert got is None and not m.any()
        return
    assert got is not None
    assert got.area == ref.area == int(m.sum())
    assert got.bbox == ref.bbox
    assert got.centroid == pytest.approx(ref.centroid, abs=1e-9)
    # the same through COCO RLE (how the tracks table stores masks), and for other layouts and dtypes
    assert geometry(decode_rle(encode_rle(m))) == got
    assert geometry(np.asfortranarray(m)) == got
    assert geometry(np.pad(m, 2)[2:-2, 2:-2]) == got  # a strided view, neither C- nor F-ordered
    assert geometry(m.astype(np.float32) * 0.5) == got


def test_mask_geometry_known_answers_and_bad_input() -> None:
    m = np.zeros((480, 640), bool)
    m[100:110, 600:640] = True  # touches the right border
    m[300, 5] = True  # one speck
    g = geometry(m)
    assert g is not None and g.bbox == (5.0, 100.0, 640.0, 301.0) and g.area == 401
    assert g.centroid == pytest.approx(((619.5 * 400 + 5) / 401, (104.5 * 400 + 300) / 401))
    assert geometry(np.zeros((480, 640), bool)) is None
    with pytest.raises(ValueError, match=r"geometry: expected a 2D mask, got shape \(2, 4, 4\)"):
        geometry(np.ones((2, 4, 4), bool))


# -- resizing and JPEG -------------------------------------------------------------------------------------
def _frame(h: int = 480, w: int = 640) -> np.ndarray:
    """A smooth colour frame with a sharp-edged square (something to alias and to compress)."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 255 // max(w - 1, 1), yy * 255 // max(h - 1, 1), (xx + yy) % 256], axis=-1)
    img[h // 4 : h // 2, w // 4 : w // 2] = (250, 20, 20)
    return img.astype(np.uint8)


def test_fit_longest_and_resize_keep_aspect_and_never_enlarge() -> None:
    assert fit_longest(480, 640, 448) == (336, 448)
    assert fit_longest(640, 480, 448) == (448, 336)
    assert fit_longest(480, 640, 640) == (480, 640) and fit_longest(10, 10, 448) == (10, 10)
    assert fit_longest(1, 1000, 10) == (1, 10)  # never a zero side
    with pytest.raises(ValueError, match="longest side must be >= 1"):
        fit_longest(480, 640, 0)
    img = _frame()
    small = resize_longest(img, 448)
    assert small.shape == (336, 448, 3) and small.dtype == np.uint8
    assert resize_longest(img, 1000) is img  # fits already: returned as it is
    # area averaging: the same picture as PIL's antialiased bicubic, to within a few grey levels
    pil = np.asarray(Image.fromarray(img).resize((448, 336), Image.Resampling.BICUBIC))
    assert np.abs(small.astype(int) - pil).mean() < 2.0
    # colours survive (RGB in, RGB out) and grey / single-channel frames keep their shape
    assert tuple(small[336 * 3 // 8, 448 * 3 // 8]) == (250, 20, 20)
    assert resize_longest(img[..., 0], 320).shape == (240, 320)
    assert resize_longest(img[..., :1], 320).shape == (240, 320, 1)
    with pytest.raises(ValueError, match=r"resize_longest: expected an \(H, W, 3\) RGB .* got float64"):
        resize_longest(img.astype(float), 100)


def test_jpeg_is_rgb_decodable_and_matches_pil() -> None:
    img = _frame(336, 448)
    data = encode_jpeg(img, quality=90)
    back = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))  # decoded by another library
    assert back.shape == img.shape
    assert np.abs(back.astype(int) - img).mean() < 3.0  # colour order kept (a BGR swap is ~100 off)
    assert tuple(back[336 * 3 // 8, 448 * 3 // 8]) == pytest.approx((250, 20, 20), abs=6)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    assert abs(len(data) - len(buf.getvalue())) < 0.05 * len(buf.getvalue())  # same quality, same size
    assert len(encode_jpeg(img, quality=30)) < len(data)
    url = jpeg_data_url(img)
    assert url.startswith("data:image/jpeg;base64,") and base64.b64decode(url.split(",", 1)[1]) == data
    grey = encode_jpeg(img[..., 1])
    assert np.asarray(Image.open(io.BytesIO(grey))).shape == (336, 448)
    with pytest.raises(ValueError, match=r"quality must be in 1\.\.100"):
        encode_jpeg(img, quality=0)
