"""The label studio driven in a real headless Chromium (Debian's ``chromium`` + ``chromium-driver``).

One person's path through the page on a copy of the G1 dataset: open the overview, open an episode,
label it with the keyboard, drag a boundary, undo and redo, save it as the seed, propagate with one
key, read the overview again, ask for the next seed, draw a tracking keyframe; the files written are
checked at each step. Screenshots of each view are left in the test's folder (``ESPADA_SHOTS=DIR``
keeps them elsewhere).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from tasks.propagate.seeds import read_seed_labels
from tasks.schemas import read_table
from tasks.tracks.keyframes import load_keyframes
from tests.flows.studio_support import (
    CHROMEDRIVER,
    CHROMIUM,
    G1_ENTITIES,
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
from tests.flows.studio_support import G1_EPISODE_1_SEGMENTS as HAND

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        not (Path(CHROMIUM).is_file() and Path(CHROMEDRIVER).is_file()),
        reason="needs Debian's chromium and chromium-driver (.ci/run installs them)",
    ),
]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return copy_dataset(g1_source(), tmp_path_factory.mktemp("g1") / "g1_pick_bottle", {1, 2, 4, 5})


@pytest.fixture(autouse=True)
def refusals_in_the_log(caplog: pytest.LogCaptureFixture) -> None:
    """Every request the studio refuses is logged (INFO), so a failing test shows why it was refused."""
    caplog.set_level(logging.INFO, logger="flows.studio.app")


@pytest.fixture(scope="module")
def browser() -> Any:
    with chromium() as driver:
        yield driver


def keys(driver: Any, *seq: str) -> None:
    from selenium.webdriver.common.action_chains import ActionChains

    chain = ActionChains(driver)
    for k in seq:
        chain.send_keys(k)
    chain.perform()


def seek_with_keys(driver: Any, target: int) -> None:
    """Move the cursor from where it is to ``target`` with Shift+Arrow (10 frames) and Arrow (1 frame)."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    cur = driver.execute_script("return window.__studio.state.cursor")
    delta = target - cur
    arrow = Keys.ARROW_RIGHT if delta > 0 else Keys.ARROW_LEFT
    tens, ones = divmod(abs(delta), 10)
    chain = ActionChains(driver)
    for _ in range(tens):
        chain.key_down(Keys.SHIFT).send_keys(arrow).key_up(Keys.SHIFT)
    for _ in range(ones):
        chain.send_keys(arrow)
    chain.perform()
    assert driver.execute_script("return window.__studio.state.cursor") == target


def segments(driver: Any) -> list[tuple[int, int, str]]:
    return [
        (s["start"], s["end"], s["label"]) for s in driver.execute_script("return window.__studio.segments()")
    ]


def shot(driver: Any, folder: Path, name: str) -> Path:
    path = folder / f"{name}.png"
    driver.save_screenshot(str(path))
    return path


def test_label_save_propagate_review(
    dataset: Path, tmp_path: Path, browser: Any, prefect_server: str
) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    shots = Path(os.environ.get("ESPADA_SHOTS", tmp_path / "shots"))
    shots.mkdir(parents=True, exist_ok=True)
    project = write_project(tmp_path / "project", G1_ENTITIES)
    with running_studio(dataset, project, truth=HAND_LABELS, shards=2) as server:
        paths = server.studio.paths
        d = browser
        d.get(server.page_url())
        wait_for(lambda: d.find_elements(By.CSS_SELECTOR, ".ov-row"), what="overview rows")
        rows = d.find_elements(By.CSS_SELECTOR, ".ov-row")
        assert 5 < len(rows) < 100, "the overview draws only the rows on screen"
        assert d.find_element(By.ID, "seeds").text == "no seed yet"
        shot(d, shots, "overview-before")

        # -- open episode 1 from its row and label it with the keyboard ----------------------------
        d.find_element(By.CSS_SELECTOR, '.ov-row[data-ep="1"]').click()
        wait_for(
            lambda: d.execute_script("return window.__studio.state.ep && window.__studio.state.ep.ep") == 1
        )
        wait_for(lambda: d.execute_script("return window.__studio.editRow() !== undefined"), what="timeline")
        # the person's labels (--truth) are shown; the edit strip starts from them: start blank instead
        d.find_element(By.CSS_SELECTOR, "#start-from option[value=blank]").click()
        assert segments(d) == [(0, 393, "casual")]
        d.find_element(By.TAG_NAME, "body").click()
        for frame, key in ((145, "p"), (192, "c"), (245, "p"), (330, "c")):
            seek_with_keys(d, frame)
            keys(d, key)
        assert segments(d) == HAND
        frame_label = d.find_element(By.ID, "frame-label").text
        assert frame_label.startswith("frame 330 / 392")

        # Space plays (the cursor moves on its own), Space again pauses
        keys(d, " ")
        wait_for(lambda: d.execute_script("return window.__studio.state.cursor") > 335, what="playback")
        keys(d, " ")
        stopped = d.execute_script("return window.__studio.state.cursor")
        assert not d.execute_script("return window.__studio.state.playing")
        assert d.execute_script("return window.__studio.state.cursor") == stopped

        # split, merge, flip, undo, redo with keys
        seek_with_keys(d, 360)
        keys(d, "s")
        assert segments(d)[-2:] == [(330, 360, "casual"), (360, 393, "casual")]
        keys(d, "t")
        assert segments(d)[-1] == (360, 393, "precision")
        keys(d, "m")  # the boundary nearest the cursor (360) goes; the cursor's segment label wins,
        assert segments(d)[-1] == (245, 393, "precision")  # and touching segments of one label join
        ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
        ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
        ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
        assert segments(d) == HAND
        ActionChains(d).key_down(Keys.CONTROL).key_down(Keys.SHIFT).send_keys("z").key_up(Keys.SHIFT).key_up(
            Keys.CONTROL
        ).perform()
        assert segments(d)[-2:] == [(330, 360, "casual"), (360, 393, "casual")]
        ActionChains(d).key_down(Keys.CONTROL).send_keys("z").key_up(Keys.CONTROL).perform()
        assert segments(d) == HAND

        # -- drag the boundary at 192 to 200 with the mouse ----------------------------------------
        canvas = d.find_element(By.ID, "timeline")
        row = d.execute_script("return window.__studio.editRow()")
        x192 = d.execute_script("return window.__studio.xAtFrame(192)")
        x200 = d.execute_script("return window.__studio.xAtFrame(200)")
        w, h = canvas.size["width"], canvas.size["height"]
        y = row["y"] + row["h"] / 2
        ActionChains(d).move_to_element_with_offset(
            canvas, int(x192 - w / 2), int(y - h / 2)
        ).click_and_hold().move_by_offset(round(x200 - x192), 0).release().perform()
        dragged = segments(d)
        assert dragged[1][1] == dragged[2][0] and abs(dragged[1][1] - 200) <= 1, dragged
        assert [s for i, s in enumerate(dragged) if i not in (1, 2)] == [
            s for i, s in enumerate(HAND) if i not in (1, 2)
        ]
        assert d.find_element(By.ID, "ep-dirty").is_displayed()
        wait_for(
            lambda: d.execute_script(
                "return window.__studio.state.ep && document.querySelector('.cam canvas') !== null"
            )
        )
        shot(d, shots, "episode-edit")

        # -- save as the seed ----------------------------------------------------------------------
        d.find_element(By.ID, "btn-save-seed").click()
        wait_for(lambda: "saved as the seed" in d.find_element(By.ID, "save-msg").text, what="save message")
        seed = read_seed_labels(paths.seed_dir, server.studio.lengths)
        assert list(seed) == [1]
        assert [(s.start, s.end, s.label) for s in seed[1]] == dragged
        man = json.loads((paths.seed_dir / "labels.json").read_text())
        assert man["episodes"] == [1] and man["tool"] == "espada studio"
        assert not d.find_element(By.ID, "ep-dirty").is_displayed()
        wait_for(lambda: "1" in d.find_element(By.ID, "seeds").text)

        # -- propagate with one key, watch the progress, then the overview -------------------------
        keys(d, Keys.ESCAPE)
        wait_for(lambda: d.find_element(By.ID, "overview").is_displayed())
        ActionChains(d).key_down(Keys.SHIFT).send_keys("P").key_up(Keys.SHIFT).perform()
        wait_for(
            lambda: "propagated from seed(s) [1] to 10 episodes" in d.find_element(By.ID, "job-text").text,
            timeout=240,
            every=0.2,
            what="the propagate job",
        )
        labels = read_table(paths.propagated_dir / "frame_labels.parquet", "frame_labels")
        assert labels.num_rows == sum(server.studio.lengths.values())
        pman = json.loads((paths.propagated_dir / "manifest.json").read_text())
        assert pman["stage"] == "propagate" and pman["backend"]["seed_episodes"] == [1]
        seed_input = next(i for i in pman["inputs"] if i["name"] == "seed_labels")
        assert seed_input["path"].endswith("labels/seed")
        ep1 = pq.read_table(
            paths.propagated_dir / "frame_labels.parquet", filters=[("episode_index", "=", 1)]
        ).to_pydict()
        mine = {f: lab for a, b, lab in dragged for f in range(a, b)}
        kept = [
            lab == mine[f]
            for f, lab, forced in zip(ep1["frame_index"], ep1["label"], ep1["forced"], strict=True)
            if not forced
        ]
        assert not any(ep1["forced"]), "a seed comes back exactly as the person labelled it"
        assert len(kept) == len(ep1["label"]) and all(kept)

        wait_for(
            lambda: d.execute_script("return window.__studioStats.overviewLoads") >= 3,
            what="overview refresh",
        )
        wait_for(
            lambda: d.find_element(By.CSS_SELECTOR, ".ov-row .c-cost").text not in ("–", ""), what="costs"
        )
        ov = server.studio.overview()
        worst = max((r for r in ov["episodes"] if r["cost"] is not None), key=lambda r: r["cost"])
        top = d.find_elements(By.CSS_SELECTOR, ".ov-row")
        top_row = min(top, key=lambda r: float(r.value_of_css_property("top").rstrip("px")))
        assert int(top_row.get_attribute("data-ep")) == worst["ep"], "worst-aligned first"
        assert top_row.find_element(By.CSS_SELECTOR, ".c-spd").text.endswith("×")
        shot(d, shots, "overview-after")

        # filter down to the seed: its row says seed, cost 0
        box = d.find_element(By.ID, "f-episodes")
        box.send_keys("1")
        wait_for(lambda: len(d.find_elements(By.CSS_SELECTOR, ".ov-row")) == 1)
        only = d.find_element(By.CSS_SELECTOR, ".ov-row")
        assert "seed" in only.find_element(By.CSS_SELECTOR, ".c-ep").text
        assert only.find_element(By.CSS_SELECTOR, ".c-cost").text == "seed"
        box.send_keys(Keys.BACKSPACE)
        wait_for(lambda: len(d.find_elements(By.CSS_SELECTOR, ".ov-row")) > 1)

        # -- suggest the next seed among the episodes with video -----------------------------------
        d.find_element(By.ID, "btn-suggest").click()
        wait_for(
            lambda: "Next seed to label: episode" in d.find_element(By.ID, "notice").text, what="suggestion"
        )
        costs = {r["ep"]: r["cost"] for r in ov["episodes"] if r["ep"] in (2,)}  # the others lack video
        expected = max(costs, key=lambda e: costs[e])
        assert f"episode {expected} " in d.find_element(By.ID, "notice").text

        # -- open the suggested episode from the notice; draw a tracking keyframe on it --------------
        d.find_element(By.CSS_SELECTOR, "#notice button").click()
        wait_for(
            lambda: (
                d.execute_script("return window.__studio.state.ep && window.__studio.state.ep.ep") == expected
            )
        )
        cam = wait_for(lambda: d.find_elements(By.CSS_SELECTOR, ".cam canvas"), what="camera canvas")[0]
        seek_with_keys(d, 30)
        d.find_element(By.CSS_SELECTOR, "#kf-entity option[value=bottle]").click()
        d.find_element(By.TAG_NAME, "body").click()
        keys(d, "b")
        cw, ch = cam.size["width"], cam.size["height"]
        ActionChains(d).move_to_element_with_offset(
            cam, int(-cw * 0.1), int(-ch * 0.3)
        ).click_and_hold().move_by_offset(int(cw * 0.2), int(ch * 0.4)).release().perform()
        wait_for(lambda: d.find_elements(By.CSS_SELECTOR, "#kf-list li"), what="keyframe listed")
        kfs = load_keyframes(paths.keyframes, [e["name"] for e in G1_ENTITIES])
        (k,) = kfs.items
        assert (k.episode, k.frame, k.entity, k.camera) == (
            expected,
            30,
            "bottle",
            "observation.images.cam_high",
        )
        x0, y0, x1, y1 = k.box  # type: ignore[misc]
        assert 640 * 0.35 < x0 < 640 * 0.45 and 480 * 0.15 < y0 < 480 * 0.25, k.box
        assert 640 * 0.17 < x1 - x0 < 640 * 0.23 and 480 * 0.36 < y1 - y0 < 480 * 0.44, k.box
        shot(d, shots, "episode-keyframe")
        errors = [e for e in js_errors(d) if "favicon" not in e]
        assert not errors, errors
        assert not leave_page(d)
    if "ESPADA_SHOTS" not in os.environ:
        shutil.rmtree(shots, ignore_errors=True)


def test_episode_without_video_shows_signals(tmp_path: Path, browser: Any) -> None:
    from selenium.webdriver.common.by import By

    project = write_project(tmp_path / "project")
    ds = copy_dataset(g1_source(), tmp_path / "g1_novideo", set())
    with running_studio(ds, project) as server:
        browser.get(server.page_url("#/episode/3"))
        wait_for(
            lambda: browser.execute_script("return window.__studio.editRow() !== undefined"), what="timeline"
        )
        assert "no video on disk" in browser.find_element(By.ID, "cameras").text
        names = browser.execute_script(
            "return window.__studio.state.ep.signals.map(function (s) { return s.name; })"
        )
        assert names == ["gripper left", "gripper right", "joint speed"]
        assert browser.find_element(By.ID, "timeline").size["height"] > 150
        assert not [e for e in js_errors(browser) if "favicon" not in e]
        assert not leave_page(browser)


def test_overview_filters_and_sorts_and_the_mouse_splits_and_merges(
    dataset: Path, tmp_path: Path, browser: Any
) -> None:
    """Filter by episode and by video, sort by episode and by length; double-click on the edit strip
    splits a segment, double-click on a boundary merges it away."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import Select

    project = write_project(tmp_path / "project", G1_ENTITIES)
    with running_studio(dataset, project, truth=HAND_LABELS) as server:
        d = browser
        d.get(server.page_url())
        wait_for(lambda: d.find_elements(By.CSS_SELECTOR, ".ov-row"), what="overview rows")
        lengths = server.studio.lengths

        def shown() -> list[int]:
            return [int(r["ep"]) for r in d.execute_script("return window.__studio.state.order")]

        def count() -> str:
            return str(d.find_element(By.ID, "f-count").text)

        total = len(lengths)
        box = d.find_element(By.ID, "f-episodes")
        box.send_keys("2-4,7")
        wait_for(lambda: sorted(shown()) == [2, 3, 4, 7], what="episode filter")
        assert count().startswith(f"showing 4 of {total}")
        box.clear()
        box.send_keys(" ")  # an input event with an empty filter: every episode again
        wait_for(lambda: len(shown()) == total, what="filter cleared")
        d.find_element(By.ID, "f-video").click()
        wait_for(lambda: sorted(shown()) == [1, 2], what="episodes with video")  # the copy has videos 1, 2
        d.find_element(By.ID, "f-video").click()
        Select(d.find_element(By.ID, "f-sort")).select_by_value("ep")
        wait_for(lambda: shown() == sorted(lengths), what="sorted by episode")
        Select(d.find_element(By.ID, "f-sort")).select_by_value("length")
        wait_for(
            lambda: [lengths[e] for e in shown()] == sorted(lengths.values(), reverse=True), what="by length"
        )
        first = d.find_elements(By.CSS_SELECTOR, ".ov-row")[0]
        assert int(first.get_attribute("data-ep")) == shown()[0], "the rows drawn follow the order"

        # -- the mouse on the edit strip of episode 1 (it starts from the person's labels) ----------
        d.get(server.page_url("#/episode/1"))
        wait_for(lambda: d.execute_script("return window.__studio.editRow() !== undefined"), what="timeline")
        wait_for(lambda: segments(d) == HAND, what="the person's labels in the edit strip")

        def dblclick_at(frame: int) -> None:
            """Where the strip is now (an edit can change the page's layout around it)."""
            canvas = d.find_element(By.ID, "timeline")
            row = d.execute_script("return window.__studio.editRow()")
            x = d.execute_script(f"return window.__studio.xAtFrame({frame})")
            w, h = canvas.size["width"], canvas.size["height"]
            y = row["y"] + row["h"] / 2
            ActionChains(d).move_to_element_with_offset(
                canvas, int(x - w / 2), int(y - h / 2)
            ).double_click().perform()

        dblclick_at(70)  # inside the first segment, far from any boundary: a split
        split = segments(d)
        assert len(split) == len(HAND) + 1 and split[0][0] == 0 and split[1][1] == 145, split
        at = split[0][1]
        assert abs(at - 70) <= 2 and split[0][2] == split[1][2] == "casual", split
        dblclick_at(at)  # on the new boundary: merged away again
        assert segments(d) == HAND, (
            at,
            split,
            segments(d),
            d.execute_script("return window.__studio.state.cursor"),
        )
        assert d.find_element(By.ID, "ep-dirty").is_displayed()
        assert not [e for e in js_errors(d) if "favicon" not in e]
        d.execute_script("window.__studio.state.dirty = false")  # leave without the unsaved-changes prompt
        assert not leave_page(d)


def test_the_page_asks_only_for_frames_of_the_open_episode(
    dataset: Path, tmp_path: Path, browser: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Frames are asked for only while their episode is open, and a frame the server refuses stops the
    episode's prefetch instead of being followed by a request for every other frame."""
    from flows.studio.frames import FrameError

    project = write_project(tmp_path / "project")
    with running_studio(dataset, project) as server:
        d = browser
        asked: list[tuple[int, int]] = []
        real = server.studio.frame

        def frame(ep: int, cam: int, i: int) -> bytes:
            asked.append((ep, i))
            if ep == 2 and i >= 40:
                raise FrameError(f"episode 2: frame {i} is not in the video")
            return real(ep, cam, i)

        monkeypatch.setattr(server.studio, "frame", frame)
        d.get(server.page_url("#/episode/2"))
        wait_for(lambda: any(e == 2 and i >= 40 for e, i in asked), what="the prefetch reaching frame 40")
        wait_for(
            lambda: d.execute_script(
                "return window.__studio.frameStores().every(function (s) { return s.inflight === 0; })"
            ),
            what="requests in flight to end",
        )
        refused = [i for e, i in asked if e == 2 and i >= 40]
        assert len(refused) <= 6, f"frames asked for after the first refusal: {refused}"
        assert d.execute_script("return window.__studio.frameStores()[0].failed").startswith("frame ")

        # open episode 1, then leave it for the overview while its frames are still being fetched
        d.get(server.page_url("#/episode/1"))
        wait_for(lambda: any(e == 1 for e, _ in asked), what="episode 1's first frames")
        d.execute_script("location.hash = '#/'")
        wait_for(lambda: d.find_element("id", "overview").is_displayed(), what="the overview")
        left = len([1 for e, _ in asked if e == 1])
        time.sleep(1.5)
        later = len([1 for e, _ in asked if e == 1])
        assert later - left <= 6, "frames of a closed episode were still asked for"
        assert not [e for e in js_errors(d) if "favicon" not in e and "/api/frame/2/" not in e]
        assert not [e for e in leave_page(d) if "/api/frame/2/" not in e]
