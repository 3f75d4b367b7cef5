"""``espada server start|stop|status``: a long-lived Prefect server of the project, on loopback.

    espada server start [--port 4200]   # a real `prefect server start` on 127.0.0.1, in the background
    espada run                          # finds it and reports to it: no server to start, no PREFECT_API_URL
    espada server status                # URL, pid, whether it answers
    espada server stop

The server runs with the project's ``PREFECT_HOME`` (``.prefect/``, its database included) and records
where it listens in ``.prefect/espada-server.json`` (URL, pid, port, start time). ``espada run`` and
``espada flow`` read that file (:func:`running_server_url`) when ``PREFECT_API_URL`` is not set, and
use the server only when its process is alive and ``/api/health`` answers; otherwise they start the
per-process temporary server as before (:func:`flows.commands.start_temporary_server`). Nothing here
imports Prefect: the liveness check is one HTTP request.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from flows.cli_common import console, fail
from tasks.atomic import atomic_path
from tasks.errors import EspadaError

STATE_FILE = "espada-server.json"
LOG_FILE = "espada-server.log"
HOST = "127.0.0.1"

server_app = typer.Typer(no_args_is_help=True, help="A Prefect server for this project, reused by runs.")

ProjectOpt = Annotated[Path, typer.Option("--project", help="Project root (its .prefect/ holds the server).")]


class ServerError(EspadaError, RuntimeError):
    """The project's Prefect server could not be started or stopped."""


def prefect_home(project: Path) -> Path:
    """The project-local ``PREFECT_HOME`` (what :func:`flows.commands.prefect_env` sets by default)."""
    return Path(os.environ.get("PREFECT_HOME") or Path(project).resolve() / ".prefect")


def state_path(project: Path) -> Path:
    return prefect_home(project) / STATE_FILE


def read_state(project: Path) -> dict[str, Any] | None:
    """The recorded server (``url``, ``pid``, ``port``, ``started``), or ``None`` when none is recorded."""
    path = state_path(project)
    try:
        state = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise ServerError(f"{path}: unreadable server state ({exc}); remove it and start again") from exc
    if not isinstance(state, dict) or not {"url", "pid", "port"} <= set(state):
        raise ServerError(f"{path}: expected keys url, pid and port; remove it and start again")
    return state


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process holds that pid now
        return False
    return True


def answers(url: str, timeout: float = 2.0) -> bool:
    """Whether the Prefect API at ``url`` (``http://host:port/api``) answers its health check."""
    import urllib.error
    import urllib.request  # http.client, ssl, email: not for every espada command's start

    try:
        with urllib.request.urlopen(f"{url}/health", timeout=timeout) as response:
            return bool(response.status == 200)
    except (urllib.error.URLError, OSError, ValueError):
        return False


def running_server_url(project: Path) -> str | None:
    """The API URL of the project's running server, or ``None`` (none recorded, dead, or not answering)."""
    try:
        state = read_state(project)
    except ServerError:
        return None
    if state is None or not pid_alive(int(state["pid"])):
        return None
    return str(state["url"]) if answers(str(state["url"])) else None


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((HOST, 0))
        return int(s.getsockname()[1])


def start_server(project: Path, port: int | None = None, timeout: float = 300.0) -> dict[str, Any]:
    """Start ``prefect server start`` on loopback in its own session, wait until it answers, record it.

    Returns the state written; an already running server is returned as it is."""
    state = read_state(project)
    if state is not None and running_server_url(project):
        return {**state, "reused": True}
    home = prefect_home(project)
    home.mkdir(parents=True, exist_ok=True)
    port = port or free_port()
    url = f"http://{HOST}:{port}/api"
    if answers(url, timeout=1.0):
        raise ServerError(
            f"port {port} on {HOST} already serves a Prefect API that this project did not start"
        )
    env = dict(os.environ, PREFECT_HOME=str(home), PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.pop("PREFECT_API_URL", None)
    prefect = Path(sys.executable).with_name("prefect")
    cmd = [str(prefect) if prefect.is_file() else "prefect", "server", "start", "--host", HOST]
    cmd += ["--port", str(port), "--no-ui", "--analytics-off"]
    with open(home / LOG_FILE, "ab") as log_file:
        proc = subprocess.Popen(
            cmd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # outlives this command; `espada server stop` ends its group
        )
    deadline = time.monotonic() + timeout
    while not answers(url):
        if proc.poll() is not None:
            raise ServerError(
                f"prefect server exited with code {proc.returncode} before answering; see {home / LOG_FILE}"
            )
        if time.monotonic() > deadline:
            _end_group(proc.pid)
            raise ServerError(
                f"prefect server did not answer on {url} within {timeout:.0f} s; see {home / LOG_FILE}"
            )
        time.sleep(0.5)
    state = {"url": url, "pid": proc.pid, "port": port, "started": time.time(), "home": str(home)}
    with atomic_path(state_path(project)) as tmp:
        tmp.write_text(json.dumps(state, indent=2) + "\n")
    return state


def _end_group(pid: int, grace: float = 30.0) -> None:
    """SIGTERM the server's process group (uvicorn and its services), SIGKILL after ``grace`` seconds."""
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + grace
    while time.monotonic() < deadline:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)  # our child when started by this process (tests)
            if done:
                return
        except ChildProcessError:
            pass
        if not pid_alive(pid):
            return
        time.sleep(0.2)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGKILL)


def stop_server(project: Path) -> dict[str, Any] | None:
    """Stop the recorded server (if its process still runs) and forget it; returns what was recorded."""
    state = read_state(project)
    if state is None:
        return None
    if pid_alive(int(state["pid"])):
        _end_group(int(state["pid"]))
    state_path(project).unlink(missing_ok=True)
    return state


@server_app.command("start")
def start_cmd(
    project: ProjectOpt = Path("."),
    port: Annotated[
        int | None, typer.Option("--port", help="Port on 127.0.0.1 (default: a free one).")
    ] = None,
    timeout: Annotated[float, typer.Option("--timeout", help="Seconds to wait for it to answer.")] = 300.0,
) -> None:
    """Start the project's Prefect server in the background; later `espada run`s report to it."""
    try:
        state = start_server(project, port, timeout)
    except ServerError as exc:
        fail(exc)
    word = "already running" if state.get("reused") else "started"
    console.print(
        f"Prefect server {word}: {state['url']} (pid {state['pid']}); stop it with `espada server stop`"
    )


@server_app.command("stop")
def stop_cmd(project: ProjectOpt = Path(".")) -> None:
    """Stop the project's Prefect server."""
    try:
        state = stop_server(project)
    except ServerError as exc:
        fail(exc)
    if state is None:
        console.print("no Prefect server recorded for this project")
    else:
        console.print(f"Prefect server stopped: {state['url']} (pid {state['pid']})")


@server_app.command("status")
def status_cmd(
    project: ProjectOpt = Path("."),
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Whether the project's Prefect server runs and answers (exit 1 when it does not)."""
    try:
        state = read_state(project)
    except ServerError as exc:
        fail(exc)
    url = running_server_url(project)
    doc = {**(state or {}), "running": url is not None}
    if as_json:
        print(json.dumps(doc))
    elif state is None:
        console.print("no Prefect server recorded for this project (start one with `espada server start`)")
    elif url is None:
        console.print(f"Prefect server recorded at {state['url']} (pid {state['pid']}) is not answering")
    else:
        console.print(f"Prefect server running: {url} (pid {state['pid']})")
    if url is None:
        raise typer.Exit(1)
