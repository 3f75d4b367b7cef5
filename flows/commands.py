"""Flow-level ``espada`` commands: ``run``, ``flow`` and ``serve`` (the project-level ones, ``lineage``,
``report``, ``dvc-yaml``, ``push``, ``init``, ``dataset-id`` and ``metrics``, are :mod:`flows.project_commands`,
imported here by name).

Plain functions; :mod:`flows.cli` registers them on the app. Prefect is imported only inside the
commands that start a flow, after ``params.yaml`` has been validated and after the run has been
planned: a bad parameter is reported, and an up-to-date pipeline finishes, before any server starts.
"""

from __future__ import annotations

import importlib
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

from flows.cli_common import (
    DATASET_ALIASES,
    EXIT_BUSY,
    EXTRA_ARGS,
    EpisodesOpt,
    ProjectOpt,
    RevisionOpt,
    WorkersOpt,
    _params_path,
    _resolve,
    console,
    fail,
    guarded,
    load,
    overrides_from,
    parse_episodes,
)
from flows.project_commands import dataset_id_cmd as dataset_id_cmd
from flows.project_commands import dvc_yaml_cmd as dvc_yaml_cmd
from flows.project_commands import init_cmd as init_cmd
from flows.project_commands import lineage_cmd as lineage_cmd
from flows.project_commands import metrics_cmd as metrics_cmd
from flows.project_commands import push_cmd as push_cmd
from flows.project_commands import report_cmd as report_cmd
from tasks.errors import EspadaError, InputError
from tasks.locks import Busy
from tasks.stages import STAGES

log = logging.getLogger(__name__)

RunnerOpt = Annotated[str, typer.Option("--runner", help="Task runner: threads, processes, dask or ray.")]
ShardsOpt = Annotated[
    int, typer.Option("--shards", min=1, help="Episode shards for stages that fan out (propagate, compile).")
]
DaskOpt = Annotated[
    str | None, typer.Option("--dask-address", help="Existing Dask scheduler, e.g. tcp://host:8786.")
]
WaitOpt = Annotated[
    float, typer.Option("--wait", help="Seconds to wait for another run holding the data folder.")
]
DatasetRunOpt = Annotated[
    str | None,
    typer.Option(
        "--dataset",
        *DATASET_ALIASES,
        help="A user LeRobot dataset, folder or hub repo id (default: the simulated sample).",
    ),
]


def prefect_env(project: Path) -> None:
    """Environment defaults for Prefect and DVC (set before Prefect is imported)."""
    os.environ.setdefault("PREFECT_HOME", str(Path(project).resolve() / ".prefect"))
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    # A fresh PREFECT_HOME migrates its database first; 20 s (the default) is not enough on a busy machine.
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")
    os.environ.setdefault("DVC_NO_ANALYTICS", "1")
    logging.getLogger("httpx").setLevel(logging.WARNING)
    if not os.environ.get("PREFECT_API_URL"):  # `espada server start`'s server, when it answers
        from flows.server_cli import running_server_url

        url = running_server_url(project)
        if url:
            os.environ["PREFECT_API_URL"] = url
            log.info("reusing the project's Prefect server at %s (espada server status)", url)


def _runner(kind: str, workers: int, dask_address: str | None) -> Any:
    from flows.runners import make_task_runner

    return guarded(make_task_runner, kind, workers=workers, dask_address=dask_address)


def start_temporary_server() -> Any:
    """This process's temporary Prefect server, started now and named in ``PREFECT_API_URL``.

    Prefect would start one on the first flow call; starting it here lets worker processes (a process
    pool, Dask workers) inherit its address instead of each starting one, and makes the server die
    with this process even when it is SIGKILLed (``PR_SET_PDEATHSIG``), so no orphaned server is left
    listening on loopback.
    """
    from prefect.settings import PREFECT_API_URL

    if PREFECT_API_URL.value():
        return None
    from flows.server import OrphanSafeServer

    server = OrphanSafeServer()
    server.start()
    os.environ["PREFECT_API_URL"] = server.api_url
    return server


def stop_temporary_server(server: Any) -> None:
    """Send what Prefect still holds for the server (log records, events), then stop it. Stopped first,
    Prefect's flush at interpreter exit retries against a closed port (tens of seconds under load) and
    prints ``--- Error logging to API --- All connection attempts failed``."""
    if server is None:
        return
    for module, name in (
        ("prefect.logging.handlers", "APILogWorker"),
        ("prefect.events.worker", "EventsWorker"),
    ):
        try:
            worker = getattr(importlib.import_module(module), name)
            worker.drain_all(timeout=10)
        except Exception as exc:  # a flush that fails must not fail the run that already finished
            log.debug("could not flush Prefect's %s: %s", name, exc)
    server.stop()


def print_stages(stages: list[dict[str, Any]]) -> None:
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


def run(
    ctx: typer.Context,
    dataset: DatasetRunOpt = None,
    revision: RevisionOpt = None,
    data: Annotated[
        Path | None, typer.Option("--data", help="Data folder (default data/, or data/<dataset name>/).")
    ] = None,
    params: Annotated[
        Path | None, typer.Option("--params", help="params.yaml (default: the project's).")
    ] = None,
    episodes: EpisodesOpt = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    wait: WaitOpt = 0.0,
    no_dvc: Annotated[bool, typer.Option("--no-dvc", help="Do not record the outputs with DVC.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the run record as JSON on stdout.")] = False,
    always_flow: Annotated[
        bool,
        typer.Option(
            "--flow",
            help="Start a Prefect flow run even when every stage is up to date (as when PREFECT_API_URL is set).",
        ),
    ] = False,
) -> None:
    """The whole pipeline in one Prefect flow: sample -> tracks -> relations -> seed_labels -> propagate -> compile.

    Stages whose output folder is up to date (its manifest matches the code, params and inputs,
    whoever computed it: a dvc pull counts) do not run; when none needs to, the run finishes without
    starting Prefect. Parameter overrides: --propagate.rho=0.1 --compile.factors.casual=3 ...
    """
    t0 = time.time()
    prefect_env(project)
    from flows.code_memo import prime

    prime()  # every stage's code hash, without parsing its import closure when the code is unchanged
    overrides = overrides_from(ctx)
    params_path = _params_path(project, params)
    p = load(params_path, overrides)  # exits 2 naming the key, before any stage or server starts
    dataset, revision, episodes, data, declared = _project_dataset(
        project, p, dataset, revision, episodes, data
    )
    root, origin = _resolve(dataset, revision)
    from flows.plan import RunConfig, check_data_folder, plan_run
    from tasks.locks import data_lock

    cfg = RunConfig.make(
        project,
        data and data.resolve(),
        params_path and params_path.resolve(),
        root,
        shards,
        not no_dvc,
        wait,
        parse_episodes(episodes),
        overrides,
        workers,
        origin,
        declared,
    )
    if (user_dataset := cfg.dataset) is not None and not _all_cached(cfg, p):
        # its metadata (empty, binary) before anything is written or started; when every stage is
        # cached, the dataset hashes to what those stages read without error, so the check is moot
        from tasks.dataset.reader import DatasetReader

        guarded(lambda: DatasetReader(user_dataset).episodes)
    guarded(check_data_folder, cfg.data, cfg.dataset)  # before the lock: nothing written before a refusal
    try:
        with data_lock(cfg.data, wait):
            plan = guarded(plan_run, cfg, p)
            if declared and root is not None:
                from flows.layout import SOURCE
                from flows.project import write_source
                from tasks.contract import cache_db

                write_source(cfg.data / SOURCE, root, origin, p, cache_db(cfg.project))
            if cfg.is_dvc_pipeline and cfg.record_dvc:
                from flows.dvc import refresh_dvc_yaml

                refresh_dvc_yaml(cfg.project, p)  # a seed saved by hand, another espada: dvc.yaml follows
            if plan.up_to_date and not always_flow and not os.environ.get("PREFECT_API_URL"):
                record = _no_op_run(cfg, plan, t0)
            else:
                record = _flow_run(cfg, runner, workers, dask_address, t0)
    except Busy as exc:
        fail(exc, EXIT_BUSY)
    print_stages(record["stages"])
    dvc = record["dvc"]
    timing = record["timing"]
    started = (
        f"Prefect start-up {timing['prefect_startup']:.1f} s + "
        if timing.get("prefect_startup") is not None
        else "no Prefect server (nothing to run) + "
    )
    console.print(
        f"run {record['run_id'][:8]}: {timing['total']:.1f} s in all = python start and imports "
        f"{timing['process_to_command'] + timing['command_to_flow_call']:.1f} s + {started}"
        f"stages {timing['flow_body']:.1f} s + shutdown {timing['flow_shutdown']:.1f} s; dvc: "
        f"{'recorded' if dvc['recorded'] else dvc['reason']}; record {record['record']}",
        soft_wrap=True,
        highlight=False,
    )
    _print_train_command(record.get("final"))
    if as_json:
        sys.stdout.write(json.dumps(record, indent=2, default=str) + "\n")


def _all_cached(cfg: Any, p: Any) -> bool:
    """Whether a plan made now, outside the data folder's lock, finds every stage up to date (it reads
    and hashes, writes nothing); any failure counts as "no", and the run then plans again under the lock."""
    from flows.plan import plan_run

    try:
        return plan_run(cfg, p).up_to_date
    except Exception:  # the checks that follow report bad input one line at a time
        return False


def _project_dataset(
    project: Path,
    p: Any,
    dataset: str | None,
    revision: str | None,
    episodes: str | None,
    data: Path | None,
) -> tuple[str | None, str | None, str | None, Path | None, bool]:
    """The run's dataset, revision, episodes and data folder, taking ``params.yaml``'s ``dataset``
    section (``espada init``) for what the command line leaves out; the last value says whether the
    run is exactly that declared dataset and subset (the project's ``dvc.yaml`` pipeline)."""
    ds = p.dataset
    if ds.spec is None:
        return dataset, revision, episodes, data, False
    declared_spec = ds.spec if ds.repo_id else str(Path(project, ds.spec))
    if dataset is None:
        dataset, revision = declared_spec, ds.revision if revision is None else revision
    if episodes is None and dataset == declared_spec:
        episodes = ds.episodes
    default_data = Path(project) / "data" / str(ds.name)
    same = (
        dataset == declared_spec
        and revision == ds.revision
        and parse_episodes(episodes) == parse_episodes(ds.episodes)
        and (data is None or data.resolve() == default_data.resolve())
    )
    if data is None and same:
        data = default_data
    return dataset, revision, episodes, data, same


def _print_train_command(compiled: str | None) -> None:
    """The ``lerobot-train`` (and ``lerobot-eval``) commands for the compiled dataset, as they run here."""
    from flows.lerobot_commands import print_commands

    print_commands(Path(compiled) if compiled else None, console)


def _no_op_run(cfg: Any, plan: Any, t0: float) -> dict[str, Any]:
    """Every stage is up to date: record that, like a flow run would, without starting Prefect."""
    from flows.records import finish_run
    from tasks.contract import CACHED, SKIPPED, StageRun, tidy

    t_body = time.time()
    runs = []
    for s in plan.stages:
        if s.reason is not None:
            runs.append(StageRun(s.stage, SKIPPED, reason=s.reason))
            continue
        tidy(s.prepared.out_dir)
        runs.append(
            StageRun(
                s.stage,
                CACHED,
                s.prepared.out_dir,
                manifest=s.prepared.current,
                tasks=[{"name": s.stage, "state": CACHED}],
            )
        )
    record = finish_run(
        cfg, runs, t_body, "espada-pipeline (up to date, no flow run)", f"local-{os.getpid()}-{int(t0)}"
    )
    console.print("every stage is up to date: nothing to run (no Prefect server started)")
    return _with_timing(record, t0, t_body, None, time.time())


def _with_timing(
    record: dict[str, Any],
    t0: float,
    t_flow: float,
    prefect: float | None,
    done: float,
    server_s: float | None = None,
) -> dict[str, Any]:
    record["timing"] = {
        "process_to_command": round(t0 - record["process_started"], 3),
        "command_to_flow_call": round(t_flow - t0, 3),
        "prefect_startup": None if prefect is None else round(prefect, 3),
        "temporary_server": server_s is not None,
        "server_startup": None if server_s is None else round(server_s, 3),
        "flow_body": round(record["finished"] - record["started"], 3),
        "flow_shutdown": round(done - record["finished"], 3),
        "total": round(done - record["process_started"], 3),
    }
    Path(record["record"]).write_text(json.dumps(record, indent=2, default=str))
    return record


def _flow_run(cfg: Any, runner: str, workers: int, dask_address: str | None, t0: float) -> dict[str, Any]:
    task_runner = _runner(runner, workers, dask_address)
    t_server = time.time()
    server = start_temporary_server()
    server_s = None if server is None else time.time() - t_server
    from flows.dvc import DvcError
    from flows.pipeline import pipeline_flow

    t_flow = time.time()
    try:
        record = pipeline_flow.with_options(task_runner=task_runner)(
            project=str(cfg.project),
            dataset=str(cfg.dataset) if cfg.dataset else None,
            data=str(cfg.data),
            params=str(cfg.params_path) if cfg.params_path else None,
            shards=cfg.shards,
            record_dvc=cfg.record_dvc,
            wait=cfg.wait,
            episodes=list(cfg.episodes) if cfg.episodes is not None else None,
            overrides=list(cfg.overrides),
            workers=cfg.workers,
            origin=dict(cfg.origin) or None,
            project_dataset=cfg.project_dataset,
        )
    except (EspadaError, DvcError) as exc:
        if isinstance(exc, Busy):
            fail(exc, EXIT_BUSY)
        fail(exc)
    finally:
        stop_temporary_server(server)
    prefect = (record["started"] - t_flow) + (t_flow - t_server)
    return _with_timing(record, t0, t_server, prefect, time.time(), server_s)


def run_flow(
    stage: str,
    given: dict[str, Any],
    out: Path,
    params: Path | None,
    episodes: str | None,
    revision: str | None,
    project: Path,
    runner: str,
    workers: int,
    shards: int,
    dask_address: str | None,
    wait: float,
    overrides: list[str],
) -> None:
    """One stage as its own Prefect flow (what ``espada flow NAME`` runs)."""
    prefect_env(project)
    params_path = _params_path(project, params)
    load(params_path, overrides)
    inputs = {k: str(Path(v).resolve()) for k, v in given.items() if v is not None and k != "dataset"}
    root, _ = _resolve(given.get("dataset"), revision)
    if root is not None:
        inputs["dataset"] = str(Path(root).resolve())
    task_runner = _runner(runner, workers, dask_address)
    server = start_temporary_server()
    from flows.pipeline import STAGE_FLOWS

    try:
        result = guarded(
            STAGE_FLOWS[stage].with_options(task_runner=task_runner),
            out=str(out.resolve()),
            inputs=inputs,
            params=str(params_path.resolve()) if params_path else None,
            project=str(project),
            shards=shards,
            wait=wait,
            episodes=parse_episodes(episodes),
            overrides=overrides,
            workers=workers,
        )
    finally:
        stop_temporary_server(server)
    print_stages([result])


def flow_command(spec: Any) -> Any:
    """``espada flow NAME``, its options generated from the stage's declaration (as ``espada stage``'s)."""
    import inspect

    from flows.cli_common import OVERRIDES_HELP, OutOpt, ParamsOpt
    from flows.stage_cli import input_parameters, option_parameter, subset_parameters

    def body(**kwargs: Any) -> None:
        ctx: typer.Context = kwargs.pop("ctx")
        given = {i.name: kwargs.pop(i.name) for i in spec.inputs}
        run_flow(spec.name, given, overrides=overrides_from(ctx), episodes=kwargs.pop("episodes", None),
                 revision=kwargs.pop("revision", None), **kwargs)  # fmt: skip

    params = [
        option_parameter("ctx", typer.Context),
        *input_parameters(spec),
        option_parameter("out", OutOpt),
        option_parameter("params", ParamsOpt, None),
        *subset_parameters(spec),
        option_parameter("project", ProjectOpt, Path(".")),
        option_parameter("runner", RunnerOpt, "threads"),
        option_parameter("workers", WorkersOpt, 2),
        option_parameter("shards", ShardsOpt, 2),
        option_parameter("dask_address", DaskOpt, None),
        option_parameter("wait", WaitOpt, 0.0),
    ]
    body.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    body.__name__ = f"flow_{spec.name}"
    body.__doc__ = (
        f"{spec.help}\n\nAs its own Prefect flow: up to date like in `espada run`"
        f"{'; fans out over episode shards' if spec.shardable else ''}.\n\n{OVERRIDES_HELP}"
    )
    return body


flow_app = typer.Typer(no_args_is_help=True, help="Run one pipeline stage as its own Prefect flow.")
for _spec in STAGES.values():
    flow_app.command(_spec.name, context_settings=EXTRA_ARGS)(flow_command(_spec))


def serve_cmd(
    ctx: typer.Context,
    cron: Annotated[str | None, typer.Option("--cron", help='Cron schedule, e.g. "0 3 * * *".')] = None,
    interval: Annotated[float | None, typer.Option("--interval", help="Run every SECONDS instead.")] = None,
    name: Annotated[str, typer.Option("--name", help="Deployment name.")] = "espada-scheduled",
    dataset: DatasetRunOpt = None,
    revision: RevisionOpt = None,
    data: Annotated[Path | None, typer.Option("--data")] = None,
    params: Annotated[Path | None, typer.Option("--params")] = None,
    episodes: EpisodesOpt = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    no_dvc: Annotated[bool, typer.Option("--no-dvc")] = False,
) -> None:
    """Serve the pipeline as a scheduled deployment against a Prefect server (PREFECT_API_URL)."""
    if (cron is None) == (interval is None):
        fail(InputError("give exactly one of --cron EXPR or --interval SECONDS"))
    prefect_env(project)
    if not os.environ.get("PREFECT_API_URL"):
        fail(
            InputError(
                "espada serve needs a Prefect server (the per-process temporary one cannot schedule runs): start "
                "one with `prefect server start --host 127.0.0.1 --port 4200` and export "
                "PREFECT_API_URL=http://127.0.0.1:4200/api"
            )
        )
    overrides = overrides_from(ctx)
    params_path = _params_path(project, params)
    load(params_path, overrides)
    root, origin = _resolve(dataset, revision)
    _runner(runner, workers, dask_address)  # fail now, not in the first scheduled run
    from flows.serve import serve_pipeline

    parameters = {
        "project": str(Path(project).resolve()),
        "dataset": str(root) if root else None,
        "data": str(data.resolve()) if data else None,
        "params": str(params_path.resolve()) if params_path else None,
        "shards": shards,
        "record_dvc": not no_dvc,
        "wait": None,
        "episodes": parse_episodes(episodes),
        "overrides": overrides,
        "workers": workers,
        "origin": origin or None,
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
