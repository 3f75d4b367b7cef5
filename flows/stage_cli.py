"""``espada stage NAME``: one command per declared stage, generated from :data:`tasks.stages.STAGES`.

Each command takes the stage's inputs as options (``--dataset``, ``--seed-labels``, ...), ``--out``,
``--params``, ``--episodes`` where the stage takes a subset, ``--workers``, ``--force``, and any
``--section.key=value`` parameter override; it calls :func:`tasks.contract.run_stage`, the same call
``dvc.yaml`` and the Prefect flows make. An output that is already up to date is left as it is
(``--force`` runs the stage anyway).
"""

from __future__ import annotations

import inspect
import shlex
from pathlib import Path
from typing import Annotated, Any

import typer

from flows.cli_common import (
    DATASET_ALIASES,
    EXTRA_ARGS,
    OVERRIDES_HELP,
    EpisodesOpt,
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
)
from tasks.stages import STAGES, Stage

stage_app = typer.Typer(no_args_is_help=True, help="Run one pipeline stage (what dvc.yaml calls).")


def train_command(out_dir: Path, flags: list[str], video_backend: str | None) -> str:
    """The ``lerobot-train`` command for a compiled dataset, shell-quoted, as it runs on this machine."""
    args = ["lerobot-train", f"--dataset.root={Path(out_dir).resolve()}", *flags]
    if video_backend:
        args.append(f"--dataset.video_backend={video_backend}")
    return shlex.join(args)


def report(stage: str, run: Any) -> None:
    """One line about what the stage did, plus the training command for compile."""
    m = run.manifest
    if not run.ran:
        console.print(f"{stage}: up to date (nothing ran) -> {run.out_dir}")
    else:
        figures = [
            f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}"
            for k, v in m.metrics.items()
            if isinstance(v, int | float) and not isinstance(v, bool)
        ]
        figures += [f"{o.path} {o.rows} rows" for o in m.outputs if o.rows is not None]
        console.print(
            f"{stage}: {', '.join(figures)} in {run.seconds:.1f} s -> {run.out_dir}",
            soft_wrap=True,
            markup=False,
        )
    if stage == "compile":
        from flows.lerobot_commands import print_commands

        print_commands(run.out_dir, console)


def run_from_cli(
    stage: str,
    given: dict[str, Any],
    out: Path,
    params: Path | None,
    episodes: str | None,
    workers: int,
    force: bool,
    revision: str | None,
    overrides: list[str],
    code: str | None = None,
) -> Any:
    from flows.code_memo import prime
    from tasks.contract import run_stage
    from tasks.dataset.hub import resolve_dataset
    from tasks.errors import InputError
    from tasks.execution import execution

    prime()  # the code hashes from the memo when the source tree is unchanged (dvc repro runs each stage)
    installed = STAGES[stage].code_sha256
    if code is not None and code != installed:
        fail(
            InputError(
                f"--code-sha256 {code[:16]}: this command was generated for other code of stage {stage!r} "
                f"than the installed espada's ({installed[:16]}); regenerate dvc.yaml with 'espada dvc-yaml'"
            )
        )
    p = load(params, overrides)
    inputs: dict[str, Path | None] = {}
    origins: dict[str, dict[str, str]] = {}
    for name, value in given.items():
        if value is None:
            inputs[name] = None
        elif name == "dataset":
            root, origin = guarded(resolve_dataset, value, revision)
            inputs[name] = root
            if origin:
                origins[name] = origin
        else:
            inputs[name] = Path(value)
    eps = parse_episodes(episodes)
    with execution(workers=workers, progress=True):
        run = guarded(run_stage, stage, inputs, p, out, eps, force, origins or None)
    report(stage, run)
    return run


def option_parameter(name: str, annotation: Any, default: Any = inspect.Parameter.empty) -> inspect.Parameter:
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=default, annotation=annotation)


def input_parameters(spec: Stage) -> list[inspect.Parameter]:
    """The stage's declared inputs as command options (``--dataset``, ``--seed-labels``, ...), with
    ``--revision`` beside a dataset; ``espada stage NAME`` and ``espada flow NAME`` both take these."""
    params = []
    for inp in spec.inputs:
        kind = str if inp.name == "dataset" else Path
        default = ... if inp.required else None
        names = (inp.option, *DATASET_ALIASES) if inp.name == "dataset" else (inp.option,)
        annotation = Annotated[kind if inp.required else kind | None, typer.Option(*names, help=inp.help)]  # type: ignore[valid-type]
        params.append(option_parameter(inp.name, annotation, default))
    if any(i.name == "dataset" for i in spec.inputs):
        params.append(option_parameter("revision", RevisionOpt, None))
    return params


def subset_parameters(spec: Stage) -> list[inspect.Parameter]:
    """``--episodes`` where the stage takes an episode subset."""
    return [option_parameter("episodes", EpisodesOpt, None)] if spec.subset else []


def _command(spec: Stage) -> Any:
    def body(**kwargs: Any) -> None:
        ctx: typer.Context = kwargs.pop("ctx")
        given = {i.name: kwargs.pop(i.name) for i in spec.inputs}
        run_from_cli(
            spec.name,
            given,
            kwargs.pop("out"),
            kwargs.pop("params"),
            kwargs.pop("episodes", None),
            kwargs.pop("workers"),
            kwargs.pop("force"),
            kwargs.pop("revision", None),
            overrides_from(ctx),
            kwargs.pop("code_sha256"),
        )

    params = [
        option_parameter("ctx", typer.Context),
        *input_parameters(spec),
        option_parameter("out", OutOpt),
        option_parameter("params", ParamsOpt, None),
        *subset_parameters(spec),
        option_parameter("workers", WorkersOpt, 2),
        option_parameter(
            "force",
            Annotated[bool, typer.Option("--force", help="Run even when the output is up to date.")],
            False,
        ),
        option_parameter(
            "code_sha256",
            Annotated[
                str | None,
                typer.Option(
                    "--code-sha256",
                    help="Refuse to run unless the stage's installed code has this hash (dvc.yaml of a "
                    "project outside the checkout records the code it was generated for this way).",
                ),
            ],
            None,
        ),
    ]
    body.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    body.__name__ = f"stage_{spec.name}"
    body.__doc__ = f"{spec.help}\n\n{OVERRIDES_HELP}"
    return body


for _spec in STAGES.values():
    stage_app.command(_spec.name, context_settings=EXTRA_ARGS)(_command(_spec))
