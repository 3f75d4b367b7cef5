"""OpenCV against the code it replaced: mask geometry, frame resizing, JPEG encoding (issue 18).

    .venv/bin/python benchmarks/opencv.py                # full run (about a minute)
    .venv/bin/python benchmarks/opencv.py --quick        # a few seconds
    .venv/bin/python benchmarks/opencv.py --threads 1    # OpenCV on one thread (PIL and NumPy use one)

The figures are printed and written to ``benchmarks/results/opencv/results.json`` (``--out``): per row the
section, the old and new median seconds per item and their ratio.

Each pair runs on the same inputs in the same process, repeats interleaved round-robin so that load from
other processes hits both alike; the figure is the median time per item and the ratio old / new (> 1:
OpenCV is faster). Outputs are checked to agree before anything is timed.

* mask geometry (bbox, centroid, area) on 480x640 tracker-like masks decoded from COCO RLE (ellipses and
  polygons from 0.1 % to 30 % of the frame, some with holes or touching the border): ``cv2.moments`` +
  ``cv2.boundingRect`` (``tasks.tracks.masks.geometry``) vs the NumPy code it replaced
  (``geometry_numpy``). RLE decoding is shared by both and timed on its own.
* resize to the VLM's longest side (``seed_labels.vlm.image_size``, 448 by default; also 224) of real
  480x640 G1 head-camera frames: ``cv2.resize`` with ``INTER_AREA`` (``tasks.dataset.frames``) vs PIL's
  bicubic (the former ``seed_labels.vlm._resize``); mean absolute difference between the two pictures.
* JPEG quality 90 of the resized frames: ``cv2.imencode`` (with the RGB -> BGR conversion it needs) vs
  ``PIL.Image.save``, both from the arrays the decoder and the resize give, and PIL from an image it
  already holds (what the old pipeline had after its PIL resize); sizes in bytes.
* the VLM's whole per-frame path, array -> resized JPEG data URL, old (PIL) vs new (OpenCV).
* back-projection with lens distortion (``relations``: undistortion, reprojection check, Newton) vs
  the pinhole, for one episode's centroids (400 frames x 3 entities).
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tasks.dataset.frames import fit_longest, jpeg_data_url, resize_longest  # noqa: E402
from tasks.dataset.reader import DatasetReader  # noqa: E402
from tasks.params import Distortion  # noqa: E402
from tasks.relations.compute import back_project  # noqa: E402
from tasks.tracks.masks import decode_rle, encode_rle, geometry, geometry_numpy  # noqa: E402
from tasks.video import evenly_spaced, sample_frames  # noqa: E402

G1 = ROOT.parent / "shared" / "datasets" / "g1_pick_bottle"
H, W = 480, 640


# -- what OpenCV replaced ----------------------------------------------------------------------------------
def pil_resize(img: np.ndarray, longest: int) -> Image.Image:
    """The former ``seed_labels.vlm._resize``."""
    im = Image.fromarray(img)
    scale = longest / max(im.size)
    if scale < 1:
        im = im.resize(
            (max(1, round(im.width * scale)), max(1, round(im.height * scale))), Image.Resampling.BICUBIC
        )
    return im


def pil_jpeg(im: Image.Image, quality: int = 90) -> bytes:
    """The former ``seed_labels.vlm._jpeg_data_url`` without its base64 step."""
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def cv_jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def pil_data_url(img: np.ndarray, longest: int) -> str:
    return "data:image/jpeg;base64," + base64.b64encode(pil_jpeg(pil_resize(img, longest))).decode("ascii")


def cv_data_url(img: np.ndarray, longest: int) -> str:
    return jpeg_data_url(resize_longest(img, longest), quality=90)


# -- inputs ------------------------------------------------------------------------------------------------
def tracker_masks(n: int, seed: int) -> list[str]:
    """COCO RLE strings of ``n`` 480x640 masks shaped like tracked objects and grippers."""
    rng = np.random.default_rng(seed)
    out = []
    fractions = np.exp(rng.uniform(np.log(0.001), np.log(0.30), n))  # 0.1 % .. 30 % of the frame
    for frac in fractions:
        m = np.zeros((H, W), np.uint8)
        area = frac * H * W
        c = (int(rng.integers(0, W)), int(rng.integers(0, H)))  # may sit at the border (clipped)
        if rng.random() < 0.5:
            ratio = rng.uniform(0.3, 1.0)
            a = np.sqrt(area / (np.pi * ratio))
            cv2.ellipse(m, c, (int(a), max(1, int(a * ratio))), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            r = np.sqrt(area / np.pi)
            ang = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(5, 12))))
            rad = r * rng.uniform(0.6, 1.4, ang.size)
            pts = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang)], axis=1).astype(np.int32)
            cv2.fillPoly(m, [pts], 1)
        if rng.random() < 0.3:  # a hole (the object's hole, or the gripper's gap)
            cv2.circle(m, c, max(1, int(0.2 * np.sqrt(area))), 0, -1)
        if not m.any():
            m[min(c[1], H - 1), min(c[0], W - 1)] = 1
        out.append(encode_rle(m.astype(bool)))
    return out


def g1_frames(n: int) -> list[np.ndarray]:
    """``n`` evenly spaced frames of G1 episode 1's head camera, as the VLM samples them."""
    reader = DatasetReader(G1)
    cam = "observation.images.cam_high"
    length = reader.episode(1).length
    frames = sample_frames(reader.video(1, cam), reader.info.fps, length, evenly_spaced(length, n))
    return [frames[k] for k in sorted(frames)]


# -- timing ------------------------------------------------------------------------------------------------
def race(fns: dict[str, Callable[[], Any]], repeats: int, items: int) -> dict[str, float]:
    """Median seconds per item of each function, repeats interleaved round-robin after one warm-up."""
    for f in fns.values():
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            times[k].append((time.perf_counter() - t) / items)
    return {k: statistics.median(v) for k, v in times.items()}


ROWS: list[dict[str, Any]] = []
SECTION = {"title": "", "old": "", "new": ""}


def row(name: str, old: float, new: float, unit: str = "ms", note: str = "") -> None:
    scale = 1e3 if unit == "ms" else 1e6
    print(f"  {name:<46} {old * scale:9.3f} {new * scale:9.3f} {unit:<3} {old / new:6.2f}x  {note}")
    ROWS.append(
        {
            "section": SECTION["title"],
            "row": name.strip(),
            "old": SECTION["old"],
            "new": SECTION["new"],
            "old_seconds": old,
            "new_seconds": new,
            "old_over_new": round(old / new, 3),
            "note": note,
        }
    )


def header(title: str, old: str, new: str) -> None:
    SECTION.update(title=title, old=old, new=new)
    print(f"\n{title}")
    print(f"  {'':<46} {old:>9} {new:>9}     {'old/new':>7}")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer masks, frames and repeats")
    ap.add_argument("--threads", type=int, default=None, help="cv2.setNumThreads (default: OpenCV's own)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "opencv" / "results.json")
    args = ap.parse_args(argv)
    if args.threads is not None:
        cv2.setNumThreads(args.threads)
    n_masks, n_frames, repeats = (100, 4, 5) if args.quick else (400, 10, 15)
    print(
        f"OpenCV {cv2.__version__} ({cv2.getNumThreads()} threads), NumPy {np.__version__}, "
        f"Pillow {Image.__version__}; median per item over {repeats} interleaved repeats"
    )

    # -- mask geometry
    rles = tracker_masks(n_masks, args.seed)
    t = time.perf_counter()
    decoded = [decode_rle(r) for r in rles]
    decode_s = (time.perf_counter() - t) / n_masks
    for m in decoded:
        a, b = geometry_numpy(m), geometry(m)
        assert a is not None and b is not None and a.bbox == b.bbox and a.area == b.area
        assert np.allclose(a.centroid, b.centroid, atol=1e-9)
    areas = np.array([int(m.sum()) for m in decoded]) / (H * W)
    header(
        f"mask geometry, {n_masks} RLE-decoded 480x640 masks "
        f"(area {100 * areas.min():.2f}-{100 * areas.max():.1f} %, median {100 * np.median(areas):.1f} %)",
        "numpy",
        "opencv",
    )
    tm = race(
        {
            "numpy": lambda: [geometry_numpy(m) for m in decoded],
            "opencv": lambda: [geometry(m) for m in decoded],
        },
        repeats,
        n_masks,
    )
    row("bbox + centroid + area per mask", tm["numpy"], tm["opencv"], "us")
    c_order = [np.ascontiguousarray(m) for m in decoded]  # SAM2's masks, as the tracker gets them
    tc = race(
        {
            "numpy": lambda: [geometry_numpy(m) for m in c_order],
            "opencv": lambda: [geometry(m) for m in c_order],
        },
        repeats,
        n_masks,
    )
    row("  the same masks C-ordered (the tracker's)", tc["numpy"], tc["opencv"], "us")
    small = [m for m, a in zip(decoded, areas, strict=True) if a < 0.01]
    large = [m for m, a in zip(decoded, areas, strict=True) if a >= 0.05]
    for name, group in (("  masks < 1 % of the frame", small), ("  masks >= 5 % of the frame", large)):
        if group:
            tg = race(
                {
                    "numpy": lambda g=group: [geometry_numpy(m) for m in g],
                    "opencv": lambda g=group: [geometry(m) for m in g],
                },
                repeats,
                len(group),
            )
            row(f"{name} ({len(group)})", tg["numpy"], tg["opencv"], "us")
    print(f"  (decoding the RLE, shared by both: {decode_s * 1e6:.0f} us per mask)")

    # -- resize and JPEG on real frames
    frames = g1_frames(n_frames)
    print(f"\nframes: {len(frames)} of G1 episode 1, observation.images.cam_high, {frames[0].shape}")
    for longest in (448, 224):
        pil = [np.asarray(pil_resize(f, longest)) for f in frames]
        ours = [resize_longest(f, longest) for f in frames]
        assert all(
            a.shape == b.shape == (*fit_longest(H, W, longest), 3) for a, b in zip(pil, ours, strict=True)
        )
        diff = float(np.mean([np.abs(a.astype(int) - b).mean() for a, b in zip(pil, ours, strict=True)]))
        header(f"resize 480x640 -> longest side {longest}", "PIL bicub", "cv2 area")
        tr = race(
            {
                "pil": lambda s=longest: [pil_resize(f, s) for f in frames],
                "cv": lambda s=longest: [resize_longest(f, s) for f in frames],
            },
            repeats,
            len(frames),
        )
        row("per frame", tr["pil"], tr["cv"], note=f"mean |PIL - cv2| = {diff:.2f} grey levels")

    resized = [resize_longest(f, 448) for f in frames]
    held = [Image.fromarray(r) for r in resized]
    size_pil = np.mean([len(pil_jpeg(im)) for im in held])
    size_cv = np.mean([len(cv_jpeg(r)) for r in resized])
    header("JPEG quality 90 of 336x448 frames", "PIL", "cv2")
    tj = race(
        {
            "pil_array": lambda: [pil_jpeg(Image.fromarray(r)) for r in resized],
            "pil_held": lambda: [pil_jpeg(im) for im in held],
            "cv": lambda: [cv_jpeg(r) for r in resized],
        },
        repeats,
        len(resized),
    )
    row("from an array (PIL: Image.fromarray + save)", tj["pil_array"], tj["cv"])
    row("PIL from an Image it already holds", tj["pil_held"], tj["cv"])
    print(f"  (bytes per frame: PIL {size_pil:.0f}, cv2 {size_cv:.0f})")
    full = [f.copy() for f in frames]
    tf = race(
        {
            "pil": lambda: [pil_data_url(f, 448) for f in full],
            "cv": lambda: [cv_data_url(f, 448) for f in full],
        },
        repeats,
        len(full),
    )
    header("VLM frame: 480x640 array -> 448 JPEG data URL", "PIL", "OpenCV")
    row("per frame (resize + JPEG + base64)", tf["pil"], tf["cv"])

    # -- distortion overhead in the relations stage
    rng = np.random.default_rng(args.seed)
    K = np.array([[320.0, 0.0, 319.5], [0.0, 320.0, 239.5], [0.0, 0.0, 1.0]])
    d = Distortion(model="opencv", coefficients=(-0.28, 0.07, 1e-3, -5e-4, -0.002))
    n = 400 * 3
    u, v, z = rng.uniform(0, W - 1, n), rng.uniform(0, H - 1, n), rng.uniform(0.3, 2.0, n)
    assert np.isfinite(back_project(u, v, z, K, distortion=d)).all()
    tb = race(
        {
            "pinhole": lambda: back_project(u, v, z, K),
            "opencv": lambda: back_project(u, v, z, K, distortion=d),
        },
        repeats,
        1,
    )
    header(f"back-projection of one episode's {n} centroids", "pinhole", "distorted")
    row(
        "per episode and camera",
        tb["pinhole"],
        tb["opencv"],
        note="(a cost, not a speed-up: < 1 is expected)",
    )
    doc = {
        "command": "benchmarks/opencv.py"
        + (" --quick" if args.quick else "")
        + (f" --threads {args.threads}" if args.threads is not None else ""),
        "versions": {"opencv": cv2.__version__, "numpy": np.__version__, "pillow": Image.__version__},
        "opencv_threads": cv2.getNumThreads(),
        "repeats": repeats,
        "masks": n_masks,
        "frames": len(frames),
        "rows": ROWS,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n")
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
