"""The body of ``espada studio`` (:mod:`flows.cli` registers it)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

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
) -> None:
    """A local web app to see, correct and seed the labels, and propagate them from the page."""
    from flows.cli_common import console, fail
    from flows.studio.propagate import prefect_environment, start_prefect_server
    from flows.studio.server import make_server
    from flows.studio.sources import StudioPaths
    from tasks.errors import EspadaError

    prefect_environment(project)
    try:
        paths = StudioPaths.make(dataset, labels, data, project, params, truth)
        server = make_server(paths, port, shards)
    except (EspadaError, OSError) as exc:
        fail(exc)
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
    console.print(
        f"studio: {paths.dataset} ({len(server.studio.lengths)} episodes), labels in {paths.labels}\n"
        f"open {server.url}  (Ctrl+C stops)"
    )
    if open_browser:
        import webbrowser

        webbrowser.open(server.url)
    try:
        server.serve_forever(poll_interval=0.25)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
        done.set()
        warmer.join(timeout=20)
