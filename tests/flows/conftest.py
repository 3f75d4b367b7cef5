"""Fixtures for the flow tests: one real Prefect server per session, a tiny simulated sample, project copies.

The server (``prefect server start`` on a free 127.0.0.1 port, ``PREFECT_HOME`` in a temporary folder)
serves every flow run of the session: in-process flows, ``espada`` subprocesses and the scheduled
deployment of the serve test, so no test pays for a per-process temporary server. It is stopped by
its pid at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
ESPADA = str(VENV_BIN / "espada")
DVC = str(VENV_BIN / "dvc")

# Before anything imports Prefect: a private home, no analytics, DVC quiet.
_HOME = Path(tempfile.mkdtemp(prefix="espada-prefect-"))
os.environ["PREFECT_HOME"] = str(_HOME)
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ["PREFECT_SERVER_UI_ENABLED"] = "false"
os.environ["DVC_NO_ANALYTICS"] = "1"
os.environ.setdefault("MUJOCO_GL", "egl")

BASE_PARAMS = (ROOT / "params.yaml").read_text()
"""The repository's params.yaml as it was when the session started (others may edit the tree)."""

TINY_PARAMS = {"sample": {"episodes": 2}}
"""Overrides of params.yaml for the tests' sample: two episodes keep every end-to-end run short."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def api(url: str, path: str, body: dict | None = None, timeout: float = 10) -> object:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(
        f"{url}{path}",
        data=data,
        method="POST" if body is not None else "GET",
        headers={"content-type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read() or b"null")


def stop_group(proc: subprocess.Popen[Any], timeout: float = 20) -> None:
    """Stop a process started with ``start_new_session`` and its children, by its process group id
    (a bounded wait on its exit, then SIGKILL)."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=timeout)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)


@pytest.fixture(scope="session")
def prefect_server() -> Iterator[str]:
    """A real Prefect API server for the whole session; yields its API URL."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    port = free_port()
    url = f"http://127.0.0.1:{port}/api"
    env = dict(os.environ, PREFECT_SERVER_SERVICES_SCHEDULER_LOOP_SECONDS="2")
    log = open(_HOME / "server.log", "wb")  # noqa: SIM115 (closed at teardown)
    proc = subprocess.Popen(
        [str(VENV_BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    deadline = time.monotonic() + 180
    while True:
        try:
            api(url, "/health", timeout=2)
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                stop_group(proc)
                log.close()
                pytest.fail(
                    f"prefect server did not start on {url}; log: {(_HOME / 'server.log').read_text()[-2000:]}"
                )
            time.sleep(0.5)
    os.environ["PREFECT_API_URL"] = url  # for subprocesses and Dask workers
    try:
        with temporary_settings(updates={PREFECT_API_URL: url}):
            yield url
    finally:
        try:
            _drain_prefect_workers()
        finally:  # the server is stopped whatever the drain does
            os.environ.pop("PREFECT_API_URL", None)
            stop_group(proc)
        log.close()


def _drain_prefect_workers() -> None:
    """Flush Prefect's background log and event senders while the server is still up."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    APILogWorker.drain_all(timeout=10)
    EventsWorker.drain_all(timeout=10)


def project_env(cwd: Path, extra: dict[str, str] | None = None) -> dict[str, str]:
    """This venv first on PATH (dvc.yaml's commands call `espada`); in a project copy, its own code.

    ``PYTHONPATH`` puts the copy's ``flows``/``tasks`` ahead of the editable install, so a test runs the
    code snapshot it copied (and that dvc.yaml's code dependencies hash) while others edit the tree.
    """
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    if (Path(cwd) / "flows" / "pipeline.py").is_file():
        env["PYTHONPATH"] = str(Path(cwd).resolve())
    env.update(extra or {})
    return env


def run_cli(
    *args: str, cwd: Path, timeout: float = 300, check: bool = True, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """``espada ARGS`` in ``cwd`` (see :func:`project_env`)."""
    full_env = project_env(cwd, env)
    proc = subprocess.run(
        [ESPADA, *args], cwd=cwd, env=full_env, capture_output=True, text=True, timeout=timeout, check=False
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"espada {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr[-6000:]}"
        )
    # Prefect's log records reach the server before it stops (never a flush against a closed port)
    assert "Error logging to API" not in proc.stderr, f"espada {' '.join(args)}: {proc.stderr[-3000:]}"
    return proc


def run_dvc(*args: str, cwd: Path, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [DVC, *args],
        cwd=cwd,
        env=project_env(cwd),
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )
    if proc.returncode != 0:
        raise AssertionError(
            f"dvc {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr[-6000:]}"
        )
    return proc


def write_params(path: Path, overrides: dict) -> None:
    """The session's base params.yaml with ``overrides`` merged into its sections."""
    import yaml

    doc = yaml.safe_load(BASE_PARAMS)
    for section, values in overrides.items():
        doc.setdefault(section, {}).update(values)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def make_project(dest: Path, overrides: dict | None = None, source: Path = ROOT) -> Path:
    """A git repository holding the project's files, tiny params, DVC initialised.

    From the working tree (tracked and untracked files git does not ignore), or from the tracked
    files of another project copy (``source``), so several copies share one code snapshot.
    """
    listing = ["git", "ls-files", "-co", "--exclude-standard"] if source == ROOT else ["git", "ls-files"]
    files = subprocess.run(listing, cwd=source, capture_output=True, text=True, check=True).stdout.split()
    dest.mkdir(parents=True)
    for rel in files:
        src = source / rel
        if not src.is_file() or rel.startswith(("benchmarks/data", "data/", "tests/data/")):
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / rel)
    write_params(dest / "params.yaml", overrides if overrides is not None else TINY_PARAMS)
    git = ["git", "-c", "user.email=test@espada", "-c", "user.name=test"]
    subprocess.run([*git, "init", "-q"], cwd=dest, check=True)
    subprocess.run([*git, "add", "-A"], cwd=dest, check=True)
    subprocess.run([*git, "commit", "-qm", "project copy"], cwd=dest, check=True)
    assert (dest / ".dvc" / "config").is_file(), "the repository's .dvc/config is missing (dvc init)"
    return dest


def copy_project(source: Path, dest: Path) -> Path:
    """A project of its own holding ``source``'s code, params, outputs, ``dvc.lock`` and DVC cache: a test
    that changes a project changes its copy, so no test depends on what another did first."""
    root = make_project(dest, source=source)
    shutil.copy2(source / "params.yaml", root / "params.yaml")
    for rel in ("data", ".dvc/cache", ".espada-cache"):
        if (source / rel).is_dir():
            shutil.copytree(source / rel, root / rel, dirs_exist_ok=True, symlinks=True)
    if (source / "dvc.lock").is_file():
        shutil.copy2(source / "dvc.lock", root / "dvc.lock")
    return root


@pytest.fixture(scope="session")
def user_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small state-only LeRobot v3.0 dataset without simulator ground truth (a "user" dataset)."""
    from tests.factories import make_v3_dataset

    return make_v3_dataset(tmp_path_factory.mktemp("user") / "mine", lengths=[60, 75, 70], dim=4)


@pytest.fixture(scope="session")
def project_a(tmp_path_factory: pytest.TempPathFactory, prefect_server: str) -> tuple[Path, dict]:
    """A project copy after one clean ``espada run`` (the whole pipeline on the tiny sample)."""
    root = make_project(tmp_path_factory.mktemp("a") / "project")
    proc = run_cli("run", "--json", cwd=root, timeout=600)
    return root, json.loads(proc.stdout)


@pytest.fixture
def project_a_copy(tmp_path: Path, project_a: tuple[Path, dict]) -> tuple[Path, dict]:
    """A copy of project A (code, outputs, dvc.lock) for one test to change; the record of A's run."""
    return copy_project(project_a[0], tmp_path / "project"), project_a[1]


def parquet_tables(data: Path) -> dict[str, object]:
    """Every Parquet table in the stage folders of ``data`` (temp areas and run records left out)."""
    import pyarrow.parquet as pq

    out = {}
    for f in sorted(data.glob("0*/**/*.parquet")):
        out[str(f.relative_to(data))] = pq.read_table(f)
    return out
