"""The body of ``espada studio`` (:mod:`flows.cli` registers it)."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from flows.studio.jobs import JobQueue

log = logging.getLogger(__name__)


def studio_cmd(
    dataset: Annotated[
        str, typer.Option("--dataset", help="LeRobot dataset folder (v2.1 or v3.0) or hub id on disk.")
    ],
    labels: Annotated[
        Path | None, typer.Option("--labels", help="Folder for a person's labels (default DATA/labels).")
    ] = None,
    port: Annotated[
        int, typer.Option("--port", min=0, max=65535, help="Port on 127.0.0.1 (0: any free one).")
    ] = 8765,
    data: Annotated[
        Path | None,
        typer.Option(
            "--data", help="The pipeline's data folder to read stage outputs from (default as espada run)."
        ),
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (default: the project's).")
    ] = None,
    project: Annotated[
        Path, typer.Option("--project", help="Project root (params.yaml, .espada-cache/).")
    ] = Path("."),
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth",
            help="Reference labels to show (segments .csv/.json/.parquet; default sim/phases.parquet).",
        ),
    ] = None,
    shards: Annotated[int, typer.Option("--shards", min=1, help="Episode shards of the propagate flow.")] = 4,
    open_browser: Annotated[
        bool, typer.Option("--open/--no-open", help="Open the page in a browser.")
    ] = False,
    token: Annotated[
        str | None,
        typer.Option(
            "--token",
            envvar="ESPADA_STUDIO_TOKEN",
            help="Access token instead of a random one (the environment keeps it out of `ps`).",
        ),
    ] = None,
    no_token: Annotated[
        bool,
        typer.Option(
            "--no-token",
            help="No access token: any account on this machine can read and change the labels.",
        ),
    ] = False,
) -> None:
    """A local web app to see, correct and seed the labels, and propagate them from the page."""
    from flows.cli_common import console, fail
    from flows.studio.propagate import prefect_environment, start_prefect_server
    from flows.studio.server import make_server
    from flows.studio.sources import StudioPaths
    from tasks.errors import EspadaError

    if no_token and token is not None:
        fail("--token and --no-token contradict each other: pass one")
    if token is not None and len(token) < 8:
        fail("--token: give at least 8 characters (or leave it out for a random one)")
    prefect_environment(project)
    try:
        paths = StudioPaths.make(dataset, labels, data, project, params, truth)
        server = make_server(paths, port, shards, None if no_token else (token or ""))
    except (EspadaError, OSError) as exc:
        fail(exc)
    for p in server.studio.swept:
        console.print(f"studio: removed {p} (left by a studio stopped mid-save)")
    import threading

    done = threading.Event()

    def warm() -> None:
        # Started here and kept until the studio stops: the server dies with the thread that starts it.
        try:
            stop = start_prefect_server()
        except Exception as exc:  # the first propagate starts it instead
            log.warning("could not start Prefect's temporary server early: %s", exc)
            return
        done.wait()
        if stop is not None:
            stop()

    warmer = threading.Thread(target=warm, name="prefect-server", daemon=True)
    warmer.start()
    if no_token:
        console.print("[bold yellow]warning:[/] --no-token: any account on this machine can use this studio")
    console.print(
        f"studio: {paths.dataset} ({len(server.studio.lengths)} episodes), labels in {paths.labels}\n"
        f"open {server.page_url()}  (Ctrl+C stops)",
        soft_wrap=True,
        highlight=False,
    )
    if open_browser:
        import webbrowser

        webbrowser.open(server.page_url())
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        done.set()
        warmer.join(timeout=20)
    abandon_running_job(server.studio.jobs)


def abandon_running_job(jobs: JobQueue, exit_now: Callable[[int], object] = os._exit) -> bool:
    """Ctrl+C stops the studio now, not when a background job ends: a running job (scoring coverage
    over a large dataset, a propagate run) is abandoned. It publishes only whole outputs (atomic
    writes, and the stage contract's staging folders, swept on the next run), and a person's labels
    were saved before their request returned, so nothing half-written is left. Without this, the
    interpreter's exit would wait for the job's worker threads."""
    job = jobs.running()
    if job is None:
        return False
    from flows.cli_common import console

    console.print(
        f"studio: stopped while {job.kind} was running; that job is abandoned, nothing it wrote is half-written"
    )
    sys.stdout.flush()
    sys.stderr.flush()
    exit_now(0)
    return True
