"""What every ``espada`` command shares: the consoles, option types, error handling and argument parsing.

Errors: the project's own error classes (:class:`tasks.errors.EspadaError`: bad input a person can fix)
are printed as one line and exit with code 2 (``espada -v`` adds the traceback); any other exception
is a bug and Python prints its traceback.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, NoReturn, TypeVar

import typer
from rich.console import Console

from tasks.errors import EspadaError, InputError
from tasks.locks import Busy
from tasks.params import Params, load_params

console = Console(stderr=True)
log = logging.getLogger("espada.cli")

EXIT_USER = 2
EXIT_BUSY = 3

OutOpt = Annotated[Path, typer.Option("--out", help="Output folder of the stage.")]
ParamsOpt = Annotated[Path | None, typer.Option("--params", help="params.yaml (defaults when omitted).")]
DATASET_ALIASES = ("--dataset.repo_id", "--dataset.root")
"""lerobot's spellings of ``--dataset`` (``lerobot-train --dataset.repo_id=... --dataset.root=...``)."""
EpisodesOpt = Annotated[
    str | None,
    typer.Option(
        "--episodes",
        "--dataset.episodes",
        help="Episode subset, e.g. 0,2,5-7 or lerobot's [0,2,5] (default: all).",
    ),
]
WorkersOpt = Annotated[
    int,
    typer.Option("--workers", min=1, help="Worker threads/processes (execution only: no effect on outputs)."),
]
RevisionOpt = Annotated[
    str | None,
    typer.Option(
        "--revision",
        "--dataset.revision",
        help="Hub revision (branch, tag or commit) of a --dataset repo id.",
    ),
]

OVERRIDES_HELP = (
    "Any params.yaml key can be overridden after the options, lerobot style: --propagate.rho=0.1 "
    "--compile.factors.casual=3 (validated like the file, recorded in the manifest)."
)
EXTRA_ARGS = {"allow_extra_args": True, "ignore_unknown_options": True}
"""Typer context settings of commands that take ``--section.key=value`` overrides."""

_VERBOSE = False


def set_verbose(on: bool) -> None:
    global _VERBOSE
    _VERBOSE = on


def fail(exc: BaseException | str, code: int = EXIT_USER) -> NoReturn:
    """Print a user error as one line (its traceback only with ``-v``) and exit."""
    if _VERBOSE and isinstance(exc, BaseException):
        console.print_exception(show_locals=False)
    from rich.markup import escape

    text = " ".join(str(exc).split()) if not isinstance(exc, str) else exc
    label = "busy" if code == EXIT_BUSY else "error"
    console.print(f"[bold red]{label}:[/] {escape(text)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


T = TypeVar("T")


def guarded(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    """Call ``fn``; the project's own errors become a one-line message (exit 2, busy: exit 3)."""
    try:
        return fn(*args, **kwargs)
    except Busy as exc:
        fail(exc, EXIT_BUSY)
    except EspadaError as exc:
        fail(exc)


def load(params: Path | None, overrides: Sequence[str] = ()) -> Params:
    return guarded(load_params, params, overrides)


_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


MAX_EPISODES = 1_000_000
"""The most episodes ``--episodes`` may list (``0-100000000000`` ran out of memory before this limit)."""


def parse_episodes(spec: str | None) -> list[int] | None:
    """``"0,2,5-7"`` -> ``[0, 2, 5, 6, 7]``; ``None`` stays ``None``. Empty lists, reversed ranges,
    duplicates and anything else malformed are errors naming the offending part."""
    if spec is None:
        return None
    out: list[int] = []
    text = spec.strip()
    if text.startswith("[") and text.endswith("]"):  # lerobot's --dataset.episodes=[0,2,5]
        text = text[1:-1]
    parts = text.split(",")
    for part in parts:
        m = _RANGE.match(part)
        if m is None:
            fail(
                InputError(
                    f"--episodes {spec!r}: {part.strip()!r} is not an episode index or a range like 5-7 "
                    "(comma-separated, no spaces needed)"
                )
            )
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if b < a:
            fail(InputError(f"--episodes {spec!r}: range {part.strip()!r} is reversed; write {b}-{a}"))
        if len(out) + b - a + 1 > MAX_EPISODES:
            fail(
                InputError(
                    f"--episodes {spec!r}: lists {len(out) + b - a + 1:,} episodes; at most {MAX_EPISODES:,} "
                    "(no dataset has more)"
                )
            )
        out.extend(range(a, b + 1))
    counts = Counter(out)
    dup = sorted(e for e, n in counts.items() if n > 1)
    if dup:
        fail(InputError(f"--episodes {spec!r}: episode(s) {dup} listed more than once"))
    if not out:
        fail(InputError(f"--episodes {spec!r}: no episode given"))
    return out


def overrides_from(ctx: typer.Context) -> list[str]:
    """The ``--section.key=value`` arguments left over after a command's own options."""
    out = []
    for arg in ctx.args:
        if not arg.startswith("--") or "=" not in arg or "." not in arg.split("=", 1)[0]:
            fail(
                InputError(
                    f"unexpected argument {arg!r}; parameter overrides look like --propagate.rho=0.1 "
                    f"(see {ctx.command_path} --help)"
                )
            )
        out.append(arg)
    return out


ProjectOpt = Annotated[
    Path, typer.Option("--project", help="Project root (params.yaml, dvc.yaml, .espada-cache/).")
]


def _params_path(project: Path, params: Path | None) -> Path | None:
    if params is not None:
        return params
    default = Path(project) / "params.yaml"
    return default if default.is_file() else None


def _resolve(dataset: str | None, revision: str | None) -> tuple[Path | None, dict[str, str]]:
    if dataset is None:
        if revision is not None:
            fail(InputError("--revision needs --dataset REPO_ID"))
        return None, {}
    from tasks.dataset.hub import require_info, resolve_dataset

    root, origin = guarded(resolve_dataset, dataset, revision)
    guarded(require_info, root, "the folder", InputError)
    return root, origin
