"""Which cells a matrix report covers: the parts of the matrix, the published cell folders that belong
to them (made with this spec's parameters) and the command that reproduces each cell.

    parts = as_parts(spec)                     # one spec, or the parts published to one results folder
    done, rows, stale = load_cells(root, plan_cells(spec, params), spec, params)
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tasks.evaluate.matrix import (
    CAMERA_OPTIONS,
    Cell,
    MatrixSpec,
    cell_cost,
    cell_params,
    frontier_cells,
    plan_cells,
    read_cell,
    read_rollouts,
)
from tasks.params import CompileParams, EvaluateParams, Params

TABLE_ORDER = ("original", "uniform2x", "entropy", "espada", "espada-truth")


STATUS_FILE = "status.json"


def section_diff(
    name: str,
    got: dict[str, Any],
    want: dict[str, Any],
    default: dict[str, Any],
    ignore: tuple[str, ...] = (),
) -> str | None:
    """How a cell's recorded params section differs from ``section`` (a params model), or None.

    An option the cell's manifest lacks was added since the cell was made: the cell ran with the
    behaviour that is now that option's default, so it differs only where this run sets another value.
    An option this version no longer has is left out (this code cannot run it any other way), and so
    are ``ignore``.
    """
    diff = [
        f"{k} {got[k]} (this matrix {want[k]})"
        if k in got
        else f"{k} not recorded, i.e. {default.get(k)} (this matrix {want[k]})"
        for k in sorted(want)
        if k not in ignore and (got[k] != want[k] if k in got else want[k] != default.get(k))
    ]
    return f"{name}." + f", {name}.".join(diff[:3]) if diff else None


def stale_reason(path: Path, cell: Cell, spec: MatrixSpec, p: Params) -> str | None:
    """Why a published cell does not belong to this matrix (made with other parameters), or None.

    Compares the cell's ``manifest.json`` (its ``evaluate`` and ``compile`` sections and precision, what
    its cache key covered besides the data and code) with what this spec would run (see
    :func:`section_diff` for options added or removed since the cell was made).
    """
    f = Path(path) / "manifest.json"
    if not f.is_file():
        return "no manifest.json"
    params = json.loads(f.read_text()).get("params", {})
    want = cell_params(p, spec, cell)
    if params.get("precision") != spec.precision:
        return f"precision {params.get('precision')}, this matrix {spec.precision}"
    reason = section_diff(
        "evaluate",
        params.get("evaluate") or {},
        want.evaluate.model_dump(mode="json"),
        EvaluateParams().model_dump(mode="json"),
    )
    if reason is None and cell.condition != "original":
        reason = section_diff(
            "compile",
            params.get("compile") or {},
            want.compile.model_dump(mode="json"),
            CompileParams().model_dump(mode="json"),
            CAMERA_OPTIONS,
        )
    return reason


def load_cells(
    root: Path, cells: list[Cell], spec: MatrixSpec | None = None, p: Params | None = None
) -> tuple[dict[Cell, dict[str, Any]], list[dict[str, Any]], dict[Cell, str]]:
    """Published cells among ``cells`` (their ``cell.json``), all their rollouts, and (with ``spec`` and
    ``p``) the cells left out because they were made with other parameters, with the reason."""
    done: dict[Cell, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    stale: dict[Cell, str] = {}
    for c in cells:
        info = read_cell(c.path(root))
        if info is None or not (c.path(root) / "rollouts.csv").is_file():
            continue
        if spec is not None and p is not None:
            why = stale_reason(c.path(root), c, spec, p)
            if why is not None:
                stale[c] = why
                continue
        # what it cost: its run record (timings are not in the folder), or cell.json of older cells
        done[c] = {**info, "cost": cell_cost(c.path(root)) or {}}
        rows += read_rollouts(c.path(root))
    return done, rows, stale


Parts = MatrixSpec | Sequence[MatrixSpec]
"""What one report covers: a matrix spec, or the specs of its parts (say the five-condition matrix with
its transfer-cube frontier, then a frontier on insertion run later): the report is their union."""


SHARED = ("episodes", "rollouts", "steps", "max_steps", "precision", "seed_stride")
"""The settings every part of one report must share: its numbers are compared across parts."""


def as_parts(spec: Parts) -> tuple[MatrixSpec, ...]:
    """``spec`` as a tuple of parts; parts that differ in a :data:`SHARED` setting are an error."""
    parts = (spec,) if isinstance(spec, MatrixSpec) else tuple(spec)
    if not parts:
        raise ValueError("a matrix report needs at least one matrix spec")
    for i, part in enumerate(parts[1:], 1):
        diff = [
            f"{k} {getattr(part, k)} (part 0: {getattr(parts[0], k)})"
            for k in SHARED
            if getattr(part, k) != getattr(parts[0], k)
        ]
        if diff:
            raise ValueError(
                f"matrix part {i} differs from part 0 in {', '.join(diff)}: one report compares cells made alike"
            )
    return parts


def plan_parts(parts: tuple[MatrixSpec, ...], p: Params) -> dict[Cell, MatrixSpec]:
    """Every cell of every part, in plan order, each with the first part that plans it."""
    plan: dict[Cell, MatrixSpec] = {}
    for part in parts:
        for c in plan_cells(part, p):
            plan.setdefault(c, part)
    return plan


def frontier_plan(parts: tuple[MatrixSpec, ...], p: Params) -> dict[str, dict[tuple[int, int], list[Cell]]]:
    """Per frontier task (in the parts' order), per factor pair (sorted), its cells over the parts."""
    out: dict[str, dict[tuple[int, int], list[Cell]]] = {}
    for part in parts:
        if not part.frontier_task:
            continue
        pairs = out.setdefault(part.frontier_task, {})
        for pair, cells in frontier_cells(part, p).items():
            have = pairs.setdefault(pair, [])
            have += [c for c in cells if c not in have]
    return {t: dict(sorted(pairs.items())) for t, pairs in out.items()}


def ordered(xs: Any) -> list[Any]:
    return list(dict.fromkeys(xs))


def reproduce_command(c: Cell, spec: MatrixSpec) -> str:
    """The ``espada evaluate matrix`` command that (re)builds just this cell (and what it needs)."""
    common = (
        f"--episodes {spec.episodes} --rollouts {spec.rollouts} --max-steps {spec.max_steps or 0} "
        f"--precision {spec.precision}"
    )
    if spec.steps:
        common += f" --steps {spec.steps}"
    common += " --out data/eval/matrix --params params.yaml"
    v = spec.variant(c.variant) if c.variant else None
    if v is not None:  # the plan adds original and the base the variant re-rolls
        return (
            f"espada evaluate matrix --tasks {c.task} --seeds {c.seed} --conditions original "
            f"--variants {shlex.quote(v.spec_text())} --frontier-task none {common}"
        )
    if c.factors is not None:
        pr, ca = c.factors
        return (
            f"espada evaluate matrix --tasks {c.task} --seeds {c.seed} --conditions original --frontier-task {c.task} "
            f"--frontier-seeds {c.seed} --frontier-precision {pr} --frontier-casual {ca} {common}"
        )
    conds = "original,entropy" if c.condition == "entropy" else c.condition
    return f"espada evaluate matrix --tasks {c.task} --seeds {c.seed} --conditions {conds} --frontier-task none {common}"


def full_command(spec: MatrixSpec) -> str:
    """The ``espada evaluate matrix`` command of one matrix part."""
    j = lambda xs: ",".join(map(str, xs))  # noqa: E731
    cmd = (
        f"espada evaluate matrix --tasks {j(spec.tasks)} --seeds {j(spec.seeds)} --conditions {shlex.quote(j(spec.conditions))} "
        f"--episodes {spec.episodes} --rollouts {spec.rollouts} --max-steps {spec.max_steps or 0} "
        f"--precision {spec.precision}"
    )
    if spec.steps:
        cmd += f" --steps {spec.steps}"
    cmd += "".join(f" --variants {shlex.quote(v.spec_text())}" for v in spec.variants)
    if spec.frontier_task:
        cmd += (
            f" --frontier-task {spec.frontier_task} --frontier-seeds {j(spec.frontier_seeds)} "
            f"--frontier-precision {j(spec.frontier_precision)} --frontier-casual {j(spec.frontier_casual)}"
        )
    else:
        cmd += " --frontier-task none"
    return cmd + " --out data/eval/matrix --params params.yaml"


def cell_id(c: Cell) -> str:
    return f"{c.task}/seed{c.seed}/{c.name}"


def read_status(root: Path) -> dict[str, Any]:
    f = Path(root) / STATUS_FILE
    if not f.is_file():
        return {}
    try:
        return dict(json.loads(f.read_text()).get("cells", {}))
    except (json.JSONDecodeError, AttributeError):
        return {}


PARTS_FILE = "parts.json"
"""The specs of the matrix parts published to a results folder (``cells/parts.json``): a later part
published there without ``report_spec`` is reported together with them."""


def published_parts(dest: Path) -> list[MatrixSpec]:
    """The parts recorded in ``dest`` (none before the first publish); a broken record is an error."""
    f = Path(dest) / "cells" / PARTS_FILE
    if not f.is_file():
        return []
    try:
        return [MatrixSpec.model_validate(x) for x in json.loads(f.read_text())]
    except (json.JSONDecodeError, TypeError, ValueError) as exc:
        raise ValueError(f"{f}: expected a JSON list of matrix specs ({exc})") from exc


def with_part(parts: list[MatrixSpec], spec: MatrixSpec) -> tuple[MatrixSpec, ...]:
    """``parts`` and ``spec`` (once), checked to share their settings; a mismatch names the fix."""
    out = parts if spec in parts else [*parts, spec]
    try:
        return as_parts(out)
    except ValueError as exc:
        raise ValueError(
            f"{exc}. The results folder holds parts made with other settings: publish elsewhere, or name "
            "the whole matrix (report_spec / --report-spec-json)"
        ) from exc
