"""Flow-level ``espada`` commands: ``run``, ``flow``, ``lineage``, ``report``, ``serve``, ``dvc-yaml``, ``push``.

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
    RevisionOpt,
    WorkersOpt,
    console,
    fail,
    guarded,
    load,
    overrides_from,
    parse_episodes,
)
from tasks.errors import EspadaError, InputError
from tasks.locks import Busy
from tasks.stages import STAGES

log = logging.getLogger(__name__)

ProjectOpt = Annotated[
    Path, typer.Option("--project", help="Project root (params.yaml, dvc.yaml, .espada-cache/).")
]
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


def _params_path(project: Path, params: Path | None) -> Path | None:
    if params is not None:
        return params
    default = Path(project) / "params.yaml"
    return default if default.is_file() else None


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


def _resolve(dataset: str | None, revision: str | None) -> tuple[Path | None, dict[str, str]]:
    if dataset is None:
        if revision is not None:
            fail(InputError("--revision needs --dataset REPO_ID"))
        return None, {}
    from tasks.dataset.hub import resolve_dataset

    root, origin = guarded(resolve_dataset, dataset, revision)
    if not (root / "meta" / "info.json").is_file():
        fail(InputError(f"{root}: not a LeRobot dataset (no meta/info.json)"))
    return root, origin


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
    if (user_dataset := cfg.dataset) is not None:  # its metadata (empty, binary) before anything starts
        from tasks.dataset.reader import DatasetReader

        guarded(lambda: DatasetReader(user_dataset).episodes)
    guarded(check_data_folder, cfg.data, cfg.dataset)  # before the lock: nothing written before a refusal
    try:
        with data_lock(cfg.data, wait):
            if declared and root is not None:
                from flows.project import SOURCE, write_source
                from tasks.contract import cache_db

                write_source(cfg.data / SOURCE, root, origin, p, cache_db(cfg.project))
            if cfg.is_dvc_pipeline and cfg.record_dvc:
                from flows.dvc import refresh_dvc_yaml

                refresh_dvc_yaml(cfg.project, p)  # a seed saved by hand, another espada: dvc.yaml follows
            plan = guarded(plan_run, cfg, p)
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


def lineage_cmd(
    path: Annotated[Path, typer.Argument(help="A stage output folder or a file inside one.")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
    verify_: Annotated[
        bool, typer.Option("--verify", help="Recompute every hash; exit 1 at the first drift.")
    ] = False,
) -> None:
    """The chain of stages back to the raw dataset: hashes, params, code, backend, inputs, times and machines.

    In a DVC project also the dvc.lock entry that records the artefact and the git commit that
    recorded it; --verify first pulls from the DVC remote what the chain reads and this checkout lacks,
    and checks the folders against dvc.lock too.
    """
    from flows.lineage import (
        dvc_drift,
        dvc_entry,
        fetch_missing,
        lineage,
        owning_folder,
        source_of,
        stale_code,
        unverifiable,
        verify,
    )

    fetched = guarded(fetch_missing, path) if verify_ and Path(path).exists() else []
    nodes = guarded(lineage, path)
    drifts = [*verify(nodes), *guarded(dvc_drift, nodes)] if verify_ else []
    stale = stale_code(nodes)
    owner = owning_folder(path)
    entry = dvc_entry(owner) if owner is not None else None
    source = source_of(nodes)
    if fetched:
        console.print(f"fetched from the DVC remote: {', '.join(fetched)}", soft_wrap=True, highlight=False)
    if as_json:
        doc: dict[str, Any] = {
            "chain": [n.to_json() for n in nodes],
            "stale_code": stale,
            "dvc": entry,
            "source": source,
        }
        if verify_:
            doc["drift"] = [str(d) for d in drifts]
            doc["unverifiable"] = unverifiable(nodes)
            doc["fetched"] = fetched
        sys.stdout.write(json.dumps(doc, indent=2, default=str) + "\n")
    else:
        out = Console(soft_wrap=True, highlight=False)
        from rich.markup import escape

        if source is not None:
            where = source["repo_id"] or source["path"]
            rev = f" revision {source['revision']}" if source["revision"] else ""
            out.print(
                f"[bold]source[/]  {escape(str(where))}{rev}  sha256 {source['sha256'][:16]} [{', '.join(source['parts'])}]"
            )
        if entry is not None:
            commit = (entry["commit"] or "not committed yet")[:12]
            out.print(f"[bold]dvc.lock[/]  stage {entry['stage']}, recorded in commit {commit}")

        for n in nodes:
            out.print(f"[bold]{n.stage}[/]  {n.path}  sha256 {(n.sha256 or '?')[:16]}")
            if n.problem:
                out.print(f"  [red]problem:[/] {n.problem}")
            if n.manifest is None:
                continue
            m = n.manifest
            out.print(
                f"  code: stage code {m.code[:16]}{' (stale: this checkout differs)' if m.stage in stale else ''}"
            )
            out.print(f"  params: {escape(json.dumps(m.params, sort_keys=True))}")
            if m.episodes is not None:
                out.print(f"  episodes: {escape(str(m.episodes))}")
            if m.backend:
                out.print(f"  backend: {escape(json.dumps(m.backend, sort_keys=True, default=str))}")
            for i in m.inputs:
                origin = f"  ({json.dumps(i.origin, sort_keys=True)})" if i.origin else ""
                parts = escape(f" [{', '.join(i.parts)}]") if i.parts else ""
                out.print(f"  input {i.name}: {i.path}{parts}  sha256 {i.sha256[:16]}{origin}")
            for o in m.outputs:
                rows = f"  rows {o.rows}" if o.rows is not None else ""
                out.print(f"  output {o.path}  sha256 {o.sha256[:16]}{rows}")
            r = n.run
            if r:
                when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(r["started"]))
                git = (r.get("git_commit") or "?")[:12]
                out.print(
                    f"  run: {when}, {r['seconds']:.2f} s on {r.get('host')} ({r.get('user')}), git {git}"
                )
            else:
                out.print("  run: no run record here (computed elsewhere, e.g. pulled with dvc)")
    if verify_:
        if drifts:
            console.print(
                f"[bold red]drift:[/] {drifts[0]}"
                + (f" (and {len(drifts) - 1} more)" if len(drifts) > 1 else ""),
                soft_wrap=True,
                highlight=False,
            )
            for d in drifts[1:]:
                console.print(f"  {d}", soft_wrap=True, highlight=False)
            raise typer.Exit(1)
        console.print(f"verified: {len(nodes)} artefact(s), every hash, row count and recorded field matches")
        for line in unverifiable(nodes):
            console.print(f"  not checkable: {line}", soft_wrap=True, highlight=False)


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
    from flows.report import latest_run, read_record, render_report

    record = run_record or guarded(latest_run, data)
    run_id = str(guarded(read_record, record)["run_id"])
    target = out or Path("reports") / f"run-{run_id[:8]}.html"
    path = guarded(render_report, record, target, max_episodes=episodes)
    console.print(f"report: {path}")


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


def dvc_yaml_cmd(
    params: Annotated[Path | None, typer.Option("--params")] = None,
    project: ProjectOpt = Path("."),
    check: Annotated[
        bool,
        typer.Option(
            "--check", help="Exit 1 if dvc.yaml or stage_code.yaml differs from what would be written."
        ),
    ] = False,
) -> None:
    """Write dvc.yaml from the stage declarations and params.yaml (one DVC stage per stage that applies),
    and stage_code.yaml (each stage's hash of its part of tasks/params.py and tasks/stages.py)."""
    from flows.dvc import STAGE_CODE, person_inputs, refresh_stage_code, render_dvc_yaml, render_stage_code
    from tasks.atomic import write_text

    params_path = _params_path(project, params)
    params_doc = load(params_path)
    person, drawn = person_inputs(Path(project), params_doc)
    text = render_dvc_yaml(params_doc, person_seed=person, person_keyframes=drawn, project=Path(project))
    target = Path(project) / "dvc.yaml"
    code = Path(project) / STAGE_CODE
    if check:
        stale = [
            p
            for p, want in ((target, text), (code, render_stage_code()))
            if not p.is_file() or p.read_text() != want
        ]
        for p in stale:
            console.print(f"[bold red]stale:[/] {p} differs from `espada dvc-yaml` output; regenerate it")
        if stale:
            raise typer.Exit(1)
        console.print(f"{target}, {code}: up to date")
        return
    write_text(target, text)
    guarded(refresh_stage_code, Path(project))
    console.print(f"wrote {target} and {code}")


def push_cmd(
    folder: Annotated[Path, typer.Argument(help="A compile stage output folder.")],
    repo_id: Annotated[
        str | None,
        typer.Option(
            "--repo-id", help="Hub dataset repo (default: the compiled repo id, source namespace kept)."
        ),
    ] = None,
    private: Annotated[bool, typer.Option("--private", help="Create the hub repo private.")] = False,
    branch: Annotated[str | None, typer.Option("--branch", help="Push to this branch.")] = None,
    license: Annotated[
        str | None, typer.Option("--license", help="Card licence (default: the source dataset's).")
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="List every file and print the card; upload nothing.")
    ] = False,
) -> None:
    """Publish a compiled dataset to the Hugging Face hub through lerobot's own push_to_hub, with a card."""
    from flows.push import plan_push, push_compiled

    if dry_run:
        plan = guarded(plan_push, folder, repo_id, license)
        out = sys.stdout
        out.write(
            f"would push {Path(folder).resolve()} -> https://huggingface.co/datasets/{plan['repo_id']}\n"
        )
        out.write(f"licence: {plan['license']} (from {plan['license_from']})\n")
        out.write(f"{len(plan['files'])} files:\n")
        for f in plan["files"]:
            out.write(f"  {f}\n")
        out.write("dataset card (README.md):\n" + plan["card"] + "\n")
        return
    url = guarded(push_compiled, folder, repo_id, private=private, branch=branch, license=license)
    console.print(f"pushed {folder} -> {url}")


def init_cmd(
    dataset: Annotated[
        str | None,
        typer.Argument(help="Hub repo id (user/name) or dataset folder; omit for the built-in sample."),
    ] = None,
    directory: Annotated[
        Path, typer.Argument(help="Project folder (made if missing; default: here).")
    ] = Path("."),
    revision: RevisionOpt = None,
    episodes: EpisodesOpt = None,
) -> None:
    """Make a project for a dataset: git repo, .dvc/, params.yaml naming the dataset, and its dvc.yaml.

    Then `espada run`, `dvc repro`, `dvc exp run -S ...` and `dvc push`/`pull` there are one pipeline.
    Inside an existing project it sets params.yaml's dataset section and regenerates dvc.yaml.
    """
    from flows.project import init_project

    if episodes is not None:
        parse_episodes(episodes)  # a malformed subset is reported before anything is written
    done = guarded(init_project, directory, dataset, revision, episodes)
    for step in done["done"]:
        console.print(f"  {step}")
    what = done["dataset"] or "the built-in sample"
    console.print(f"project {done['project']}: {what}; next: espada run (or dvc repro)", soft_wrap=True)


def dataset_id_cmd(
    out: Annotated[Path, typer.Option("--out", help="Identity folder (data/<name>/00_source).")],
    params: Annotated[Path, typer.Option("--params", help="params.yaml naming the dataset.")] = Path(
        "params.yaml"
    ),
) -> None:
    """Write the identity of params.yaml's dataset: repo id/revision/path and a hash per part stages read.

    dvc.yaml's `source` stage (always run by dvc repro; the hashes are memoised): the stages depend on
    these files instead of on a copy of the dataset.
    """
    from flows.project import write_source
    from tasks.contract import cache_db

    p = load(params)
    if p.dataset.spec is None:
        fail(InputError(f"{params}: no dataset section naming a repo_id or path (see espada init)"))
    project = Path(params).resolve().parent
    spec = p.dataset.repo_id or str(project / str(p.dataset.path))
    root, origin = _resolve(spec, p.dataset.revision)
    assert root is not None
    changed = guarded(write_source, out, root, origin, p, cache_db(project))
    console.print(f"{out}: {'written' if changed else 'unchanged'} ({spec})")


def metrics_cmd(
    data: Annotated[Path, typer.Option("--data", help="Data folder holding the stage folders.")],
    truth: Annotated[
        Path | None,
        typer.Option(
            "--truth", help="Dataset with ground-truth phases (sim/phases.parquet) for frame accuracy."
        ),
    ] = None,
) -> None:
    """Write DATA/metrics.json and DATA/plots/*.csv from the stage folders (dvc.yaml's metrics stage)."""
    from flows.project import METRICS, write_metrics

    doc = guarded(write_metrics, data, truth)
    console.print(f"wrote {Path(data) / METRICS}: {', '.join(doc) or 'no stage output yet'}")
