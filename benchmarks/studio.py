"""Label studio in a real headless Chromium: overview first render, scrolling, frame-step latency.

    .venv/bin/python benchmarks/studio.py [--out benchmarks/results/studio] [--screenshots docs/studio]

* Overview: time from navigation to the first rows on screen (``__studioStats.firstRender``: the
  ``requestAnimationFrame`` after the rows are drawn), for 100 and 1,000 synthetic episodes (300-600
  frames, every episode labelled), median of 5 fresh page loads; and the time to redraw after a jump
  to the middle of the list. Reference in the same run: today's static timeline
  (``espada plot segments``, matplotlib) of the same 100 episodes. Target: under 1 s.
* Frame step: on the G1 videos (AV1 480x640, 30 fps), the time from the arrow key's ``keydown`` to
  the ``requestAnimationFrame`` after every camera canvas shows the new frame; 150 steps right after
  an episode opens (frames still arriving) and 150 steps once its frames are in memory. Reference in
  the same run: decoding that one frame from the file with PyAV (what a player without the studio's
  cache does per seek). Target: under 50 ms.
* ``--screenshots DIR``: the README's pictures (G1, hand labels as the reference, seed episode 1,
  propagated from the page).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402

from tests.flows.studio_support import (  # noqa: E402
    G1_ENTITIES,
    HAND_LABELS,
    chromium,
    copy_dataset,
    g1_source,
    running_studio,
    wait_for,
    write_project,
    write_state_dataset,
    write_synthetic_labels,
)


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def overview_case(n: int, work: Path, driver: Any) -> dict[str, Any]:
    rng = np.random.default_rng(n)
    lengths = rng.integers(300, 600, size=n).tolist()
    ds = write_state_dataset(work / f"synthetic_{n}", lengths)
    project = write_project(work / f"project_{n}")
    from flows.studio.sources import StudioPaths

    write_synthetic_labels(ds, StudioPaths.make(ds, None, None, project).labels, dict(enumerate(lengths)))
    with running_studio(ds, project) as server:
        t0 = time.perf_counter()
        wait_for(lambda: server.studio.costs_current() is not None, timeout=600, every=0.2, what="coverage")
        coverage_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        server.studio.overview_json()
        api_s = time.perf_counter() - t0
        renders, scrolls = [], []
        for _ in range(5):
            driver.get("about:blank")
            driver.get(server.page_url())
            wait_for(
                lambda: driver.execute_script(
                    "return window.__studioStats && window.__studioStats.firstRender"
                )
            )
            renders.append(driver.execute_script("return window.__studioStats.firstRender") / 1000)
            driver.set_script_timeout(30)
            scrolls.append(
                driver.execute_async_script(
                    "const done = arguments[arguments.length - 1];"
                    "const sc = document.getElementById('ov-scroll'); const t0 = performance.now();"
                    "sc.scrollTop = sc.scrollHeight / 2;"
                    "requestAnimationFrame(() => requestAnimationFrame(() => done(performance.now() - t0)));"
                )
                / 1000
            )
        rows_in_dom = driver.execute_script("return document.querySelectorAll('.ov-row').length")
        ref_s = None
        if n <= 100:
            from tasks.evaluate.segments_plot import plot_segments

            t0 = time.perf_counter()
            plot_segments(server.studio.paths.propagated_dir, work / f"plot_{n}.png", episodes=list(range(n)))
            ref_s = time.perf_counter() - t0
    return {
        "episodes": n,
        "frames": int(sum(lengths)),
        "first_render_s": statistics.median(renders),
        "first_render_all_s": [round(v, 4) for v in renders],
        "scroll_redraw_s": statistics.median(scrolls),
        "rows_in_dom": rows_in_dom,
        "overview_api_s": api_s,
        "coverage_s": coverage_s,
        "static_plot_s": ref_s,
    }


def step(driver: Any, n: int) -> list[float]:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    """``n`` single frame steps, each waited for (a person looks at each frame before the next key)."""
    driver.execute_script("window.__studioStats.steps = []")
    for i in range(n):
        ActionChains(driver).send_keys(Keys.ARROW_RIGHT).perform()
        wait_for(
            lambda i=i: driver.execute_script("return window.__studioStats.steps.length") > i,
            timeout=10,
            every=0.002,
            what=f"frame step {i + 1}",
        )
    return [s["ms"] for s in driver.execute_script("return window.__studioStats.steps")]


def pyav_seek_ms(dataset: Path, episode: int, frames: list[int]) -> list[float]:
    from tasks.dataset.reader import DatasetReader
    from tasks.video import sample_frames

    reader = DatasetReader(dataset)
    ref = reader.video(episode, "observation.images.cam_high")
    out = []
    for f in frames:
        t0 = time.perf_counter()
        sample_frames(ref, reader.info.fps, reader.episode(episode).length, [f])
        out.append((time.perf_counter() - t0) * 1000)
    return out


def g1_case(work: Path, driver: Any, screenshots: Path | None) -> dict[str, Any]:
    from selenium.webdriver.common.by import By

    from flows.studio.bodies import LabelsBody

    ds = copy_dataset(g1_source(), work / "g1_pick_bottle", {1, 2, 4, 5})
    project = write_project(work / "project_g1", G1_ENTITIES)
    with running_studio(ds, project, truth=HAND_LABELS) as server:
        studio = server.studio
        if screenshots is not None:
            hand = [
                (0, 145, "casual"),
                (145, 192, "precision"),
                (192, 245, "casual"),
                (245, 330, "precision"),
                (330, 393, "casual"),
            ]
            segments = [{"start": a, "end": b, "label": c} for a, b, c in hand]
            studio.save_labels(1, LabelsBody.model_validate({"mode": "seed", "segments": segments}))
            job = studio.start_propagate()
            wait_for(lambda: job.state in ("done", "failed"), timeout=600, every=0.5, what="propagate")
            assert job.state == "done", job.error
        # cold: open an episode and step at once, while its frames are still being decoded and fetched
        driver.get(server.page_url("#/episode/4"))
        wait_for(
            lambda: driver.execute_script("return !!(window.__studio.state.ep && window.__studio.editRow())")
        )
        driver.find_element(By.TAG_NAME, "body").click()
        cold = step(driver, 150)
        # warm: the same episode from the start, its frames now in the page's memory
        n_frames = driver.execute_script("return window.__studio.state.ep.length")
        wait_for(
            lambda: (
                driver.execute_script("return Object.keys(window.__studio.frameStores()[0].blobs).length")
                >= n_frames
            ),
            timeout=120,
            what="every frame in the page's memory",
        )
        driver.execute_script("window.__studio.seekTo(0)")
        time.sleep(0.5)
        warm = step(driver, 150)
        ref = pyav_seek_ms(ds, 4, list(range(150, 300, 15)))
        if screenshots is not None:
            screenshots.mkdir(parents=True, exist_ok=True)
            driver.get(server.page_url())
            wait_for(lambda: driver.execute_script("return window.__studioStats.firstRender"))
            time.sleep(0.5)
            driver.save_screenshot(str(screenshots / "overview.png"))
            driver.get(server.page_url("#/episode/5"))
            wait_for(
                lambda: driver.execute_script(
                    "return !!(window.__studio.state.ep && window.__studio.editRow())"
                )
            )
            driver.find_element(By.TAG_NAME, "body").click()
            step(driver, 160)
            time.sleep(0.5)
            driver.save_screenshot(str(screenshots / "episode.png"))
    return {
        "episode": 4,
        "cold_step_ms": {"median": statistics.median(cold), "p95": pct(cold, 95), "max": max(cold)},
        "warm_step_ms": {"median": statistics.median(warm), "p95": pct(warm, 95), "max": max(warm)},
        "pyav_seek_ms": {"median": statistics.median(ref), "p95": pct(ref, 95)},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "studio")
    ap.add_argument("--screenshots", type=Path, default=None)
    ap.add_argument("--sizes", default="100,1000")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="espada-studio-bench-"))
    os.environ.setdefault("PREFECT_HOME", str(work / ".prefect"))
    from flows.studio.propagate import start_prefect_server

    stop = start_prefect_server()
    results: dict[str, Any] = {"machine": f"{os.cpu_count()} cores", "when": time.strftime("%Y-%m-%d %H:%M")}
    try:
        with chromium() as driver:
            results["overview"] = [overview_case(int(n), work, driver) for n in args.sizes.split(",")]
            results["frame_step"] = g1_case(work, driver, args.screenshots)
    finally:
        if stop is not None:
            stop()
        shutil.rmtree(work, ignore_errors=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    lines = [
        "| measurement | studio | reference (same run) | target |",
        "|---|---|---|---|",
    ]
    for o in results["overview"]:
        ref = (
            f"static timeline PNG (`espada plot segments`) {o['static_plot_s']:.1f} s "
            f"({o['static_plot_s'] / o['first_render_s']:.0f}x slower)"
            if o["static_plot_s"]
            else "-"
        )
        lines.append(
            f"| overview first render, {o['episodes']:,} episodes ({o['frames']:,} frames) | "
            f"{o['first_render_s'] * 1000:.0f} ms (API {o['overview_api_s'] * 1000:.0f} ms; {o['rows_in_dom']} rows in the page) | "
            f"{ref} | 1 s: {'met' if o['first_render_s'] < 1 else 'missed'} |"
        )
        lines.append(
            f"| overview jump to the middle and redraw, {o['episodes']:,} episodes | {o['scroll_redraw_s'] * 1000:.0f} ms | - | - |"
        )
    f = results["frame_step"]
    ref_ms = f["pyav_seek_ms"]["median"]
    for key, name in (("cold_step_ms", "just opened"), ("warm_step_ms", "frames in memory")):
        m = f[key]
        lines.append(
            f"| frame step on G1 AV1 480x640, {name} | median {m['median']:.1f} ms, p95 {m['p95']:.1f} ms, max {m['max']:.0f} ms | "
            f"PyAV decode of that frame {ref_ms:.0f} ms ({ref_ms / m['median']:.0f}x slower) | 50 ms: "
            f"{'met' if m['p95'] < 50 else 'p95 missed'} |"
        )
    (args.out / "results.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
