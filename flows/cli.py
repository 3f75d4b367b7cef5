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
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from tasks.dataset.reader import DatasetError, DatasetReader
from tasks.params import Params, ParamsError, load_params
from tasks.schemas import SchemaError

app = typer.Typer(no_args_is_help=True, add_completion=False, help="ESPADA: accelerate LeRobot demonstrations.")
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


def fail(exc: BaseException) -> Any:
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
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    warnings.simplefilter("default")


@sample_app.command("aloha")
def sample_aloha(
    out: OutOpt,
    task: Annotated[str, typer.Option(help="transfer_cube or insertion.")] = "transfer_cube",
    episodes: Annotated[int, typer.Option(help="Successful episodes to keep.")] = 50,
    seed: Annotated[int, typer.Option(help="Seed of object poses, tempo and waypoint noise.")] = 0,
    render: Annotated[str, typer.Option(help="none (state only) or top (camera video + masks).")] = "none",
    jitter: Annotated[float, typer.Option(help="Tempo jitter j: waypoint intervals scaled by U[1-j, 1+j].")] = 0.3,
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
        sp = SampleParams.model_validate({**base.model_dump(), "task": task, "episodes": episodes, "seed": seed,
                                          "render": render, "jitter": jitter, "workers": workers})
    except ValidationError as exc:
        fail(ValueError("; ".join(f"--{'.'.join(map(str, e['loc']))}: {e['msg']} (got {e.get('input')!r})"
                                  for e in exc.errors())))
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
    out.print(f"[bold]{summary['root']}[/]  LeRobot {summary['codebase_version']}  robot: {summary['robot_type']}")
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
