"""Flow-level ``espada`` commands: ``run``, ``flow``, ``lineage``, ``report``, ``serve``, ``dvc-yaml``.

Registered on :data:`flows.cli.app` when :mod:`flows.cli` is imported. Prefect is imported only inside
the commands that start a flow, after the environment defaults below are in place and after
``params.yaml`` has been validated, so a bad parameter is reported before any server starts.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from flows.cli import USER_ERRORS, OutOpt, ParamsOpt, app, console, fail, load, run_guarded, stage_app
from flows.stages import ORDER, SPECS

ProjectOpt = Annotated[
    Path, typer.Option("--project", help="Project root (params.yaml, dvc.yaml, .espada-cache/).")
]
RunnerOpt = Annotated[str, typer.Option("--runner", help="Task runner: threads, processes, dask or ray.")]
WorkersOpt = Annotated[
    int, typer.Option("--workers", min=1, help="Parallel task slots (threads/processes/Dask workers).")
]
ShardsOpt = Annotated[
    int, typer.Option("--shards", min=1, help="Episode shards for stages that fan out (propagate).")
]
DaskOpt = Annotated[
    str | None, typer.Option("--dask-address", help="Existing Dask scheduler, e.g. tcp://host:8786.")
]
WaitOpt = Annotated[
    float, typer.Option("--wait", help="Seconds to wait for another run holding the data folder.")
]

EXIT_BUSY = 3


def prefect_env(project: Path) -> None:
    """Environment defaults for Prefect and DVC (set before Prefect is imported)."""
    os.environ.setdefault("PREFECT_HOME", str(Path(project).resolve() / ".prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # A fresh PREFECT_HOME migrates its database first; 20 s (the default) is not enough on a busy machine.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("DVC_NO_ANALYTICS", "1")
    logging.getLogger("httpx").setLevel(logging.WARNING)


def _params_path(project: Path, params: Path | None) -> Path | None:
    if params is not None:
        return params
    default = Path(project) / "params.yaml"
    return default if default.is_file() else None


def _runner(kind: str, workers: int, dask_address: str | None) -> Any:
    from flows.runners import RunnerUnavailable, make_task_runner

    try:
        runner = make_task_runner(kind, workers=workers, dask_address=dask_address)
    except (RunnerUnavailable, ValueError) as exc:
        fail(exc)
    if kind in ("processes", "dask") and not os.environ.get("PREFECT_API_URL"):
        _share_temporary_server()
    return runner


def _share_temporary_server() -> None:
    """Start this process's temporary Prefect server now and name it in the environment.

    Worker processes (a process pool, Dask workers) inherit the environment: without this each would
    start a temporary server of its own, slowly, and leave it behind.
    """
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return
    server = SubprocessASGIServer()
    server.start()
    os.environ["PREFECT_API_URL"] = server.api_url


def _print_stages(stages: list[dict[str, Any]]) -> None:
    table = Table("stage", "state", "wall s", "in stage s", "overhead s", "rows / reason")
    for s in stages:
        fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
        rows = ", ".join(f"{k}={v}" for k, v in (s.get("rows") or {}).items())
        table.add_row(
            s["stage"],
            s["state"],
            fmt(s.get("seconds")),
            fmt(s.get("stage_seconds")),
            fmt(s.get("overhead")),
            s.get("reason") or rows,
        )
    Console(stderr=True).print(table)


@stage_app.command("sample")
def stage_sample(out: OutOpt, params: ParamsOpt = None) -> None:
    """The simulated sample from params.yaml's sample section (what dvc.yaml and `espada run` call)."""
    p = load(params)
    man = run_guarded(SPECS["sample"].call, {}, out, SPECS["sample"].sections(p))
    console.print(f"sample: {man.metrics.get('episodes')} episodes -> {out}")


@app.command()
def run(
    dataset: Annotated[
        Path | None, typer.Option("--dataset", help="A user LeRobot dataset (default: the simulated sample).")
    ] = None,
    data: Annotated[
        Path | None, typer.Option("--data", help="Data folder (default data/, or data/<dataset name>/).")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (default: the project's).")
    ] = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    wait: WaitOpt = 0.0,
    no_dvc: Annotated[bool, typer.Option("--no-dvc", help="Do not record the outputs with DVC.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the run record as JSON on stdout.")] = False,
) -> None:
    """The whole pipeline in one Prefect flow: sample -> tracks -> relations -> seed_labels -> propagate -> compile."""
    t0 = time.time()
    prefect_env(project)
    params_path = _params_path(project, params)
    load(params_path)  # exits 2 naming the key, before any stage or server starts
    from flows.pipeline import RunConfig
    from flows.publish import DataFolderBusy, data_lock

    cfg = RunConfig.make(
        project,
        data and data.resolve(),
        params_path and params_path.resolve(),
        dataset and dataset.resolve(),
        shards,
        not no_dvc,
        wait,
    )
    if cfg.dataset is not None and not (cfg.dataset / "meta" / "info.json").is_file():
        fail(FileNotFoundError(f"{cfg.dataset}: not a LeRobot dataset (no meta/info.json)"))
    try:
        with data_lock(cfg.data, wait):
            task_runner = _runner(runner, workers, dask_address)
            from flows.dvc import DvcError
            from flows.pipeline import pipeline_flow

            t_flow = time.time()
            try:
                record = pipeline_flow.with_options(task_runner=task_runner)(
                    project=str(cfg.project),
                    dataset=str(cfg.dataset) if cfg.dataset else None,
                    data=str(cfg.data),
                    params=str(cfg.params_path) if cfg.params_path else None,
                    shards=shards,
                    record_dvc=not no_dvc,
                    wait=wait,
                )
            except (*USER_ERRORS, DvcError) as exc:
                fail(exc)
    except DataFolderBusy as exc:
        console.print(f"[bold red]busy:[/] {exc}")
        raise typer.Exit(EXIT_BUSY) from None
    done = time.time()
    timing = {
        "process_to_command": round(t0 - record["process_started"], 3),
        "command_to_flow_call": round(t_flow - t0, 3),
        "prefect_startup": round(record["started"] - t_flow, 3),
        "flow_body": round(record["finished"] - record["started"], 3),
        "flow_shutdown": round(done - record["finished"], 3),
        "total": round(done - record["process_started"], 3),
    }
    record["timing"] = timing
    Path(record["record"]).write_text(json.dumps(record, indent=2, default=str))
    _print_stages(record["stages"])
    dvc = record["dvc"]
    console.print(
        f"run {record['run_id'][:8]}: {timing['total']:.1f} s in all = python start and imports "
        f"{timing['process_to_command'] + timing['command_to_flow_call']:.1f} s + Prefect start-up "
        f"{timing['prefect_startup']:.1f} s + stages {timing['flow_body']:.1f} s + shutdown "
        f"{timing['flow_shutdown']:.1f} s; dvc: {'recorded' if dvc['recorded'] else dvc['reason']}; "
        f"record {record['record']}"
    )
    if as_json:
        sys.stdout.write(json.dumps(record, indent=2, default=str) + "\n")


@app.command("flow")
def flow_cmd(
    stage: Annotated[str, typer.Argument(help=f"One of: {', '.join(ORDER)}.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder of the stage.")],
    dataset: Annotated[Path | None, typer.Option("--dataset")] = None,
    tracks: Annotated[Path | None, typer.Option("--tracks")] = None,
    relations: Annotated[Path | None, typer.Option("--relations")] = None,
    seed_labels: Annotated[Path | None, typer.Option("--seed-labels")] = None,
    labels: Annotated[
        Path | None, typer.Option("--labels", help="propagate folder (compile's input).")
    ] = None,
    params: Annotated[Path | None, typer.Option("--params")] = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    wait: WaitOpt = 0.0,
) -> None:
    """One stage as its own Prefect flow (cached like in `espada run`; propagate fans out over shards)."""
    if stage not in SPECS:
        fail(ValueError(f"unknown stage {stage!r}; stages: {', '.join(ORDER)}"))
    prefect_env(project)
    params_path = _params_path(project, params)
    load(params_path)
    given = {
        "dataset": dataset,
        "tracks": tracks,
        "relations": relations,
        "seed_labels": seed_labels,
        "propagate": labels,
    }
    inputs = {k: str(v.resolve()) for k, v in given.items() if v is not None}
    task_runner = _runner(runner, workers, dask_address)
    from flows.pipeline import STAGE_FLOWS
    from flows.publish import DataFolderBusy

    try:
        result = STAGE_FLOWS[stage].with_options(task_runner=task_runner)(
            out=str(out.resolve()),
            inputs=inputs,
            params=str(params_path.resolve()) if params_path else None,
            project=str(project),
            shards=shards,
            wait=wait,
        )
    except DataFolderBusy as exc:
        console.print(f"[bold red]busy:[/] {exc}")
        raise typer.Exit(EXIT_BUSY) from None
    except USER_ERRORS as exc:
        fail(exc)
    _print_stages([result])


@app.command("lineage")
def lineage_cmd(
    path: Annotated[Path, typer.Argument(help="A stage output folder or a file inside one.")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
    verify_: Annotated[
        bool, typer.Option("--verify", help="Recompute every hash; exit 1 at the first drift.")
    ] = False,
) -> None:
    """The chain of stages back to the raw dataset: hashes, params, code version, backend, inputs, times."""
    from flows.lineage import LineageError, lineage, verify

    try:
        nodes = lineage(path)
    except (LineageError, FileNotFoundError) as exc:
        fail(exc)
    drifts = verify(nodes) if verify_ else []
    if as_json:
        doc: dict[str, Any] = {"chain": [n.to_json() for n in nodes]}
        if verify_:
            doc["drift"] = [str(d) for d in drifts]
        sys.stdout.write(json.dumps(doc, indent=2, default=str) + "\n")
    else:
        out = Console(soft_wrap=True, highlight=False)
        for n in nodes:
            d = n.to_json()
            out.print(f"[bold]{d['stage']}[/]  {d['path']}  sha256 {d['sha256'][:16]}")
            if n.manifest is None:
                continue
            m = n.manifest
            out.print(f"  code: git {m.git_commit or '?'}  stage code {m.code_sha256[:16]}")
            out.print(f"  params: {json.dumps(m.params, sort_keys=True)}")
            if m.backend:
                out.print(f"  backend: {json.dumps(m.backend, sort_keys=True, default=str)}")
            for i in m.inputs:
                out.print(f"  input {i.name}: {i.path}  sha256 {i.sha256[:16]}")
            for o in m.outputs:
                rows = f"  rows {o.rows}" if o.rows is not None else ""
                out.print(f"  output {o.path}  sha256 {o.sha256[:16]}{rows}")
            started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(m.started))
            out.print(f"  time: {started}, {m.finished - m.started:.2f} s")
    if verify_:
        if drifts:
            console.print(
                f"[bold red]drift:[/] {drifts[0]}"
                + (f" (and {len(drifts) - 1} more)" if len(drifts) > 1 else "")
            )
            raise typer.Exit(1)
        console.print(f"verified: {len(nodes)} artefact(s), every hash matches")


@app.command("report")
def report_cmd(
    run_record: Annotated[
        Path | None, typer.Option("--run", help="Run record (DATA/.runs/*.json); default the latest.")
    ] = None,
    data: Annotated[Path, typer.Option("--data", help="Data folder whose latest run to report.")] = Path(
        "data"
    ),
    out: Annotated[
        Path | None, typer.Option("--out", help="HTML file (default reports/run-<id>.html).")
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Episodes to draw (seeds, then worst-aligned).")
    ] = 12,
) -> None:
    """A self-contained HTML page of one run: what ran and cost, label timelines, speed-up and K', lineage."""
    from flows.report import latest_run, render_report

    try:
        record = run_record or latest_run(data)
        run_id = json.loads(Path(record).read_text())["run_id"]
        target = out or Path("reports") / f"run-{run_id[:8]}.html"
        path = render_report(record, target, max_episodes=episodes)
    except USER_ERRORS as exc:
        fail(exc)
    console.print(f"report: {path}")


@app.command("serve")
def serve_cmd(
    cron: Annotated[str | None, typer.Option("--cron", help='Cron schedule, e.g. "0 3 * * *".')] = None,
    interval: Annotated[float | None, typer.Option("--interval", help="Run every SECONDS instead.")] = None,
    name: Annotated[str, typer.Option("--name", help="Deployment name.")] = "espada-scheduled",
    dataset: Annotated[Path | None, typer.Option("--dataset")] = None,
    data: Annotated[Path | None, typer.Option("--data")] = None,
    params: Annotated[Path | None, typer.Option("--params")] = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    no_dvc: Annotated[bool, typer.Option("--no-dvc")] = False,
) -> None:
    """Serve the pipeline as a scheduled deployment against a Prefect server (PREFECT_API_URL)."""
    if (cron is None) == (interval is None):
        fail(ValueError("give exactly one of --cron EXPR or --interval SECONDS"))
    prefect_env(project)
    if not os.environ.get("PREFECT_API_URL"):
        fail(
            RuntimeError(
                "espada serve needs a Prefect server (the per-process temporary one cannot schedule runs): start one "
                "with `prefect server start --host 127.0.0.1 --port 4200` and export "
                "PREFECT_API_URL=http://127.0.0.1:4200/api"
            )
        )
    params_path = _params_path(project, params)
    load(params_path)
    _runner(runner, workers, dask_address)  # fail now, not in the first scheduled run
    from flows.serve import serve_pipeline

    root = Path(project).resolve()
    parameters = {
        "project": str(root),
        "dataset": str(dataset.resolve()) if dataset else None,
        "data": str(data.resolve()) if data else None,
        "params": str(params_path.resolve()) if params_path else None,
        "shards": shards,
        "record_dvc": not no_dvc,
        "wait": None,
    }
    serve_pipeline(
        name,
        cron=cron,
        interval=interval,
        parameters=parameters,
        runner=runner,
        workers=workers,
        dask_address=dask_address,
    )


@app.command("dvc-yaml")
def dvc_yaml_cmd(
    params: Annotated[Path | None, typer.Option("--params")] = None,
    project: ProjectOpt = Path("."),
    check: Annotated[
        bool, typer.Option("--check", help="Exit 1 if dvc.yaml differs from what would be written.")
    ] = False,
) -> None:
    """Write dvc.yaml from the stage table and params.yaml (one DVC stage per pipeline stage that applies)."""
    from flows.dvc import render_dvc_yaml

    params_path = _params_path(project, params)
    text = render_dvc_yaml(load(params_path))
    target = Path(project) / "dvc.yaml"
    if check:
        if not target.is_file() or target.read_text() != text:
            console.print(
                f"[bold red]stale:[/] {target} differs from `espada dvc-yaml` output; regenerate it"
            )
            raise typer.Exit(1)
        console.print(f"{target}: up to date")
        return
    target.write_text(text)
    console.print(f"wrote {target}")


# `espada studio`: the label studio's command lives in its own package.
from flows.studio.command import register as _register_studio  # noqa: E402

_register_studio(app)
