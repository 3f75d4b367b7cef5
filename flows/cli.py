"""The ``espada`` command line: the app, its sub-commands, registered explicitly here.

Every pipeline stage is ``espada stage NAME --dataset DIR --out DIR [--params params.yaml]``
(generated from the stage declarations, :mod:`flows.stage_cli`); these are the commands ``dvc.yaml``
runs, and they call the same contract (:func:`tasks.contract.run_stage`) the Prefect flows do. The
flow-level commands (``run``, ``flow``, ``lineage``, ``report``, ``serve``, ``dvc-yaml``) live in
:mod:`flows.commands`. Nothing heavy (Prefect, torch, MuJoCo) is imported until a command needs it.
"""

from __future__ import annotations

import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from flows import commands
from flows.cli_common import (
    DATASET_ALIASES,
    EXTRA_ARGS,
    OutOpt,
    ParamsOpt,
    RevisionOpt,
    WorkersOpt,
    console,
    fail,
    guarded,
    load,
    overrides_from,
    parse_episodes,
    set_verbose,
)
from flows.server_cli import server_app
from flows.stage_cli import stage_app
from flows.studio.command import studio_cmd
from tasks.errors import InputError

app = typer.Typer(
    no_args_is_help=True, add_completion=False, help="ESPADA: accelerate LeRobot demonstrations."
)
sample_app = typer.Typer(no_args_is_help=True, help="Generate simulated sample demonstrations.")
evaluate_app = typer.Typer(no_args_is_help=True, help="Evaluate segmentations and policies.")
plot_app = typer.Typer(no_args_is_help=True, help="Plots for people.")
app.add_typer(stage_app, name="stage")
app.add_typer(sample_app, name="sample")
app.add_typer(evaluate_app, name="evaluate")
app.add_typer(plot_app, name="plot")
app.add_typer(server_app, name="server")
app.command("run", context_settings=EXTRA_ARGS)(commands.run)
app.add_typer(commands.flow_app, name="flow")
app.command("lineage")(commands.lineage_cmd)
app.command("report")(commands.report_cmd)
app.command("serve", context_settings=EXTRA_ARGS)(commands.serve_cmd)
app.command("dvc-yaml")(commands.dvc_yaml_cmd)
app.command("init")(commands.init_cmd)
app.command("dataset-id")(commands.dataset_id_cmd)
app.command("metrics")(commands.metrics_cmd)
app.command("push")(commands.push_cmd)
app.command("studio")(studio_cmd)

DatasetOpt = Annotated[
    str,
    typer.Option("--dataset", *DATASET_ALIASES, help="LeRobot dataset root, or a hub repo id (user/name)."),
]


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        import lerobot

        typer.echo(f"espada {version('espada')} (lerobot {lerobot.__version__})")
        raise typer.Exit()


@app.callback()
def _main(
    verbose: Annotated[
        bool, typer.Option("--verbose", "-v", help="Debug logs; tracebacks for errors.")
    ] = False,
    version: Annotated[
        bool,
        typer.Option("--version", is_eager=True, callback=_version, help="Print espada's version and exit."),
    ] = False,
) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    set_verbose(verbose)
    warnings.simplefilter("default")


def dataset_path(spec: str, revision: str | None = None) -> Path:
    from tasks.dataset.hub import resolve_dataset

    return guarded(resolve_dataset, spec, revision)[0]


@sample_app.command("aloha", context_settings=EXTRA_ARGS)
def sample_aloha(
    ctx: typer.Context,
    out: OutOpt,
    task: Annotated[str, typer.Option(help="transfer_cube or insertion.")] = "transfer_cube",
    episodes: Annotated[int, typer.Option(help="Successful episodes to keep.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of object poses, tempo and waypoint noise.")] = 0,
    render: Annotated[str, typer.Option(help="none (state only) or top (camera video + masks).")] = "none",
    jitter: Annotated[
        float, typer.Option(help="Tempo jitter j: waypoint intervals scaled by U[1-j, 1+j].")
    ] = 0.3,
    workers: WorkersOpt = 2,
    params: ParamsOpt = None,
) -> None:
    """Scripted ALOHA demonstrations (ACT's recipe) as a LeRobot v3.0 data set with ground truth in sim/.

    The sample stage with these options in place of params.yaml's sample section; an --out that holds
    an earlier sample is replaced, any other non-empty folder is refused."""
    from flows.stage_cli import report
    from tasks.contract import run_stage
    from tasks.execution import execution

    chosen = {"task": task, "episodes": episodes, "seed": seed, "render": render, "jitter": jitter}
    flags = [f"--sample.{k}={v}" for k, v in chosen.items()]
    p = load(params, [*flags, *overrides_from(ctx)])
    with execution(workers=workers, progress=True):
        run = guarded(run_stage, "sample", {}, p, out)
    report("sample", run)


@app.command()
def info(
    path: Annotated[str, typer.Argument(help="LeRobot dataset root, or a hub repo id (user/name).")],
    revision: RevisionOpt = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Summarise a dataset: episodes, frames, fps, features, cameras and missing videos."""
    from tasks.dataset.reader import DatasetReader

    root = dataset_path(path, revision)
    summary = guarded(lambda: DatasetReader(root).summary())
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2) + "\n")
        return
    out = Console()
    out.print(
        f"[bold]{summary['root']}[/]  LeRobot {summary['codebase_version']}  robot: {summary['robot_type']}"
    )
    el = summary["episode_length"]
    out.print(
        f"episodes: {summary['episodes']}  frames: {summary['frames']}  fps: {summary['fps']:g}  "
        f"length min/mean/max: {el['min']}/{el['mean']:.1f}/{el['max']}"
    )
    for task in summary["tasks"]:
        out.print(f"task: {task}")
    table = Table("feature", "dtype", "shape")
    for name, f in summary["features"].items():
        table.add_row(name, f["dtype"], str(f["shape"]))
    out.print(table)
    out.print(f"cameras: {', '.join(summary['cameras']) or '(none)'}")
    for cam, eps in summary["missing_videos"].items():
        out.print(f"[yellow]missing videos[/] {cam}: {len(eps)} of {summary['episodes']} episodes")
    for line in summary["problems"]:
        out.print(f"[yellow]warning:[/] {line}", highlight=False, soft_wrap=True)


@app.command("llm-prompt")
def llm_prompt_cmd(
    dataset: DatasetOpt,
    relations: Annotated[Path, typer.Option("--relations", help="relations stage folder.")],
    params: ParamsOpt = None,
    episode: Annotated[int | None, typer.Option(help="Episode (default: seed_labels.seed_episode).")] = None,
    summary: Annotated[Path | None, typer.Option(help="A vlm_summary.json to attach.")] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write the chat messages here (JSON).")] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Build the llm backend's prompt offline and report its size (token-budgeted sampling, compaction)."""
    from tasks.seed_labels.stage import preview_llm_prompt

    p = load(params)
    messages, stats = guarded(
        preview_llm_prompt, dataset_path(dataset), relations, p.seed_labels, p.gripper, episode, summary
    )
    if out is not None:
        out.write_text(json.dumps(messages, indent=2, ensure_ascii=False))
    if as_json:
        sys.stdout.write(json.dumps(stats, indent=2) + "\n")
        return
    Console().print(
        f"episode {stats['episode']}: {stats['frames_sent']} of {stats['frames_total']} frames under a "
        f"{stats['char_budget']}-character budget; data {stats['data_chars']} chars compact vs "
        f"{stats['data_chars_verbose']} as json.dumps ({stats['compaction_reduction']:.1%} smaller; "
        f"{stats['compaction_reduction_vs_indented']:.1%} vs indented), {stats['total_reduction']:.1%} smaller than "
        f"every frame verbose; prompt {stats['prompt_chars']} chars"
    )


@app.command()
def viz(
    dataset: Annotated[
        str, typer.Argument(help="LeRobot dataset (a compile output, or any) or hub repo id.")
    ],
    episode: Annotated[int, typer.Option("--episode", min=0, help="Episode index.")] = 0,
    save: Annotated[
        Path | None, typer.Option("--save", help="Write a rerun recording (FILE.rrd) instead of serving.")
    ] = None,
    relations: Annotated[
        Path | None,
        typer.Option("--relations", help="relations stage folder (default: the compile's lineage)."),
    ] = None,
    web_port: Annotated[int | None, typer.Option("--web-port", help="Web viewer port when serving.")] = None,
) -> None:
    """One episode in rerun: cameras, state, action, espada_label and source frame as timelines, r_t."""
    import time

    from flows.viz import log_episode, serve

    root = dataset_path(dataset)
    rec, logged = guarded(log_episode, root, episode, relations, save)
    what = (
        f"episode {episode}: {logged['frames']} frames, cameras {logged['cameras'] or 'none'}"
        + "".join(f" ({cam}: {why})" for cam, why in logged["skipped"].items())
        + f", series {', '.join(logged['series'])}"
    )
    if save is not None:
        console.print(f"{what} -> {save} (open with: rerun {save})", soft_wrap=True, highlight=False)
        return
    url = serve(rec, web_port)
    console.print(f"{what}; serving at {url} (Ctrl-C stops)", soft_wrap=True, highlight=False)
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        return


@app.command()
def doctor(
    params: ParamsOpt = None,
    dataset: Annotated[
        str | None, typer.Option("--dataset", help="Also check this dataset's inputs (path or repo id).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    strict: Annotated[
        bool, typer.Option(help="Exit 1 when a backend params.yaml selects cannot run.")
    ] = False,
) -> None:
    """Which perception/segmentation backends can run here, and why not (weights, GPU, endpoints)."""
    from tasks.tracks.doctor import diagnose

    checks = diagnose(load(params), dataset_path(dataset) if dataset else None)
    if as_json:
        sys.stdout.write(json.dumps([c.as_dict() for c in checks], indent=2) + "\n")
    else:
        table = Table("backend", "selected", "ready", "details")
        for c in checks:
            table.add_row(
                c.backend,
                "yes" if c.selected else "",
                "[green]yes[/]" if c.ready else "[red]no[/]",
                "\n".join(c.details),
            )
        Console().print(table)
    if strict and any(c.selected and not c.ready for c in checks):
        raise typer.Exit(1)


@evaluate_app.command("segments")
def evaluate_segments_cmd(
    pred: Annotated[
        Path, typer.Option("--pred", help="Predicted segments: .parquet, stage folder or dataset.")
    ],
    truth: Annotated[
        Path,
        typer.Option("--truth", help="Truth segments: .parquet/.csv/.json, stage folder or sample dataset."),
    ],
    episodes: Annotated[
        str | None, typer.Option(help="Score only these episodes, e.g. 1,2,4,5 (default: every one in both).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Frame accuracy, macro segment IoU, segment F1@0.5, boundary MAE and segment counts."""
    from tasks.evaluate.segments import evaluate_segments

    report = guarded(evaluate_segments, pred, truth, parse_episodes(episodes))
    if as_json:
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
        return
    table = Table("episode", "frame acc", "seg IoU", "seg F1@.5", "boundary MAE", "#pred/#true")
    rows = [*report["episodes"].items(), ("overall", report["overall"])]
    for ep, m in rows:
        mae = "-" if m["boundary_mae"] is None else f"{m['boundary_mae']:.1f}"
        counts = f"{m['n_pred']:g}/{m['n_true']:g}"
        table.add_row(
            ep, f"{m['frame_accuracy']:.3f}", f"{m['segment_iou']:.3f}", f"{m['segment_f1']:.3f}", mae, counts
        )
    Console().print(table)


@plot_app.command("segments")
def plot_segments_cmd(
    segments: Annotated[Path, typer.Option("--segments", help="Segments to draw: .parquet or stage folder.")],
    out: Annotated[Path, typer.Option("--out", help="PNG to write.")],
    truth: Annotated[
        Path | None, typer.Option("--truth", help="Truth segments (file, folder or dataset).")
    ] = None,
    relations: Annotated[
        Path | None, typer.Option("--relations", help="relations folder: r_t curves.")
    ] = None,
    episodes: Annotated[
        str | None, typer.Option(help="Episodes to draw, e.g. 0,1,2 (default: first 3).")
    ] = None,
) -> None:
    """Timeline PNG: one row per episode with truth, prediction and r_t underneath."""
    from tasks.evaluate.segments_plot import plot_segments

    path = guarded(plot_segments, segments, out, truth, relations, parse_episodes(episodes))
    console.print(f"plot: {path}")


@evaluate_app.command("checkpoint")
def evaluate_checkpoint_cmd(
    path: Annotated[
        Path, typer.Argument(help="A lerobot-train checkpoint (…/checkpoints/last/pretrained_model).")
    ],
    task: Annotated[str, typer.Option(help="transfer_cube or insertion.")] = "transfer_cube",
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Rollouts (seeds seed, seed+1, …).")
    ] = 50,
    seed: Annotated[int, typer.Option(help="First seed (lerobot-eval's default is 1000).")] = 1000,
    max_steps: Annotated[
        int, typer.Option("--max-steps", min=1, help="Step limit (lerobot-eval's 400).")
    ] = 400,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Roll a lerobot-train checkpoint out in gym-aloha on lerobot-eval's seeds: success per seed."""
    from tasks.evaluate.checkpoint import evaluate_checkpoint

    seeds = list(range(seed, seed + episodes))
    results = guarded(evaluate_checkpoint, path, task, seeds, max_steps)
    rows = [
        {"seed": r.seed, "success": r.success, "max_reward": r.max_reward, "steps": r.length} for r in results
    ]
    rate = 100.0 * sum(r.success for r in results) / len(results)
    if as_json:
        sys.stdout.write(json.dumps({"pc_success": rate, "episodes": rows}, indent=2) + "\n")
        return
    for r in rows:
        console.print(
            f"seed {r['seed']}: {'success' if r['success'] else 'failure'} (max reward {r['max_reward']})"
        )
    console.print(f"success {rate:.1f} % over {len(rows)} episode(s)")


@evaluate_app.command("policy")
def evaluate_policy_cmd(
    out: OutOpt,
    task: Annotated[str, typer.Option(help="transfer_cube or insertion.")] = "transfer_cube",
    conditions: Annotated[
        str, typer.Option(help="Comma-separated subset of original,uniform2x,entropy,espada.")
    ] = "original,uniform2x,entropy,espada",
    profile: Annotated[
        str | None, typer.Option(help="cpu (state ACT, reduced width) or gpu (image ACT + DP, top camera).")
    ] = None,
    rollouts: Annotated[int | None, typer.Option(help="Rollouts per condition (fixed seeds).")] = None,
    steps: Annotated[int | None, typer.Option(help="Training steps per policy.")] = None,
    dataset: Annotated[
        Path | None,
        typer.Option("--dataset", help="Existing sample (espada sample aloha); default: generate one."),
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(help="Episodes to generate when --dataset is omitted.")
    ] = None,
    workers: Annotated[int, typer.Option(help="Conditions trained in parallel (one torch thread each).")] = 2,
    params: ParamsOpt = None,
) -> None:
    """Train one policy per condition on the simulated sample and roll each out in gym-aloha."""
    from tasks.evaluate.policy import evaluate_policy

    flags = [
        f"--evaluate.{k}={v}"
        for k, v in {"profile": profile, "rollouts": rollouts, "steps": steps}.items()
        if v is not None
    ]
    p = load(params, flags)
    if task not in ("transfer_cube", "insertion"):
        fail(InputError(f"--task {task!r}: expected transfer_cube or insertion"))
    conds = [c.strip() for c in conditions.split(",") if c.strip()]
    man = guarded(evaluate_policy, task, conds, out, p, dataset=dataset, workers=workers, episodes=episodes)
    Console().print((out / "results.md").read_text())
    console.print(f"evaluate policy: {len(man['metrics'])} policies -> {out}")


def _ints(option: str, text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(InputError(f"{option} {text!r}: expected comma-separated integers, e.g. 0,1,2"))


def _matrix_spec(
    tasks: str,
    seeds: str,
    conditions: str,
    episodes: int,
    rollouts: int,
    steps: int | None,
    max_steps: int | None,
    precision: str,
    frontier_task: str,
    frontier_seeds: str,
    frontier_precision: str,
    frontier_casual: str,
    variants: list[str] | None = None,
) -> Any:
    from pydantic import ValidationError

    from tasks.evaluate.matrix import MatrixSpec, parse_variants

    try:
        return MatrixSpec(
            tasks=tuple(t.strip() for t in tasks.split(",") if t.strip()),
            seeds=_ints("--seeds", seeds),
            conditions=tuple(c.strip() for c in conditions.split(",") if c.strip()),
            episodes=episodes,
            rollouts=rollouts,
            steps=steps,
            max_steps=max_steps,
            precision=precision,
            frontier_task=None if frontier_task in ("", "none") else frontier_task,
            frontier_seeds=_ints("--frontier-seeds", frontier_seeds),
            frontier_precision=_ints("--frontier-precision", frontier_precision),
            frontier_casual=_ints("--frontier-casual", frontier_casual),
            variants=parse_variants(variants or []),
        )
    except ValidationError as exc:
        fail(
            ValueError(
                "; ".join(
                    f"--{'.'.join(map(str, e['loc'])) or 'matrix'}: {e['msg'].removeprefix('Value error, ')}"
                    for e in exc.errors()
                )
            )
        )
    except ValueError as exc:  # a --variants spec that does not parse
        fail(InputError(str(exc)))


MatrixOut = Annotated[Path, typer.Option("--out", help="Matrix folder (cells, status.json, matrix.md).")]
TasksOpt = Annotated[str, typer.Option("--tasks", help="Comma-separated: transfer_cube,insertion.")]
SeedsOpt = Annotated[str, typer.Option("--seeds", help="Data seeds (a fresh sample each), e.g. 0,1,2.")]
CondOpt = Annotated[
    str, typer.Option("--conditions", help="Subset of original,uniform2x,entropy,espada,espada-truth.")
]
FrontierOpt = Annotated[str, typer.Option("--frontier-task", help="Task of the factor sweep, or none.")]


@evaluate_app.command("matrix")
def evaluate_matrix_cmd(
    out: MatrixOut = Path("data/eval/matrix"),
    tasks: TasksOpt = "transfer_cube,insertion",
    seeds: SeedsOpt = "0,1,2",
    conditions: CondOpt = "original,uniform2x,entropy,espada,espada-truth",
    episodes: Annotated[int, typer.Option(help="Scripted episodes per data seed.")] = 50,
    rollouts: Annotated[int, typer.Option(help="Rollouts per cell (paired across conditions).")] = 100,
    steps: Annotated[
        int | None, typer.Option(help="Training steps per cell (default evaluate.steps).")
    ] = None,
    max_steps: Annotated[
        int, typer.Option(help="Rollout step limit (0: evaluate.max_steps; 600 = 1.5x the demonstrations).")
    ] = 600,
    precision: Annotated[str, typer.Option(help="bf16 (autocast forward) or fp32.")] = "bf16",
    frontier_task: FrontierOpt = "transfer_cube",
    frontier_seeds: Annotated[str, typer.Option(help="Data seeds of the factor sweep.")] = "0,1,2",
    frontier_precision: Annotated[str, typer.Option(help="Precision factors of the sweep.")] = "1,2,3",
    frontier_casual: Annotated[str, typer.Option(help="Casual factors of the sweep.")] = "3,4,6",
    variants: Annotated[
        list[str] | None,
        typer.Option(
            "--variants",
            help="A named variant, 'NAME=BASE --section.key=value ...' (compile.*, evaluate.*), a cell of its "
            "own on every task and seed; repeat it or separate specs with ';'. Only evaluate."
            "temporal_ensemble_coeff / precision_action_steps: re-rolls BASE's policy, no training.",
        ),
    ] = None,
    workers: Annotated[
        int, typer.Option(min=1, help="Cells run at once (one process, one thread each).")
    ] = 2,
    project: Annotated[Path, typer.Option(help="Project root (.espada-cache/, .prefect/).")] = Path("."),
    report_only: Annotated[
        bool, typer.Option("--report-only", help="Only rewrite the report from the finished cells.")
    ] = False,
    publish: Annotated[
        Path | None,
        typer.Option(
            help="Also copy the finished cells' tables here (e.g. benchmarks/results/policy_matrix); its report "
            "covers every matrix part published there and this one."
        ),
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """Tasks x data seeds x conditions (+ the factor frontier) as cached Prefect cells; resumable."""
    from flows.commands import prefect_env

    p = load(params)
    spec = _matrix_spec(
        tasks, seeds, conditions, episodes, rollouts, steps, max_steps or None, precision, frontier_task, frontier_seeds,
        frontier_precision, frontier_casual, variants,
    )  # fmt: skip
    from tasks.evaluate.matrix_report import publish_results, write_report

    failed: dict[str, Any] = {}
    if not report_only:
        prefect_env(project)
        from flows.evaluate_matrix import run_matrix

        states = guarded(run_matrix, out, spec, p, workers=workers, project=project)
        failed = {k: v for k, v in states.items() if v["state"] in ("failed", "skipped")}
        for k, v in failed.items():
            console.print(f"[red]{k}: {v['state']}[/] {v['reason'] or ''}")
    doc = guarded(write_report, out, spec, p)
    if publish is not None:
        publish_results(out, publish, spec, p)
    Console().print((out / "matrix.md").read_text())
    n_done = sum(c["state"] == "done" for c in doc["cells"])
    console.print(f"evaluate matrix: {n_done} of {len(doc['cells'])} cells finished -> {out}")
    if failed:
        raise typer.Exit(1)


@evaluate_app.command("replay")
def evaluate_replay_cmd(
    dataset: Annotated[
        list[Path],
        typer.Option("--dataset", help="Simulated sample (espada sample aloha); repeat for more tasks."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Results folder (replay.csv/.md/.png).")] = Path(
        "benchmarks/results/replay"
    ),
    labels: Annotated[
        list[Path] | None,
        typer.Option(
            "--labels", help="espada labels (propagate folder) per --dataset; default: computed in --work."
        ),
    ] = None,
    work: Annotated[
        Path, typer.Option(help="Where espada labels are computed when --labels is omitted.")
    ] = Path("data/replay_work"),
    relations: Annotated[
        list[Path] | None,
        typer.Option("--relations", help="relations folder per --dataset: contact from it."),
    ] = None,
    espada: Annotated[bool, typer.Option(help="Include the espada-label conditions.")] = True,
    episodes: Annotated[int | None, typer.Option(help="Replay only the first N episodes.")] = None,
    lag: Annotated[
        int | None,
        typer.Option(help="k of the reached / lead targets (default: the measured controller lag)."),
    ] = None,
    configs: Annotated[
        str | None,
        typer.Option(help="Comma-separated subset of the grid's configuration names (default: all)."),
    ] = None,
    workers: WorkersOpt = 2,
    params: ParamsOpt = None,
) -> None:
    """Replay every compiled replica open loop in the simulator: success and tracking error per factor,
    label, action target and contact refinement (is the speed loss the controller?)."""
    from tasks.evaluate.replay_report import replay_command, run_replay

    p = load(params)
    labs: list[Path | None] = list(labels or [])
    if not labs and espada:
        from tasks.evaluate.policy import espada_labels

        labs = [guarded(espada_labels, ds, work / ds.name, p) for ds in dataset]
    command = replay_command(dataset, labs, list(relations or []), out, episodes, lag, configs)
    names = [c.strip() for c in configs.split(",") if c.strip()] if configs else None
    res = guarded(
        run_replay,
        dataset,
        out,
        p,
        command,
        labels=labs,
        relations=list(relations or []),
        episodes=episodes,
        workers=workers,
        lag=lag,
        names=names,
    )
    Console().print((out / "replay.md").read_text())
    console.print(f"evaluate replay: {len(res['summary'])} configurations -> {out}")
