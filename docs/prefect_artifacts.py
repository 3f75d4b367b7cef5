"""Screenshot of a flow run's artifacts in the Prefect UI (docs/guides/prefect.md), taken in headless Chromium.

    .venv/bin/python docs/prefect_artifacts.py [--out docs/prefect/artifacts.png]

Starts a real ``prefect server`` (UI on) on a free 127.0.0.1 port, runs ``espada run`` on a tiny
simulated sample in a temporary project copy against it, opens the flow run's Artifacts tab in Debian's
Chromium and saves the page. Everything stays on loopback; the server is stopped at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_http(url: str, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=2).read()
            return
        except OSError:
            time.sleep(0.5)
    raise RuntimeError(f"{url} did not answer within {timeout} s")


def artifact_id(api: str, key: str) -> str:
    """The newest artifact whose key starts with ``key`` (its page renders the markdown or table itself)."""
    body = json.dumps(
        {"artifacts": {"key": {"like_": f"{key}%"}}, "sort": "CREATED_DESC", "limit": 1}
    ).encode()
    req = urllib.request.Request(
        f"{api}/artifacts/filter", data=body, headers={"Content-Type": "application/json"}
    )
    found = json.loads(urllib.request.urlopen(req, timeout=10).read())
    if not found:
        raise RuntimeError(f"no artifact with key {key!r} on {api}")
    return str(found[0]["id"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "prefect" / "artifacts.png")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="espada-artifacts-"))
    port = free_port()
    api = f"http://127.0.0.1:{port}/api"
    env = dict(
        os.environ,
        PREFECT_HOME=str(work / "prefect"),
        PREFECT_SERVER_ANALYTICS_ENABLED="false",
        PREFECT_UI_API_URL=api,
        DVC_NO_ANALYTICS="1",
        PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
    )
    server = subprocess.Popen(
        [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        wait_http(f"{api}/health")
        project = work / "project"
        shutil.copytree(ROOT / "flows", project / "flows")
        shutil.copytree(ROOT / "tasks", project / "tasks")
        (project / ".git").mkdir()
        (project / "params.yaml").write_text("sample:\n  episodes: 2\n")
        proc = subprocess.run(
            [str(BIN / "espada"), "run", "--json", "--no-dvc"],
            cwd=project,
            env={**env, "PREFECT_API_URL": api, "PYTHONPATH": str(project)},
            capture_output=True,
            text=True,
            check=True,
        )
        run_id = json.loads(proc.stdout)["run_id"]
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service

        opts = webdriver.ChromeOptions()
        opts.binary_location = "/usr/bin/chromium"
        for flag in (
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--window-size=1500,1100",
            f"--user-data-dir={work / 'chromium'}",
        ):
            opts.add_argument(flag)
        driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=opts)
        try:
            from selenium.webdriver.common.by import By

            driver.get(f"http://127.0.0.1:{port}/runs/flow-run/{run_id}")

            def click(xpath: str, timeout: float = 30) -> None:
                deadline = time.monotonic() + timeout
                while time.monotonic() < deadline:
                    found = [e for e in driver.find_elements(By.XPATH, xpath) if e.is_displayed()]
                    if found:
                        found[0].click()
                        return
                    time.sleep(0.3)

            click("//button[normalize-space()='Skip']", 15)  # the UI's community sign-up dialog
            click("//button[normalize-space()='Dismiss']", 5)  # its V1/V2 banner
            time.sleep(3)  # the run graph with each task's artifacts
            args.out.parent.mkdir(parents=True, exist_ok=True)
            driver.save_screenshot(str(args.out.with_name(args.out.stem + "-graph.png")))
            # the run summary artifact (keyed espada-run-<project>-<data folder>: its history lists every run of it)
            driver.get(f"http://127.0.0.1:{port}/artifacts/artifact/{artifact_id(api, 'espada-run-')}")
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and "key figures" not in driver.page_source:
                time.sleep(0.5)
            time.sleep(2)
            driver.save_screenshot(str(args.out))
            driver.get(
                f"http://127.0.0.1:{port}/artifacts/artifact/{artifact_id(api, 'espada-propagate-episodes')}"
            )
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and "dtw_cost" not in driver.page_source:
                time.sleep(0.5)
            time.sleep(2)
            driver.save_screenshot(str(args.out.with_name(args.out.stem + "-table.png")))
        finally:
            driver.quit()
        print(f"flow run {run_id}: {args.out}")
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
