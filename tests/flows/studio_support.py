"""Shared pieces of the studio tests and benchmark: datasets, a running studio, a headless Chromium.

``studio_dataset`` takes the dataset root from :func:`g1_source` (the repository's 10-episode subset of
the real G1 dataset, videos of episodes 1 and 2) and copies what the studio needs.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import yaml

from tests.factories import EPISODE_META_COLUMNS

ROOT = Path(__file__).resolve().parents[2]
G1_SUBSET = ROOT / "tests" / "data" / "g1_pick_bottle"
HAND_LABELS = ROOT / "benchmarks" / "data" / "g1_hand_labels.csv"
CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=1500,950",
)
G1_EPISODE_1_SEGMENTS = [
    (0, 145, "casual"),
    (145, 192, "precision"),
    (192, 245, "casual"),
    (245, 330, "precision"),
    (330, 393, "casual"),
]
"""A person's seed labels of G1 episode 1 (start, end, label), as the studio saves them."""

G1_ENTITIES = [
    {"name": "left_hand", "prompt": "left robot hand", "role": "gripper"},
    {"name": "right_hand", "prompt": "right robot hand", "role": "gripper"},
    {"name": "bottle", "prompt": "yellow bottle", "role": "object"},
]


def g1_source() -> Path:
    """The G1 dataset root the studio tests read (copied before use)."""
    return G1_SUBSET


def copy_dataset(src: Path, dst: Path, video_episodes: set[int] | None = None) -> Path:
    """Metadata, data and the videos of ``video_episodes`` (all when ``None``) of a v2.1/v3.0 dataset."""
    shutil.copytree(src / "meta", dst / "meta")
    shutil.copytree(src / "data", dst / "data")
    if (src / "videos").is_dir():
        for f in (src / "videos").rglob("*.mp4"):
            ep = int(f.stem.split("_")[-1]) if f.stem.startswith("episode_") else None
            if video_episodes is None or ep in video_episodes:
                (dst / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(f, dst / f.relative_to(src))
    return dst


def write_project(root: Path, entities: list[dict[str, str]] | None = None) -> Path:
    """A project folder with a params.yaml (the G1's entities for keyframes) and a git marker (its root)."""
    root.mkdir(parents=True, exist_ok=True)
    (root / ".git").mkdir(exist_ok=True)
    doc: dict[str, Any] = {"propagate": {"snap_window": 12}}
    if entities:
        doc["tracks"] = {"entities": entities}
    (root / "params.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return root


@contextlib.contextmanager
def running_studio(
    dataset: Path, project: Path, labels: Path | None = None, truth: Path | None = None, shards: int = 2
) -> Iterator[Any]:
    """A studio server on a free 127.0.0.1 port with a fresh token, served from a thread; yields the
    server (open ``server.page_url()`` in a browser; scripts send ``server.auth_headers()``)."""
    from flows.studio.server import make_server
    from flows.studio.sources import StudioPaths

    paths = StudioPaths.make(dataset, labels, None, project, None, truth)
    server = make_server(paths, 0, shards)
    server.start()
    try:
        yield server
    finally:
        server.shutdown()
        server.server_close()


def leave_page(driver: Any, quiet_s: float = 0.5, timeout: float = 10.0) -> list[str]:
    """Navigate away (``about:blank``) so the page stops asking its studio for anything, and return the
    severe console messages the page logged since the last look (favicon aside).

    Call it (and assert on its result) before the test's studio stops: a page left open keeps fetching,
    and on a busy machine Chromium hands console messages over late, so what this page logged would
    otherwise be read, and blamed, by the next test sharing the browser.
    """
    driver.get("about:blank")
    late: list[str] = []
    deadline = time.monotonic() + timeout
    calm_since = time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - calm_since < quiet_s:
        got = [e for e in js_errors(driver) if "favicon" not in e]
        if got:
            late += got
            calm_since = time.monotonic()
        time.sleep(0.1)
    return late


@contextlib.contextmanager
def chromium(width: int = 1500, height: int = 950) -> Iterator[Any]:
    """Debian's Chromium through chromium-driver, headless, offline-friendly flags, fresh profile."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS:
        opts.add_argument(flag if not flag.startswith("--window-size") else f"--window-size={width},{height}")
    profile = tempfile.mkdtemp(prefix="espada-chromium-")
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def js_errors(driver: Any) -> list[str]:
    """Severe console messages of the page (uncaught exceptions, failed requests)."""
    return [e["message"] for e in driver.get_log("browser") if e["level"] == "SEVERE"]


def wait_for(cond: Any, timeout: float = 30.0, every: float = 0.05, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def write_synthetic_labels(
    dataset: Path, labels: Path, lengths: dict[int, int], seed_episode: int = 0, rng_seed: int = 0
) -> None:
    """A person's seed and a propagate output (segments + frame_labels with DTW costs) for every episode."""
    from tasks.schemas import write_table

    rng = np.random.default_rng(rng_seed)
    seg_rows: dict[str, list[Any]] = {
        k: [] for k in ("episode_index", "start", "end", "label", "source", "seed_episode", "dtw_cost")
    }
    fr: dict[str, list[np.ndarray]] = {k: [] for k in ("episode_index", "frame_index", "label", "forced")}
    seed_segments = None
    for ep, n in sorted(lengths.items()):
        cuts = np.sort(rng.choice(np.arange(10, n - 10), size=4, replace=False))
        bounds = [0, *cuts.tolist(), n]
        cost = 0.0 if ep == seed_episode else float(rng.gamma(4.0, 50.0))
        codes = np.zeros(n, dtype=np.int8)
        for k in range(len(bounds) - 1):
            lab = "precision" if k % 2 else "casual"
            codes[bounds[k] : bounds[k + 1]] = k % 2
            for col, v in zip(
                seg_rows, (ep, bounds[k], bounds[k + 1], lab, "propagate", seed_episode, cost), strict=True
            ):
                seg_rows[col].append(v)
        if ep == seed_episode:
            seed_segments = [
                (bounds[k], bounds[k + 1], "precision" if k % 2 else "casual") for k in range(len(bounds) - 1)
            ]
        forced = np.zeros(n, dtype=bool)
        forced[bounds[1] : bounds[1] + 5] = True
        fr["episode_index"].append(np.full(n, ep, np.int64))
        fr["frame_index"].append(np.arange(n, dtype=np.int64))
        fr["label"].append(np.where(codes == 1, "precision", "casual"))
        fr["forced"].append(forced)
    prop = labels / "propagated"
    prop.mkdir(parents=True, exist_ok=True)
    write_table(pa.table(seg_rows), prop / "segments.parquet", "segments")
    write_table({k: np.concatenate(v) for k, v in fr.items()}, prop / "frame_labels.parquet", "frame_labels")

    assert seed_segments is not None
    seed = labels / "seed"
    seed.mkdir(parents=True, exist_ok=True)
    write_table(
        {
            "episode_index": [seed_episode] * len(seed_segments),
            "start": [s[0] for s in seed_segments],
            "end": [s[1] for s in seed_segments],
            "label": [s[2] for s in seed_segments],
            "source": ["manual"] * len(seed_segments),
        },
        seed / "segments.parquet",
        "segments",
    )
    (seed / "labels.json").write_text(json.dumps({"tool": "espada studio", "kind": "seed_labels"}))


def write_state_dataset(root: Path, lengths: list[int], dim: int = 8, fps: int = 30, seed: int = 0) -> Path:
    """A state-only LeRobot v3.0 dataset written directly with pyarrow (fast for 1,000 episodes)."""
    rng = np.random.default_rng(seed)
    names = [f"joint_{i}" for i in range(dim - 2)] + ["left_gripper", "right_gripper"]
    (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    feats = {
        "observation.state": {"dtype": "float32", "shape": [dim], "names": names},
        "action": {"dtype": "float32", "shape": [dim], "names": names},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    info = {
        "codebase_version": "v3.0",
        "robot_type": "synthetic",
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "total_tasks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": None,
        "features": feats,
    }
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("episode_index", "frame_index", "timestamp", "index", "task_index")
    }
    state, action = [], []
    meta: dict[str, list[Any]] = {k: [] for k in EPISODE_META_COLUMNS}
    start = 0
    for ep, n in enumerate(lengths):
        q = np.cumsum(rng.normal(scale=0.02, size=(n + 1, dim)), axis=0).astype(np.float32)
        q[:, -2:] = np.clip(0.5 + 0.5 * np.sin(np.linspace(0, 3 * np.pi, n + 1))[:, None], 0, 1)
        state.append(q[:-1])
        action.append(q[1:])
        cols["episode_index"].append(np.full(n, ep, np.int64))
        cols["frame_index"].append(np.arange(n, dtype=np.int64))
        cols["timestamp"].append((np.arange(n) / fps).astype(np.float32))
        cols["index"].append(np.arange(start, start + n, dtype=np.int64))
        cols["task_index"].append(np.zeros(n, np.int64))
        for k, v in zip(meta, (ep, n, ["synthetic task"], 0, 0, start, start + n), strict=True):
            meta[k].append(v)
        start += n
    st, ac = np.concatenate(state), np.concatenate(action)
    table = pa.table(
        {
            **{k: np.concatenate(v) for k, v in cols.items()},
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(st.ravel()), dim),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(ac.ravel()), dim),
        }
    )
    pq.write_table(table, root / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(pa.table(meta), root / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    return root


FIREFOX = "/usr/bin/firefox-esr"


@contextlib.contextmanager
def firefox(width: int = 1500, height: int = 950) -> Iterator[Any]:
    """Debian's Firefox ESR, headless, driven over its own Marionette protocol (no geckodriver needed)."""
    import socket
    import subprocess

    from marionette_driver.marionette import Marionette

    profile = tempfile.mkdtemp(prefix="espada-firefox-")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    prefs = {
        "marionette.port": port,
        "network.dns.disableIPv6": True,
        "browser.shell.checkDefaultBrowser": False,
        "datareporting.policy.dataSubmissionEnabled": False,
        "toolkit.telemetry.enabled": False,
        "app.update.enabled": False,
        "browser.safebrowsing.malware.enabled": False,
        "browser.safebrowsing.phishing.enabled": False,
        "network.captive-portal-service.enabled": False,
    }
    (Path(profile) / "user.js").write_text(
        "".join(f"user_pref({json.dumps(k)}, {json.dumps(v)});\n" for k, v in prefs.items())
    )
    proc = subprocess.Popen(
        [FIREFOX, "--headless", "--marionette", "--no-remote", "--profile", profile],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        m = Marionette(host="127.0.0.1", port=port, startup_timeout=120)
        m.start_session()
        m.set_window_rect(width=width, height=height)
        try:
            yield m
        finally:
            m.delete_session()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)
