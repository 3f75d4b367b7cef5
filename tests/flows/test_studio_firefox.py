"""The label studio in Firefox (Debian's ``firefox-esr``, driven over Marionette): the same page works there.

A shorter path than the Chromium test: the overview draws its rows, an episode shows its camera frame and
timeline, keys label it, and the page saves it as the seed.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

from tasks.propagate.seeds import read_seed_labels
from tests.flows.studio_support import (
    FIREFOX,
    copy_dataset,
    firefox,
    g1_source,
    running_studio,
    wait_for,
    write_project,
)

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not Path(FIREFOX).is_file() or importlib.util.find_spec("marionette_driver") is None,
        reason="needs Debian's firefox-esr and marionette-driver (.ci/run installs them)",
    ),
]


def js(m: Any, script: str) -> Any:
    return m.execute_script(script, sandbox=None)


def test_studio_in_firefox(tmp_path: Path) -> None:
    ds = copy_dataset(g1_source(), tmp_path / "g1_pick_bottle", {1})
    project = write_project(tmp_path / "project")
    with running_studio(ds, project) as server, firefox() as m:
        m.navigate(server.page_url())
        wait_for(
            lambda: js(m, "return document.querySelectorAll('.ov-row').length") > 5, what="overview rows"
        )
        assert js(m, "return window.__studioStats.firstRender") > 0
        m.navigate(server.page_url("#/episode/1"))
        wait_for(
            lambda: js(m, "return !!(window.__studio.state.ep && window.__studio.editRow())"), what="episode"
        )
        # the camera canvas shows a real frame (not the empty dark background)
        lit = "var c = document.querySelector('.cam canvas'); var d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; var s = 0; for (var i = 0; i < d.length; i += 400) s += d[i]; return s / (d.length / 400);"
        wait_for(lambda: js(m, lit) > 60, what="a decoded camera frame on the canvas")
        body = m.find_element("tag name", "body")
        js(m, "window.__studio.seekTo(100)")
        body.send_keys("p")
        js(m, "window.__studio.seekTo(200)")
        body.send_keys("c")
        assert js(m, "return window.__studio.segments()") == [
            {"start": 0, "end": 100, "label": "casual"},
            {"start": 100, "end": 200, "label": "precision"},
            {"start": 200, "end": 393, "label": "casual"},
        ]
        m.find_element("id", "btn-save-seed").click()
        wait_for(lambda: "saved as the seed" in m.find_element("id", "save-msg").text, what="saved")
        seed = read_seed_labels(server.studio.paths.seed_dir, server.studio.lengths)
        assert [(s.start, s.end, s.label) for s in seed[1]] == [
            (0, 100, "casual"),
            (100, 200, "precision"),
            (200, 393, "casual"),
        ]
