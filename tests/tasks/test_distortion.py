"""Lens distortion in the relations stage: undistorted back-projection (OpenCV and fisheye models),
where the coefficients come from (params.yaml, the dataset's camera metadata) and their validation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from tasks.params import Distortion, ParamsError, RelationsParams, TracksParams, load_params, parse_params
from tasks.relations.compute import back_project, camera_calibrations, normalised_rays
from tasks.schemas import read_frame, read_table, write_table
from tests.factories import relations_stage, tracks_stage
from tests.tasks.sim_fixtures import CAMERA, K, scripted_world, write_oracle
from tests.tasks.test_relations import ENTITIES

# A 640x480 camera with a ~90 degree horizontal field of view: a wide-angle wrist or head camera.
K_WIDE = np.array([[320.0, 0.0, 319.5], [0.0, 320.0, 239.5], [0.0, 0.0, 1.0]])
W, H = 640, 480
WIDE_ANGLE = Distortion(model="opencv", coefficients=(-0.28, 0.07, 1e-3, -5e-4, -0.002))


def project(p: np.ndarray, K: np.ndarray, d: Distortion) -> np.ndarray:
    """OpenCV's forward model: ``(N, 3)`` camera-frame points to ``(N, 2)`` distorted pixels."""
    rvec = tvec = np.zeros(3)
    D = np.asarray(d.coefficients, float)
    if d.model == "fisheye":
        uv, _ = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), rvec, tvec, K, D)
    else:
        uv, _ = cv2.projectPoints(p, rvec, tvec, K, D)
    return np.asarray(uv).reshape(-1, 2)


def _monotonic(d: Distortion, r_max: float) -> float:
    """Smallest slope of the radial distortion over ``[0, r_max]`` (normalised radius, or angle for
    fisheye): where it is not positive the model folds over and no undistortion can be unique."""
    c = np.asarray(d.coefficients, float)
    r = np.linspace(0, r_max, 2000)
    if d.model == "fisheye":
        th = r
        rd = th * (1 + c[0] * th**2 + c[1] * th**4 + c[2] * th**6 + c[3] * th**8)
    else:
        k = np.zeros(8)
        k[: c.size] = c
        num = 1 + k[0] * r**2 + k[1] * r**4 + (k[4] if c.size >= 5 else 0) * r**6
        den = 1 + k[5] * r**2 + k[6] * r**4 + k[7] * r**6
        rd = r * num / den
    return float(np.min(np.diff(rd) / np.diff(r)))


@st.composite
def cameras(draw: st.DrawFn) -> Distortion:
    model = draw(st.sampled_from(["opencv4", "opencv5", "opencv8", "fisheye"]))
    f = st.floats
    if model == "fisheye":
        coeffs = [
            draw(f(-0.1, 0.1)),
            draw(f(-0.05, 0.05)),
            draw(f(-0.02, 0.02)),
            draw(f(-0.01, 0.01)),
        ]
        return Distortion(model="fisheye", coefficients=tuple(coeffs))
    coeffs = [draw(f(-0.45, 0.25)), draw(f(-0.2, 0.3)), draw(f(-3e-3, 3e-3)), draw(f(-3e-3, 3e-3))]
    if model != "opencv4":
        coeffs.append(draw(f(-0.1, 0.1)))
    if model == "opencv8":
        coeffs += [draw(f(-0.2, 0.2)), draw(f(-0.1, 0.1)), draw(f(-0.05, 0.05))]
    return Distortion(model="opencv", coefficients=tuple(coeffs))


@settings(max_examples=200, deadline=None)
@given(d=cameras(), seed=st.integers(0, 2**31 - 1))
def test_distorted_camera_back_projection_recovers_points_within_1mm(d: Distortion, seed: int) -> None:
    """Known 3D points projected by OpenCV's own distortion model come back within 1 mm (issue 18)."""
    rng = np.random.default_rng(seed)
    n = 400
    z = rng.uniform(0.2, 2.0, n)
    if d.model == "fisheye":
        K = np.array([[200.0, 0.0, 319.5], [0.0, 200.0, 239.5], [0.0, 0.0, 1.0]])
        th = rng.uniform(0, np.deg2rad(70), n)  # up to 70 degrees off axis
        az = rng.uniform(0, 2 * np.pi, n)
        xn, yn = np.tan(th) * np.cos(az), np.tan(th) * np.sin(az)
    else:
        K = K_WIDE
        xn, yn = rng.uniform(-1.1, 1.1, n), rng.uniform(-0.85, 0.85, n)
    p = np.stack([xn * z, yn * z, z], axis=1)
    uv = project(p, K, d)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    assume(inside.sum() >= 20)
    p, uv = p[inside], uv[inside]
    r_max = (
        float(np.arctan(np.hypot(p[:, 0], p[:, 1]) / p[:, 2]).max())
        if d.model == "fisheye"
        else float((np.hypot(p[:, 0], p[:, 1]) / p[:, 2]).max())
    )
    assume(_monotonic(d, 1.05 * r_max) > 0.2)  # a calibration, not a lens model folding over
    got = back_project(uv[:, 0], uv[:, 1], p[:, 2], K, distortion=d)
    err = np.linalg.norm(got - p, axis=1)
    assert err.max() < 1e-3, f"{d}: worst error {err.max() * 1000:.2f} mm"


def test_the_pinhole_model_is_centimetres_off_at_the_periphery_of_a_wide_lens() -> None:
    """Why it matters: 0.5 m away, near the image border, ignoring distortion misplaces the point by more
    than the near_contact threshold (5 cm) allows for; undistorting brings it to well under 1 mm."""
    uu, vv = np.meshgrid(np.linspace(0, W - 1, 33), np.linspace(0, H - 1, 25))
    u, v = uu.ravel(), vv.ravel()
    rays = normalised_rays(u, v, K_WIDE, WIDE_ANGLE)
    p = rays * 0.5  # depth 0.5 m along every ray
    uv = project(p, K_WIDE, WIDE_ANGLE)
    np.testing.assert_allclose(uv, np.stack([u, v], axis=1), atol=1e-6)  # rays reproject onto the pixels
    pinhole = back_project(u, v, np.full(u.size, 0.5), K_WIDE)
    err = np.linalg.norm(pinhole - p, axis=1)
    periphery = (np.abs(u - 319.5) > 250) | (np.abs(v - 239.5) > 200)
    centre = (np.abs(u - 319.5) < 40) & (np.abs(v - 239.5) < 40)
    assert err[periphery].min() > 0.01 and err.max() > 0.05  # centimetres at the border
    assert err[centre].max() < 0.002  # the centre is nearly pinhole
    assert (
        np.linalg.norm(
            back_project(u, v, np.full(u.size, 0.5), K_WIDE, distortion=WIDE_ANGLE) - p, axis=1
        ).max()
        < 1e-6
    )


def test_pixels_the_lens_model_cannot_reach_are_invalid_not_wrong() -> None:
    """This model's radial distortion peaks at a normalised radius of ~1.0 (< 1.25 at the image corners):
    no ray reaches the corners, so they are NaN; pixels inside the reach are exact."""
    d = Distortion(model="opencv", coefficients=(-0.30, 0.09, 0.0, 0.0, -0.012))
    u, v = np.array([0.0, 639.0, 319.5, 600.0, 330.0]), np.array([0.0, 479.0, 239.5, 240.0, 400.0])
    p = back_project(u, v, np.ones(5), K_WIDE, distortion=d)
    assert np.isnan(p[:2]).all() and np.isfinite(p[2:]).all()
    np.testing.assert_allclose(project(p[2:], K_WIDE, d), np.stack([u[2:], v[2:]], axis=1), atol=1e-6)


def test_no_coefficients_change_nothing_and_invalid_pixels_stay_nan() -> None:
    rng = np.random.default_rng(1)
    u, v, z = rng.uniform(0, W, 50), rng.uniform(0, H, 50), rng.uniform(0.3, 2, 50)
    pin = back_project(u, v, z, K_WIDE)
    assert np.array_equal(back_project(u, v, z, K_WIDE, distortion=Distortion(model="none")), pin)
    zero = Distortion(model="opencv", coefficients=(0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(back_project(u, v, z, K_WIDE, distortion=zero), pin, atol=1e-12)
    for d in (WIDE_ANGLE, Distortion(model="fisheye", coefficients=(0.01, 0, 0, 0))):
        bad = back_project(
            [100.0, np.nan, 100.0, 100.0, np.inf],
            [100.0] * 5,
            [1.0, 1.0, 0.0, -1.0, 1.0],
            K_WIDE,
            distortion=d,
        )
        assert np.isfinite(bad[0]).all() and np.isnan(bad[1:]).all()
        assert back_project([], [], [], K_WIDE, distortion=d).shape == (0, 3)


# -- params.yaml -------------------------------------------------------------------------------------------
def test_distortion_params_are_validated_naming_the_camera_and_the_counts(tmp_path: Path) -> None:
    ok = RelationsParams.model_validate(
        {
            "distortion": {
                "wrist": {"model": "opencv", "coefficients": [0.1, 0.0, 0.0, 0.0]},
                "head": {"model": "fisheye", "coefficients": [0.1, 0.0, 0.0, 0.0]},
            }
        }
    )
    assert ok.distortion is not None and ok.distortion["head"].model == "fisheye"
    for n in (4, 5, 8):
        RelationsParams.model_validate({"distortion": {"w": {"model": "opencv", "coefficients": [0.0] * n}}})
    cases = {
        "opencv_3": (
            {"observation.images.wrist": {"model": "opencv", "coefficients": [0.1, 0.0, 0.0]}},
            r"camera 'observation.images.wrist': model 'opencv' takes 4, 5 or 8 coefficients "
            r"\(k1 k2 p1 p2, then k3, then k4 k5 k6\), got 3",
        ),
        "opencv_6": (
            {"wrist": {"model": "opencv", "coefficients": [0.0] * 6}},
            r"camera 'wrist': model 'opencv' takes 4, 5 or 8 coefficients .* got 6",
        ),
        "fisheye_5": (
            {"head": {"model": "fisheye", "coefficients": [0.0] * 5}},
            r"camera 'head': model 'fisheye' takes 4 coefficients \(k1 k2 k3 k4\), got 5",
        ),
        "none_with_coefficients": (
            {"head": {"model": "none", "coefficients": [0.1]}},
            r"camera 'head': model 'none' takes 0 coefficients",
        ),
        "unknown_model": (
            {"head": {"model": "kannala", "coefficients": [0.0] * 4}},
            r"camera 'head': model: Input should be 'opencv', 'fisheye' or 'none'",
        ),
        "bare_list": (
            {"head": [0.1, 0.0, 0.0, 0.0]},
            r"camera 'head': expected \{model: opencv\|fisheye\|none",
        ),
        "not_finite": (
            {"head": {"model": "opencv", "coefficients": [".nan", 0, 0, 0]}},
            r"camera 'head': distortion coefficients must be finite",
        ),
        "not_a_mapping": ([0.1, 0.0], r"relations.distortion: .*expected a mapping camera ->"),
    }
    for name, (value, message) in cases.items():
        path = tmp_path / f"{name}.yaml"
        body = json.dumps({"relations": {"distortion": value}}).replace('".nan"', ".nan")
        path.write_text(body)  # JSON is YAML; .nan is YAML's NaN
        with pytest.raises(ParamsError, match=message):
            load_params(path)
    assert parse_params({}).relations.distortion is None  # the default: every camera pinhole


# -- where the coefficients come from ---------------------------------------------------------------------
def test_distortion_from_cameras_json_info_json_and_params(tmp_path: Path) -> None:
    coeffs = [-0.3, 0.09, 0.001, -0.0005, -0.012]
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "cameras.json").write_text(
        json.dumps(
            {
                "wrist": {"K": K_WIDE.tolist(), "distortion": {"model": "opencv", "coefficients": coeffs}},
                "head": {"fx": 200, "fy": 200, "cx": 319.5, "cy": 239.5},
            }
        )
    )
    cams = ["observation.images.head", "observation.images.wrist"]
    cal = camera_calibrations(tmp_path, cams, RelationsParams(source="camera"))
    assert cal["observation.images.head"].distortion is None
    assert cal["observation.images.wrist"].distortion == Distortion(
        model="opencv", coefficients=tuple(coeffs)
    )
    assert cal["observation.images.wrist"].describe() == {
        "model": "opencv",
        "coefficients": coeffs,
        "source": f"{tmp_path / 'meta' / 'cameras.json'}:wrist.distortion",
    }
    assert cal["observation.images.head"].describe() == {"model": "none", "source": None}
    # params.yaml overrides per camera (short or full key) and can switch a calibration off
    fish = Distortion(model="fisheye", coefficients=(0.02, 0.0, 0.0, 0.0))
    p = RelationsParams(
        source="camera", distortion={"head": fish, "observation.images.wrist": Distortion(model="none")}
    )
    cal = camera_calibrations(tmp_path, cams, p)
    assert cal["observation.images.head"].describe()["model"] == "fisheye"
    assert cal["observation.images.head"].distortion_source == "params.yaml relations.distortion"
    assert cal["observation.images.wrist"].describe() == {
        "model": "none",
        "source": "params.yaml relations.distortion",
    }
    # explicit intrinsics do not take the dataset's coefficients (they belong to its own calibration)
    p = RelationsParams.model_validate({"source": "camera", "intrinsics": K_WIDE.tolist()})
    assert all(c.distortion is None for c in camera_calibrations(tmp_path, cams, p).values())
    # a key naming no tracked camera, or two keys for one camera, is an error
    with pytest.raises(
        ValueError, match=r"relations.distortion: camera\(s\) \['wirst'\] match none of the tracked"
    ):
        camera_calibrations(tmp_path, cams, RelationsParams(distortion={"wirst": fish}))
    with pytest.raises(
        ValueError, match=r"keys \['wrist', 'cam.wrist'\] all name camera 'observation.images.wrist'"
    ):
        camera_calibrations(tmp_path, cams, RelationsParams(distortion={"wrist": fish, "cam.wrist": fish}))
    # a bad dataset entry names the file, the camera and what was expected
    (tmp_path / "meta" / "cameras.json").write_text(
        json.dumps(
            {"wrist": {"K": K_WIDE.tolist(), "distortion": {"model": "fisheye", "coefficients": coeffs}}}
        )
    )
    with pytest.raises(
        ValueError, match=r"cameras.json:wrist.distortion: model 'fisheye' takes 4 coefficients"
    ):
        camera_calibrations(tmp_path, ["wrist"], RelationsParams())
    (tmp_path / "meta" / "cameras.json").write_text(
        json.dumps({"wrist": {"K": K_WIDE.tolist(), "distortion": coeffs}})
    )
    with pytest.raises(
        ValueError, match=r"cameras.json:wrist.distortion: expected \{model: opencv\|fisheye\|none"
    ):
        camera_calibrations(tmp_path, ["wrist"], RelationsParams())
    # meta/info.json: a feature's info calibration with video.distortion
    (tmp_path / "meta" / "cameras.json").unlink()
    (tmp_path / "meta" / "info.json").write_text(
        json.dumps(
            {
                "features": {
                    "observation.images.wrist": {
                        "dtype": "video",
                        "shape": [480, 640, 3],
                        "names": ["height", "width", "channel"],
                        "info": {
                            "video.fx": 320.0,
                            "video.fy": 320.0,
                            "video.cx": 319.5,
                            "video.cy": 239.5,
                            "video.distortion": {"model": "fisheye", "coefficients": coeffs[:4]},
                        },
                    }
                }
            }
        )
    )
    wrist = camera_calibrations(tmp_path, ["observation.images.wrist"], RelationsParams())[
        "observation.images.wrist"
    ]
    np.testing.assert_allclose(wrist.K, K_WIDE)
    assert wrist.distortion == Distortion(model="fisheye", coefficients=tuple(coeffs[:4]))


# -- the stage, end to end ---------------------------------------------------------------------------------
def _distorted_dataset(root: Path, d: Distortion, length: int = 60) -> dict[str, np.ndarray]:
    """The scripted sim scene seen through a distorting lens: oracle pixels from ``cv2.projectPoints`` and
    the coefficients next to ``K`` in ``sim/cameras.json``."""
    world = write_oracle(root, length=length)
    path = root / "sim" / "oracle.parquet"
    cols = read_table(path, "oracle").to_pydict()
    pix = {e: project(p, K, d) for e, p in scripted_world(length).items()}
    for i, cam in enumerate(cols["camera"]):
        if cam != CAMERA or cols["centroid_u"][i] is None:
            continue
        u, v = pix[cols["entity"][i]][cols["frame_index"][i]]
        cols["centroid_u"][i], cols["centroid_v"][i] = float(u), float(v)
    write_table(pa.table(cols), path, "oracle")
    entry = {"K": K.tolist(), "width": 320, "height": 240, "distortion": d.model_dump(mode="json")}
    (root / "sim" / "cameras.json").write_text(json.dumps({"cameras": {CAMERA: entry}}))
    return world


def test_relations_stage_undistorts_with_the_dataset_calibration(tmp_path: Path) -> None:
    d = Distortion(model="opencv", coefficients=(-0.3, 0.1, 1e-3, -1e-3, -0.02))
    world = _distorted_dataset(tmp_path / "ds", d)
    tracks_stage(tmp_path / "ds", tmp_path / "tracks", TracksParams(entities=ENTITIES))
    expected = np.linalg.norm(world["right_gripper"] - world["cube"], axis=1)

    def cube_distances(out: str, params: RelationsParams) -> tuple[np.ndarray, dict]:
        man = relations_stage(tmp_path / "ds", tmp_path / "tracks", tmp_path / out, params)
        rel = read_frame(tmp_path / out / "relations.parquet", "relations")
        d_ = rel.filter(pl.col("object") == "cube").sort("frame_index")["distance"].to_numpy()
        return d_, man.backend["distortion"]

    got, record = cube_distances("rel", RelationsParams(source="camera"))
    assert np.abs(got - expected).max() < 1e-3  # within 1 mm (pixels are float32 in the tracks table)
    assert record == {
        CAMERA: {
            "model": "opencv",
            "coefficients": list(d.coefficients),
            "source": f"{tmp_path / 'ds' / 'sim' / 'cameras.json'}:{CAMERA}.distortion",
        }
    }
    # switching the calibration off in params.yaml: the pinhole answer is off by millimetres to centimetres
    none = {"top": Distortion(model="none")}
    off, record = cube_distances("rel_off", RelationsParams(source="camera", distortion=none))
    assert np.abs(off - expected).max() > 0.008  # 8 mm off; the 56 degree lens is mild at its border
    assert record == {CAMERA: {"model": "none", "source": "params.yaml relations.distortion"}}
    # the same coefficients from params.yaml with explicit intrinsics give the dataset's answer
    p = RelationsParams.model_validate(
        {"source": "camera", "intrinsics": K.tolist(), "distortion": {CAMERA: d.model_dump()}}
    )
    same, record = cube_distances("rel_params", p)
    np.testing.assert_allclose(same, got, atol=1e-12)
    assert record[CAMERA]["source"] == "params.yaml relations.distortion"


def test_the_simulator_camera_stays_pinhole(tmp_path: Path) -> None:
    """The sim's cameras.json has no coefficients: the stage is exactly the pinhole one, recorded as such."""
    write_oracle(tmp_path / "ds", length=20)
    tracks_stage(tmp_path / "ds", tmp_path / "tracks", TracksParams(entities=ENTITIES))
    man = relations_stage(
        tmp_path / "ds", tmp_path / "tracks", tmp_path / "rel", RelationsParams(source="camera")
    )
    assert man.backend["distortion"] == {CAMERA: {"model": "none", "source": None}}
    world = relations_stage(tmp_path / "ds", None, tmp_path / "w", RelationsParams(source="world"))
    assert "distortion" not in world.backend
