"""The ``espada`` command line.

Every pipeline stage is ``espada stage NAME --dataset DIR --out DIR [--params params.yaml]``; these are
the commands ``dvc.yaml`` runs, and they call the same stage functions the Prefect flows wrap.
"""

from __future__ import annotations

import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table

from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.params import Params, ParamsError, load_params
from tasks.schemas import SchemaError

app = typer.Typer(
    no_args_is_help=True, add_completion=False, help="ESPADA: accelerate LeRobot demonstrations."
)
stage_app = typer.Typer(no_args_is_help=True, help="Run one pipeline stage (what dvc.yaml calls).")
sample_app = typer.Typer(no_args_is_help=True, help="Generate simulated sample demonstrations.")
evaluate_app = typer.Typer(no_args_is_help=True, help="Evaluate segmentations and policies.")
plot_app = typer.Typer(no_args_is_help=True, help="Plots for people.")
app.add_typer(stage_app, name="stage")
app.add_typer(sample_app, name="sample")
app.add_typer(evaluate_app, name="evaluate")
app.add_typer(plot_app, name="plot")

console = Console(stderr=True)

DatasetOpt = Annotated[Path, typer.Option("--dataset", help="LeRobot dataset root (v2.1 or v3.0).")]
OutOpt = Annotated[Path, typer.Option("--out", help="Output folder of the stage.")]
ParamsOpt = Annotated[Path | None, typer.Option("--params", help="params.yaml (defaults when omitted).")]

USER_ERRORS = (DatasetError, ParamsError, SchemaError, FileNotFoundError, ValueError)


def load(params: Path | None) -> Params:
    try:
        return load_params(params)
    except ParamsError as exc:
        fail(exc)


def fail(exc: BaseException) -> NoReturn:
    console.print(f"[bold red]error:[/] {exc}")
    raise typer.Exit(2)


def run_guarded(fn: Any, *args: Any, **kwargs: Any) -> Any:
    """Run a stage function and turn bad-input errors into a one-paragraph message and exit code 2."""
    try:
        return fn(*args, **kwargs)
    except USER_ERRORS as exc:
        fail(exc)


@app.callback()
def _main(verbose: Annotated[bool, typer.Option("--verbose", "-v")] = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    warnings.simplefilter("default")


@sample_app.command("aloha")
def sample_aloha(
    out: OutOpt,
    task: Annotated[str, typer.Option(help="transfer_cube or insertion.")] = "transfer_cube",
    episodes: Annotated[int, typer.Option(help="Successful episodes to keep.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of object poses, tempo and waypoint noise.")] = 0,
    render: Annotated[str, typer.Option(help="none (state only) or top (camera video + masks).")] = "none",
    jitter: Annotated[
        float, typer.Option(help="Tempo jitter j: waypoint intervals scaled by U[1-j, 1+j].")
    ] = 0.3,
    workers: Annotated[int, typer.Option(help="Simulation processes.")] = 2,
    overwrite: Annotated[bool, typer.Option(help="Replace a non-empty --out.")] = False,
    params: ParamsOpt = None,
) -> None:
    """Scripted ALOHA demonstrations (ACT's recipe) as a LeRobot v3.0 data set with ground truth in sim/."""
    from pydantic import ValidationError

    from tasks.params import SampleParams
    from tasks.sample.aloha import generate_aloha

    base = load(params).sample if params is not None else SampleParams()
    try:
        sp = SampleParams.model_validate(
            {
                **base.model_dump(),
                "task": task,
                "episodes": episodes,
                "seed": seed,
                "render": render,
                "jitter": jitter,
                "workers": workers,
            }
        )
    except ValidationError as exc:
        fail(
            ValueError(
                "; ".join(
                    f"--{'.'.join(map(str, e['loc']))}: {e['msg']} (got {e.get('input')!r})"
                    for e in exc.errors()
                )
            )
        )
    man = run_guarded(generate_aloha, out, sp, progress=True, overwrite=overwrite)
    m = man.metrics
    console.print(
        f"sample aloha {sp.task}: {m['episodes']} episodes from {m['attempts']} attempts "
        f"(success {m['success_rate']:.0%}) in {m['wall_seconds']:.1f} s -> {out}"
    )


@app.command()
def info(
    path: Annotated[Path, typer.Argument(help="LeRobot dataset root.")],
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Summarise a dataset: episodes, frames, fps, features, cameras and missing videos."""
    summary = run_guarded(lambda: DatasetReader(path).summary())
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


@stage_app.command("propagate")
def stage_propagate(
    dataset: DatasetOpt,
    out: OutOpt,
    seed_labels: Annotated[
        Path,
        typer.Option(
            "--seed-labels", help="seed_labels stage folder, or a .parquet/.csv/.json segments file."
        ),
    ],
    params: ParamsOpt = None,
    episodes: Annotated[str | None, typer.Option(help="Episode subset, e.g. 0,2,5-7 (default: all).")] = None,
) -> None:
    """Carry seed labels to every episode by banded DTW, then force precision around gripper events."""
    from tasks.propagate.stage import propagate_labels

    p = load(params)
    subset = _episode_list(episodes)
    man = run_guarded(propagate_labels, dataset, seed_labels, out, p.propagate, episodes=subset)
    console.print(
        f"propagate: {man.metrics['episodes']} episodes, precision fraction "
        f"{man.metrics['precision_fraction']:.3f} -> {out}"
    )


# -- tracks, relations, seed labels; evaluate / plot segments ------------------------------------------
def _episode_list(spec: str | None) -> list[int] | None:
    """``"0,2,5-7"`` -> ``[0, 2, 5, 6, 7]``; ``None`` stays ``None``."""
    if spec is None:
        return None
    out: list[int] = []
    try:
        for part in spec.split(","):
            part = part.strip()
            if "-" in part:
                a, b = part.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            elif part:
                out.append(int(part))
    except ValueError:
        fail(ValueError(f"--episodes {spec!r}: expected comma-separated indices or ranges such as 0,2,5-7"))
    return out


@stage_app.command("tracks")
def stage_tracks(dataset: DatasetOpt, out: OutOpt, params: ParamsOpt = None) -> None:
    """Per-frame entity detections per camera (backend from params: oracle = the simulator's masks)."""
    from tasks.tracks.build import build_tracks

    p = load(params)
    man = run_guarded(build_tracks, dataset, out, p.tracks)
    auto = man.metrics.get("tracked_fraction")
    tracked = f", {auto:.1%} tracked automatically" if auto is not None else ""
    console.print(
        f"tracks ({man.backend['name']}): {man.metrics['rows']} rows ({man.metrics['detected_fraction']:.1%} detected"
        f"{tracked}) -> {out}"
    )


@stage_app.command("relations")
def stage_relations(
    dataset: DatasetOpt,
    out: OutOpt,
    tracks: Annotated[
        Path | None, typer.Option("--tracks", help="tracks stage folder (relations.source: camera).")
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """center_3d per entity (Eq. 1) and gripper-object distances r_t (Eq. 2), per frame and camera."""
    from tasks.relations.compute import compute_relations

    p = load(params)
    man = run_guarded(compute_relations, dataset, tracks, out, p.relations)
    console.print(f"relations ({p.relations.source}): {man.metrics['episodes']} episodes -> {out}")


@stage_app.command("seed_labels")
def stage_seed_labels(
    dataset: DatasetOpt,
    out: OutOpt,
    relations: Annotated[
        Path | None, typer.Option("--relations", help="relations stage folder; omit for proprioception only.")
    ] = None,
    params: ParamsOpt = None,
    episodes: Annotated[
        str | None,
        typer.Option(help="Label these episodes, each on its own (e.g. 0-19); default: the seed episode."),
    ] = None,
) -> None:
    """Casual/precision segments of the seed episode (backend from params: rules, or llm with a VLM summary)."""
    from tasks.seed_labels.chat import LlmError
    from tasks.seed_labels.stage import segment_seed

    p = load(params)
    try:
        man = run_guarded(
            segment_seed,
            dataset,
            relations,
            out,
            p.seed_labels,
            p.propagate.gripper,
            episodes=_episode_list(episodes),
        )
    except LlmError as exc:
        fail(exc)
    eps = man.metrics["episodes"]
    fell_back = man.backend.get("fallback_episodes") or {}
    note = f"; fell back to rules on episode(s) {', '.join(fell_back)}" if fell_back else ""
    console.print(
        f"seed_labels ({man.backend['name']}, from {man.backend['input']}): "
        f"{sum(v['segments'] for v in eps.values())} segments over {len(eps)} episode(s){note} -> {out}"
    )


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
    messages, stats = run_guarded(
        preview_llm_prompt, dataset, relations, p.seed_labels, p.propagate.gripper, episode, summary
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
def doctor(
    params: ParamsOpt = None,
    dataset: Annotated[
        Path | None, typer.Option("--dataset", help="Also check this dataset's inputs.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    strict: Annotated[
        bool, typer.Option(help="Exit 1 when a backend params.yaml selects cannot run.")
    ] = False,
) -> None:
    """Which perception/segmentation backends can run here, and why not (weights, GPU, endpoints)."""
    from tasks.tracks.doctor import diagnose

    checks = diagnose(load(params), dataset)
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
        Path, typer.Option("--truth", help="Truth segments: .parquet, stage folder or sample dataset.")
    ],
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Frame accuracy, macro segment IoU, segment F1@0.5, boundary MAE and segment counts."""
    from tasks.evaluate.segments import evaluate_segments

    report = run_guarded(evaluate_segments, pred, truth)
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

    path = run_guarded(plot_segments, segments, out, truth, relations, _episode_list(episodes))
    console.print(f"plot: {path}")


@stage_app.command("compile")
def stage_compile(
    dataset: DatasetOpt,
    out: OutOpt,
    labels: Annotated[
        Path,
        typer.Option(
            "--labels",
            help="propagate output folder (frame_labels.parquet or segments.parquet), or one such Parquet file, "
            "e.g. DIR/sim/phases.parquet.",
        ),
    ],
    params: ParamsOpt = None,
    progress: Annotated[
        bool, typer.Option("--progress/--no-progress", help="Progress bar over episodes.")
    ] = True,
) -> None:
    """Compile the accelerated LeRobot dataset: RBD replicas, stride-end actions, Eq. 4 chunk horizon."""
    from tasks.compile import compile_dataset

    p = load(params)
    man = run_guarded(compile_dataset, dataset, labels, out, p.compile, progress=progress)
    summary = json.loads((out / "compile.json").read_text())
    console.print(
        f"compile: {summary['source_episodes']} episodes, {summary['frames_in']} frames -> "
        f"{summary['replicas']} replicas, {summary['frames_out']} frames, mean speed-up "
        f"{summary['mean_speedup']:.2f}x, K' = {man.metrics['chunk_horizon']} -> {out}"
    )
    console.print(f"train with: {summary['lerobot_train']['command']}", soft_wrap=True)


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
    from pydantic import ValidationError

    from tasks.evaluate.policy import evaluate_policy

    p = load(params)
    update = {
        k: v for k, v in {"profile": profile, "rollouts": rollouts, "steps": steps}.items() if v is not None
    }
    try:
        ev = type(p.evaluate).model_validate({**p.evaluate.model_dump(), **update})
    except ValidationError as exc:
        fail(
            ValueError(
                "; ".join(
                    f"--{'.'.join(map(str, e['loc']))}: {e['msg']} (got {e.get('input')!r})"
                    for e in exc.errors()
                )
            )
        )
    if task not in ("transfer_cube", "insertion"):
        fail(ValueError(f"--task {task!r}: expected transfer_cube or insertion"))
    p = p.model_copy(update={"evaluate": ev})
    conds = [c.strip() for c in conditions.split(",") if c.strip()]
    man = run_guarded(
        evaluate_policy, task, conds, out, p, dataset=dataset, workers=workers, episodes=episodes
    )
    Console().print((out / "results.md").read_text())
    console.print(f"evaluate policy: {len(man.metrics)} policies -> {out}")


def _ints(option: str, text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        fail(ValueError(f"{option} {text!r}: expected comma-separated integers, e.g. 0,1,2"))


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
) -> Any:
    from pydantic import ValidationError

    from tasks.evaluate.matrix import MatrixSpec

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
        )
    except ValidationError as exc:
        fail(
            ValueError(
                "; ".join(f"--{'.'.join(map(str, e['loc'])) or 'matrix'}: {e['msg']}" for e in exc.errors())
            )
        )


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
            help="Also copy the finished cells' tables and the report here (e.g. benchmarks/results/policy_matrix)."
        ),
    ] = None,
    params: ParamsOpt = None,
) -> None:
    """Tasks x data seeds x conditions (+ the factor frontier) as cached Prefect cells; resumable."""
    from flows.commands import prefect_env

    p = load(params)
    spec = _matrix_spec(
        tasks, seeds, conditions, episodes, rollouts, steps, max_steps or None, precision, frontier_task, frontier_seeds,
        frontier_precision, frontier_casual,
    )  # fmt: skip
    from tasks.evaluate.matrix_report import publish_results, write_report

    failed: dict[str, Any] = {}
    if not report_only:
        prefect_env(project)
        from flows.evaluate_matrix import run_matrix
        from flows.publish import DataFolderBusy

        try:
            states = run_guarded(run_matrix, out, spec, p, workers=workers, project=project)
        except DataFolderBusy as exc:
            fail(exc)
        failed = {k: v for k, v in states.items() if v["state"] in ("failed", "skipped")}
        for k, v in failed.items():
            console.print(f"[red]{k}: {v['state']}[/] {v['reason'] or ''}")
    doc = run_guarded(write_report, out, spec, p)
    if publish is not None:
        publish_results(out, publish, spec, p)
    Console().print((out / "matrix.md").read_text())
    n_done = sum(c["state"] == "done" for c in doc["cells"])
    console.print(f"evaluate matrix: {n_done} of {len(doc['cells'])} cells finished -> {out}")
    if failed:
        raise typer.Exit(1)


# Flow-level commands (run, flow, lineage, report, serve, dvc-yaml) register themselves on `app`.
from flows import commands as _flow_commands  # noqa: E402,F401
