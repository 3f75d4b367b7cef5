"""The studio's compiled strip: contact frames (``compile.contact_factor``) read from what compile wrote
(``replicas.parquet`` + ``compile.json``), drawn as a third shade with a legend, in a real headless
Chromium. The screenshot is left in the test's folder (``ESPADA_SHOTS=DIR`` keeps it elsewhere)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from flows.studio.sources import COMPILED_CONTACT, StudioPaths, load_compiled
from tasks.params import CompileParams
from tasks.schemas import write_table
from tests.factories import frame_labels, make_v3_dataset, params_with, run
from tests.flows.studio_support import CHROMEDRIVER, CHROMIUM, chromium, js_errors, leave_page, wait_for
from tests.tasks.test_compile_targets import LENGTHS, _write_oracle


def _project(tmp: Path, contact: int | None) -> tuple[Path, Path]:
    """A state dataset (precision [20, 40) in both episodes, the right gripper moving 2 cm/frame until
    frame 35), its propagated labels, and the compile stage run into the project's pipeline folder."""
    ds = make_v3_dataset(tmp / "raw", lengths=LENGTHS, dim=4, env_state=True)
    _write_oracle(ds)
    project = tmp / "project"
    project.mkdir()
    (project / ".git").mkdir()
    paths = StudioPaths.make(ds, project=project)
    prop = paths.pipeline("propagate")
    prop.mkdir(parents=True)
    write_table(frame_labels(LENGTHS, precision=(20, 40)), prop / "frame_labels.parquet", "frame_labels")
    cp = CompileParams(chunk_size=10, contact_factor=contact, contact_distance=0.05, contact_window=0)
    run("compile", paths.pipeline("compile"), params_with(compile=cp), None, dataset=ds, labels=prop)
    return ds, project


def _codes(runs: list[int], n: int) -> np.ndarray:
    out = np.full(n, -1)
    for i in range(0, len(runs), 3):
        out[runs[i] : runs[i + 1]] = runs[i + 2]
    return out


def test_compiled_contact_frames_are_read_from_replicas(tmp_path: Path) -> None:
    ds, project = _project(tmp_path, contact=1)
    got = load_compiled(StudioPaths.make(ds, project=project).pipeline("compile"))
    assert got is not None and got.factors == {"casual": 4, "precision": 2, "contact": 1}
    for ep, n in enumerate(LENGTHS):
        codes = _codes(got.runs[ep], n)
        assert (codes[:20] == 0).all() and (codes[40:] == 0).all()  # every source frame is in a replica
        # the right gripper has < 5 cm of path left from frame 33 (it stops at 35): contact to the run's end
        assert (codes[33:40] == COMPILED_CONTACT).all(), codes[20:40]
        # before that the precision run stays precision, but for the gripper events (window 0) compile
        # also refined: whatever compile wrote, the strip shows (factor 1 inside precision is contact)
        assert set(codes[20:33].tolist()) <= {1, COMPILED_CONTACT} and 1 in codes[20:33]
    # Without contact refinement: casual and precision only; without a compile output: nothing.
    plain_ds, plain_project = _project(tmp_path / "plain", contact=None)
    plain = load_compiled(StudioPaths.make(plain_ds, project=plain_project).pipeline("compile"))
    assert plain is not None and "contact" not in plain.factors
    assert COMPILED_CONTACT not in _codes(plain.runs[0], LENGTHS[0])
    assert load_compiled(tmp_path / "nowhere") is None


@pytest.mark.slow
@pytest.mark.skipif(
    not (Path(CHROMIUM).is_file() and Path(CHROMEDRIVER).is_file()),
    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)",
)
def test_the_timeline_draws_contact_frames_as_a_third_shade(tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    from tests.flows.studio_support import running_studio

    ds, project = _project(tmp_path, contact=1)
    shots = Path(os.environ.get("ESPADA_SHOTS", tmp_path / "shots"))
    shots.mkdir(parents=True, exist_ok=True)
    with chromium() as d, running_studio(ds, project) as server:
        d.get(server.page_url("#/episode/0"))
        wait_for(lambda: d.execute_script("return window.__studio.editRow() !== undefined"), what="timeline")
        ep: dict[str, Any] = d.execute_script("return window.__studio.state.ep")
        assert ep["compiled_factors"] == {"casual": 4, "precision": 2, "contact": 1}
        rows = d.execute_script(
            "return window.__studio.state.tlLayout.rows.map(function (r) { return r.name; })"
        )
        assert "compiled" in rows and rows.index("compiled") == rows.index("propagated") + 1
        legend = d.find_element(By.ID, "tl-legend")
        assert legend.is_displayed()
        assert "contact: kept at factor 1 inside precision" in legend.text and "precision 2" in legend.text
        # The pixel colours of the compiled strip: casual, precision and the contact shade all drawn.
        colours = d.execute_script(
            """
            var L = window.__studio.state.tlLayout, r = L.rows.filter(function (r) { return r.name === "compiled"; })[0];
            var cv = document.getElementById("timeline"), ctx = cv.getContext("2d"), dpr = window.devicePixelRatio || 1;
            var y = Math.round((r.y + r.h / 2) * dpr), img = ctx.getImageData(0, y, cv.width, 1).data, seen = {};
            for (var i = 0; i < img.length; i += 4) seen[img[i] + "," + img[i + 1] + "," + img[i + 2]] = 1;
            return Object.keys(seen);
            """
        )
        assert {"158,202,225", "230,85,13", "103,0,13"} <= set(colours), colours
        d.save_screenshot(str(shots / "episode-contact.png"))
        assert not [e for e in js_errors(d) if "favicon" not in e]
        assert not leave_page(d)
    assert (shots / "episode-contact.png").stat().st_size > 10_000
