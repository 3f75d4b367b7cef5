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
    EXIT_BUSY,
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
from tasks.stages import ORDER, STAGES

log = logging.getLogger(__name__)

ProjectOpt = Annotated[
    Path, typer.Option("--project", help="Project root (params.yaml, dvc.yaml, .espada-cache/).")
]
RunnerOpt = Annotated[str, typer.Option("--runner", help="Task runner: threads, processes, dask or ray.")]
ShardsOpt = Annotated[
    int, typer.Option("--shards", min=1, help="Episode shards for stages that fan out (propagate).")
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
        "--dataset", help="A user LeRobot dataset, folder or hub repo id (default: the simulated sample)."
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
    root, origin = _resolve(dataset, revision)
    from flows.plan import RunConfig, plan_run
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
    )
    try:
        with data_lock(cfg.data, wait):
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


def _print_train_command(compiled: str | None) -> None:
    """The ``lerobot-train`` command for the compiled dataset, as it runs on this machine."""
    from flows.stage_cli import train_command, video_backend_here

    summary = Path(compiled) / "compile.json" if compiled else None
    if summary is None or not summary.is_file():
        return
    doc = json.loads(summary.read_text())
    if doc.get("dataset_written"):
        cmd = train_command(Path(compiled or "."), doc["lerobot_train"]["flags"], video_backend_here())
        console.print(f"train with: {cmd}", soft_wrap=True, highlight=False, markup=False)


def _no_op_run(cfg: Any, plan: Any, t0: float) -> dict[str, Any]:
    """Every stage is up to date: record that, like a flow run would, without starting Prefect."""
    from flows.records import StageRun, finish_run
    from tasks.contract import tidy

    t_body = time.time()
    runs = []
    for s in plan.stages:
        if s.reason is not None:
            runs.append(StageRun(s.stage, "Skipped", reason=s.reason))
            continue
        man = s.prepared.current
        tidy(s.prepared.out_dir)
        runs.append(
            StageRun(
                s.stage,
                "Cached",
                str(s.prepared.out_dir),
                sha256=man.sha256,
                rows={o.path: o.rows for o in man.outputs if o.rows is not None},
                tasks=[{"name": s.stage, "state": "Cached"}],
                metrics=man.metrics,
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
        )
    except (EspadaError, DvcError) as exc:
        if isinstance(exc, Busy):
            fail(exc, EXIT_BUSY)
        fail(exc)
    finally:
        stop_temporary_server(server)
    prefect = (record["started"] - t_flow) + (t_flow - t_server)
    return _with_timing(record, t0, t_server, prefect, time.time(), server_s)


def flow_cmd(
    ctx: typer.Context,
    stage: Annotated[str, typer.Argument(help=f"One of: {', '.join(ORDER)}.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder of the stage.")],
    dataset: Annotated[str | None, typer.Option("--dataset", help="Dataset folder or hub repo id.")] = None,
    revision: RevisionOpt = None,
    tracks: Annotated[Path | None, typer.Option("--tracks")] = None,
    keyframes: Annotated[Path | None, typer.Option("--keyframes")] = None,
    relations: Annotated[Path | None, typer.Option("--relations")] = None,
    seed_labels: Annotated[Path | None, typer.Option("--seed-labels")] = None,
    labels: Annotated[
        Path | None, typer.Option("--labels", help="propagate folder (compile's input).")
    ] = None,
    params: Annotated[Path | None, typer.Option("--params")] = None,
    episodes: EpisodesOpt = None,
    project: ProjectOpt = Path("."),
    runner: RunnerOpt = "threads",
    workers: WorkersOpt = 2,
    shards: ShardsOpt = 2,
    dask_address: DaskOpt = None,
    wait: WaitOpt = 0.0,
) -> None:
    """One stage as its own Prefect flow (up to date like in `espada run`; propagate fans out over shards)."""
    if stage not in STAGES:
        fail(InputError(f"unknown stage {stage!r}; stages: {', '.join(ORDER)}"))
    prefect_env(project)
    overrides = overrides_from(ctx)
    params_path = _params_path(project, params)
    load(params_path, overrides)
    root, _ = _resolve(dataset, revision)
    given = {
        "dataset": root,
        "tracks": tracks,
        "keyframes": keyframes,
        "relations": relations,
        "seed_labels": seed_labels,
        "labels": labels,
    }
    declared = {i.name for i in STAGES[stage].inputs}
    extra = sorted(k for k, v in given.items() if v is not None and k not in declared)
    if extra:
        fail(InputError(f"stage {stage!r} takes no {', '.join('--' + e.replace('_', '-') for e in extra)}"))
    inputs = {k: str(Path(v).resolve()) for k, v in given.items() if v is not None}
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


def lineage_cmd(
    path: Annotated[Path, typer.Argument(help="A stage output folder or a file inside one.")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
    verify_: Annotated[
        bool, typer.Option("--verify", help="Recompute every hash; exit 1 at the first drift.")
    ] = False,
) -> None:
    """The chain of stages back to the raw dataset: hashes, params, code, backend, inputs, times and machines."""
    from flows.lineage import lineage, stale_code, verify

    nodes = guarded(lineage, path)
    drifts = verify(nodes) if verify_ else []
    stale = stale_code(nodes)
    if as_json:
        doc: dict[str, Any] = {"chain": [n.to_json() for n in nodes], "stale_code": stale}
        if verify_:
            doc["drift"] = [str(d) for d in drifts]
        sys.stdout.write(json.dumps(doc, indent=2, default=str) + "\n")
    else:
        out = Console(soft_wrap=True, highlight=False)
        from rich.markup import escape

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
        console.print(f"verified: {len(nodes)} artefact(s), every hash matches")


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

    record = run_record or guarded(latest_run, data)
    run_id = json.loads(Path(record).read_text())["run_id"]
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
        bool, typer.Option("--check", help="Exit 1 if dvc.yaml differs from what would be written.")
    ] = False,
) -> None:
    """Write dvc.yaml from the stage declarations and params.yaml (one DVC stage per stage that applies)."""
    from flows.dvc import render_dvc_yaml

    params_path = _params_path(project, params)
    from flows.dvc import person_inputs

    person, drawn = person_inputs(Path(project))
    text = render_dvc_yaml(load(params_path), person_seed=person, person_keyframes=drawn)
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


def push_cmd(
    folder: Annotated[Path, typer.Argument(help="A compile stage output folder.")],
    repo_id: Annotated[str, typer.Option("--repo-id", help="Hub dataset repo, e.g. me/my_task_espada.")],
    private: Annotated[bool, typer.Option("--private", help="Create the hub repo private.")] = False,
    branch: Annotated[str | None, typer.Option("--branch", help="Push to this branch.")] = None,
) -> None:
    """Publish a compiled dataset to the Hugging Face hub through lerobot's own push_to_hub, with a card."""
    from flows.push import push_compiled

    url = guarded(push_compiled, folder, repo_id, private=private, branch=branch)
    console.print(f"pushed {folder} -> {url}")
