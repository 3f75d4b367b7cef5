"""The studio shows the propagated labels' per-frame confidence and suggests the next seed by it.

On a copy of the repository's G1 subset: a person's seed (episode 1's hand labels) is propagated by the
propagate stage into the studio's ``labels/propagated``; the studio's next-seed suggestion is then the
episode with the lowest mean confidence, computed here independently from ``frame_labels.parquet``; with
the confidence column gone (an older table) or with labels of other seeds it falls back to the highest
alignment cost and says why. In headless Chromium (as ``test_studio_browser.py``) the episode's
timeline draws a confidence strip whose pixels follow the values, with its legend, and the suggestion
notice names the rule; a screenshot is left in ``ESPADA_SHOTS`` when set.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from flows.studio import coverage as cov
from flows.studio.bodies import LabelsBody, SegmentBody
from flows.studio.model import Studio
from flows.studio.sources import StudioPaths
from tasks.contract import run_stage
from tasks.params import Params
from tasks.propagate.seeds import read_seed_labels
from tests.flows.studio_support import (
    CHROMEDRIVER,
    CHROMIUM,
    G1_EPISODE_1_SEGMENTS,
    HAND_LABELS,
    chromium,
    copy_dataset,
    g1_source,
    js_errors,
    leave_page,
    running_studio,
    wait_for,
    write_project,
)

HAND_1 = G1_EPISODE_1_SEGMENTS


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return copy_dataset(g1_source(), tmp_path_factory.mktemp("g1c") / "g1_pick_bottle", {1, 2})


def seed_and_propagate(studio: Studio) -> Path:
    """Episode 1's hand labels saved as the seed from the page's model, propagated by the stage."""
    body = LabelsBody(mode="seed", segments=[SegmentBody(start=a, end=b, label=lab) for a, b, lab in HAND_1])
    studio.save_labels(1, body)
    out = studio.paths.propagated_dir
    run_stage(
        "propagate", {"dataset": studio.paths.dataset, "seed_labels": studio.paths.seed_dir}, Params(), out
    )
    studio.reload()
    return out / "frame_labels.parquet"


def means_from_table(path: Path) -> dict[int, float]:
    t = pq.read_table(path, columns=["episode_index", "confidence"])
    g = t.group_by("episode_index").aggregate([("confidence", "mean")])
    return dict(
        zip(g.column("episode_index").to_pylist(), g.column("confidence_mean").to_pylist(), strict=True)
    )


def scored(studio: Studio) -> None:
    """The coverage costs of the current seeds (what the studio's background job computes)."""
    key = studio.current_key()
    assert key is not None
    studio.set_costs(cov.seed_coverage(studio.reader, set(studio.seeds), studio.params.propagate), key)


def test_suggestion_by_lowest_confidence_and_the_cost_fallback(dataset: Path, tmp_path: Path) -> None:
    project = write_project(tmp_path / "project")
    studio = Studio(StudioPaths.make(dataset, None, None, project), score_on_start=False)
    table = seed_and_propagate(studio)
    means = means_from_table(table)
    assert means[1] == pytest.approx(1.0), "a seed is sure of its own labels"
    targets = {ep: m for ep, m in means.items() if ep != 1}
    assert len(set(round(m, 4) for m in targets.values())) > 1, "confidence ranks the episodes"
    lowest = min(targets, key=lambda e: (targets[e], e))

    s = studio.suggest(with_video=False)
    assert s["rule"] == "confidence" and s["episode"] == lowest, s
    assert s["confidence"] == pytest.approx(targets[lowest], abs=1e-4)
    assert "lowest mean confidence" in s["reason"]
    ep = studio.episode(lowest)
    assert len(ep["confidence"]) == ep["length"]
    assert ep["confidence_mean"] == pytest.approx(targets[lowest], abs=1e-3)
    row = next(r for r in studio.overview()["episodes"] if r["ep"] == lowest)
    assert row["confidence"] == pytest.approx(targets[lowest], abs=1e-3)
    # among the episodes with video (1 and 2; 1 is the seed) only 2 is left
    assert studio.suggest(with_video=True)["episode"] == 2

    # no confidence column (a table written before it existed): the highest alignment cost, and why
    scored(studio)
    costs = studio.costs_current()
    assert costs is not None
    pq.write_table(pq.read_table(table).drop(["confidence"]), table)
    studio.reload()
    assert studio.episode(lowest)["confidence"] is None
    s = studio.suggest(with_video=False)
    worst = max((c for e, c in costs.items() if e != 1), key=lambda c: (c.cost, -c.episode))
    assert s["rule"] == "cost" and s["episode"] == worst.episode, s
    assert "no confidence column" in s["reason"]


def test_confidence_of_other_seeds_is_not_used(dataset: Path, tmp_path: Path) -> None:
    project = write_project(tmp_path / "project")
    studio = Studio(StudioPaths.make(dataset, None, None, project), score_on_start=False)
    seed_and_propagate(studio)
    truth = read_seed_labels(HAND_LABELS, studio.lengths)
    body = LabelsBody(
        mode="add_seed", segments=[SegmentBody(start=s.start, end=s.end, label=s.label) for s in truth[2]]
    )
    studio.save_labels(2, body)
    scored(studio)
    s = studio.suggest(with_video=False)
    assert s["rule"] == "cost", s
    assert "from seed(s) [1], not the current seed(s) [1, 2]" in s["reason"]
    assert s["episode"] not in (1, 2)


@pytest.mark.slow
@pytest.mark.skipif(
    not (Path(CHROMIUM).is_file() and Path(CHROMEDRIVER).is_file()),
    reason="needs Debian's chromium and chromium-driver (.ci/run installs them)",
)
def test_the_timeline_draws_confidence_and_the_notice_names_the_rule(dataset: Path, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By

    shots = Path(os.environ.get("ESPADA_SHOTS", tmp_path / "shots"))
    shots.mkdir(parents=True, exist_ok=True)
    project = write_project(tmp_path / "project")
    with chromium() as d, running_studio(dataset, project) as server:
        studio = server.studio
        table = seed_and_propagate(studio)
        lowest = min((e for e in means_from_table(table) if e != 1), key=lambda e: means_from_table(table)[e])
        d.get(server.page_url(f"#/episode/{lowest}"))
        wait_for(lambda: d.execute_script("return window.__studio.editRow() !== undefined"), what="timeline")
        row = wait_for(
            lambda: d.execute_script(
                "var L = window.__studio.state.tlLayout;"
                "return L && L.rows.filter(function (r) { return r.kind === 'confidence'; })[0];"
            ),
            what="the confidence row",
        )
        conf = np.asarray(d.execute_script("return window.__studio.state.ep.confidence"), float)
        want = pq.read_table(table, filters=[("episode_index", "=", lowest)]).sort_by("frame_index")
        assert np.allclose(conf, pc.cast(want.column("confidence"), "float64").to_numpy(), atol=1e-3)
        # the strip's colour at a frame follows the confidence there (sample just below the line's
        # top edge on the far side from it: the fill, not the line)
        probe = """
          var f = arguments[0], r = arguments[1], cv = document.getElementById('timeline');
          var x = window.__studio.xAtFrame(f + 0.5), dpr = window.devicePixelRatio || 1;
          var c = window.__studio.state.ep.confidence[f];
          var y = c > 0.5 ? r.y + r.h - 2 : r.y + 2;
          var p = cv.getContext('2d').getImageData(Math.round(x * dpr), Math.round(y * dpr), 1, 1).data;
          return [p[0], p[1], p[2], EspadaTimeline.confidenceColour(c)];
        """
        lo_f, hi_f = int(np.argmin(conf)), int(np.argmax(conf))
        assert conf[hi_f] - conf[lo_f] > 0.3, "the episode has sure and unsure frames"
        lo_px = d.execute_script(probe, lo_f, row)
        hi_px = d.execute_script(probe, hi_f, row)
        for px in (lo_px, hi_px):
            want_rgb = [int(v) for v in px[3][4:-1].split(",")]
            assert max(abs(a - b) for a, b in zip(px[:3], want_rgb, strict=True)) <= 40, px
        assert sum(lo_px[:3]) < sum(hi_px[:3]) - 100, "unsure frames are darker than sure ones"
        d.save_screenshot(str(shots / "episode-confidence.png"))

        d.execute_script("location.hash = '#/'")
        wait_for(lambda: d.find_element(By.ID, "overview").is_displayed(), what="overview")
        d.find_element(By.ID, "btn-suggest").click()
        wait_for(
            lambda: "Next seed to label: episode" in d.find_element(By.ID, "notice").text, what="suggestion"
        )
        text = d.find_element(By.ID, "notice").text
        assert "lowest mean confidence" in text, text
        errors: list[Any] = [e for e in js_errors(d) if "favicon" not in e]
        assert not errors, errors
        assert not leave_page(d)
