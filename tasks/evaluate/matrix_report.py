"""Tables and figures of the evaluation matrix from whatever cells have finished.

    report = write_report(root, spec, params, out=root)     # matrix.md, matrix.png, frontier.png, cells.csv

Reads the published cell folders under ``root`` (``<task>/seed<k>/<cell>/cell.json`` and
``rollouts.csv``), never anything a cell did not publish; cells of the plan without a folder are listed
as *not run* (or as failed, with the flow's reason from ``status.json``), never filled in. Every number
states its ``n``. Statistics are those of :mod:`tasks.evaluate.policy_stats`.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from tasks.evaluate.matrix import (
    CAMERA_OPTIONS,
    PAPER_FACTORS,
    Cell,
    MatrixSpec,
    cell_params,
    frontier_cells,
    plan_cells,
    read_cell,
    read_rollouts,
)
from tasks.evaluate.policy_metrics import BASELINE
from tasks.evaluate.policy_stats import RolloutSet, condition_summary, paired_difference
from tasks.params import CompileParams, EvaluateParams, Params

TABLE_ORDER = ("original", "uniform2x", "entropy", "espada", "espada-truth")
STATUS_FILE = "status.json"


def _section_diff(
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
    :func:`_section_diff` for options added or removed since the cell was made).
    """
    f = Path(path) / "manifest.json"
    if not f.is_file():
        return "no manifest.json"
    params = json.loads(f.read_text()).get("params", {})
    want = cell_params(p, spec, cell)
    if params.get("precision") != spec.precision:
        return f"precision {params.get('precision')}, this matrix {spec.precision}"
    reason = _section_diff(
        "evaluate",
        params.get("evaluate") or {},
        want.evaluate.model_dump(mode="json"),
        EvaluateParams().model_dump(mode="json"),
    )
    if reason is None and cell.condition != "original":
        reason = _section_diff(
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
        done[c] = info
        rows += read_rollouts(c.path(root))
    return done, rows, stale


def _f(x: Any, spec: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def _ci(s: dict[str, Any], key: str, spec: str = ".2f", pct: bool = False) -> str:
    v, lo, hi = s.get(key), s.get(f"{key}_lo"), s.get(f"{key}_hi")
    if pct:
        return f"{_f(100 * v, '.1f') if v is not None else '-'} [{_f(100 * lo, '.1f') if lo is not None else '-'}, {_f(100 * hi, '.1f') if hi is not None else '-'}]"
    return f"{_f(v, spec)} [{_f(lo, spec)}, {_f(hi, spec)}]"


def _mean(xs: list[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else math.nan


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


def _ordered(xs: Any) -> list[Any]:
    return list(dict.fromkeys(xs))


def summarise_matrix(root: Path, spec: Parts, p: Params) -> dict[str, Any]:
    """Everything the report shows, as plain data (also written to ``summary.json``)."""
    parts = as_parts(spec)
    owner = plan_parts(parts, p)
    plan = list(owner)
    done: dict[Cell, dict[str, Any]] = {}
    rows: list[dict[str, Any]] = []
    stale_cells: dict[Cell, str] = {}
    for part in parts:
        got, got_rows, got_stale = load_cells(root, [c for c in plan if owner[c] is part], part, p)
        done |= got
        rows += got_rows
        stale_cells |= got_stale
    rolls = RolloutSet.from_rows(rows)
    status = _read_status(root)
    out: dict[str, Any] = {"tasks": {}, "frontiers": [], "cells": [], "cpu_hours": 0.0}
    tasks = _ordered(t for part in parts for t in part.tasks)
    conditions = {c for part in parts for c in part.conditions}
    variants = {v.name: v for part in parts for v in part.variants}
    for c in plan:
        info = done.get(c)
        st = status.get(_cell_id(c), {}).get("state", "not run")
        if st in ("done", "cached"):  # the flow said done, but the folder is not (or no longer) there
            st = "not run"
        v = owner[c].variant(c.variant) if c.variant else None
        entry = {
            **c.as_dict(),
            "name": c.name,
            "variant": v.spec_text() if v is not None else "",
            "state": "done" if info else st,
            "command": reproduce_command(c, owner[c]),
        }
        if not info and c in stale_cells:
            entry["state"] = "not run"
            entry["reason"] = f"the folder holds a cell made with other parameters: {stale_cells[c]}"
        elif not info and st == "failed":
            entry["reason"] = status.get(_cell_id(c), {}).get("reason")
        if info:
            cost = info["cost"]
            entry |= {
                "successes": info["successes"],
                "rollouts": info["rollouts"],
                "K": info["chunk_size"],
                "seconds": cost["seconds"],
                "cpu_seconds": cost["cpu_seconds"],
                "seconds_per_step": cost["seconds_per_step"],
                "seconds_per_rollout": cost["seconds_per_rollout"],
            }
            out["cpu_hours"] += cost["cpu_seconds"] / 3600
        out["cells"].append(entry)
    for task in tasks:
        # every condition with rollouts (a variant's base is planned for it), then the variants
        planned = {c.name for c in plan if c.task == task and not c.variant}
        conds = [c for c in TABLE_ORDER if (c in conditions or c in planned) and rolls.seeds(task, c)]
        conds += [n for n in variants if rolls.seeds(task, n)]
        tdoc: dict[str, Any] = {"conditions": [], "per_seed": [], "truth_gap": None}
        for cond in conds:
            s = condition_summary(rolls, task, cond)
            cells = [c for c in done if c.task == task and c.name == cond]
            s["K"] = sorted({done[c]["chunk_size"] for c in cells})
            s["seconds_per_step"] = _mean([done[c]["cost"]["seconds_per_step"] for c in cells])
            s["seconds_per_rollout"] = _mean([done[c]["cost"]["seconds_per_rollout"] for c in cells])
            s["env_ms_per_step"] = _mean([done[c]["cost"]["env_ms_per_step"] for c in cells])
            s["policy_ms_per_step"] = _mean([done[c]["cost"]["policy_ms_per_step"] for c in cells])
            s["train_frames"] = _mean([done[c]["train_frames"] for c in cells])
            s["label_accuracy"] = _mean([done[c].get("label_frame_accuracy") or math.nan for c in cells])
            split = [done[c]["cost"].get("step_split") or {} for c in cells]
            s["step_split"] = {
                k: _mean([d.get(k, math.nan) for d in split])
                for k in ("sample", "forward", "backward", "optimizer")
            }
            s["cpu_hours"] = sum(done[c]["cost"]["cpu_seconds"] for c in cells) / 3600
            if cond in variants:
                s["variant"] = variants[cond].spec_text()
                s["execution_only"] = variants[cond].execution_only
            if cond != BASELINE and s["paired_seeds"]:
                s["vs_original"] = paired_difference(rolls, task, cond)
            tdoc["conditions"].append(s)
            if cond != BASELINE:
                for seed in rolls.seeds(task, cond):
                    if (task, seed, BASELINE) in rolls.strata:
                        d = paired_difference(rolls, task, cond, seed)
                        one = condition_summary(_only(rolls, task, seed), task, cond)
                        d["success_rate"] = one["success_rate"]
                        d["successes"] = one["successes"]
                        d["rollouts"] = one["rollouts"]
                        d["speedup"] = one["speedup"]
                        d["speedup_lo"], d["speedup_hi"] = one["speedup_lo"], one["speedup_hi"]
                        tdoc["per_seed"].append(d)
        if rolls.seeds(task, "espada") and rolls.seeds(task, "espada-truth"):
            tdoc["truth_gap"] = paired_difference(rolls, task, "espada", baseline="espada-truth")
        tdoc["targets"] = targets(tdoc)
        tdoc["variant_targets"] = {
            s["condition"]: targets(tdoc, s) for s in tdoc["conditions"] if s["condition"] in variants
        }
        out["tasks"][task] = tdoc
    for task, pairs in frontier_plan(parts, p).items():
        entries: list[dict[str, Any]] = []
        for (pr, ca), cells in pairs.items():
            have = [c for c in cells if c in done]
            fe: dict[str, Any] = {
                "precision": pr,
                "casual": ca,
                "paper": (pr, ca) in PAPER_FACTORS,
                "seeds": [c.seed for c in have],
                "planned_seeds": [c.seed for c in cells],
            }
            if have:
                names = {c.name for c in have}
                sub = _only(rolls, task, None, names=names | {BASELINE}, seeds={c.seed for c in have})
                # One name per factor pair: merge frontier cells of different seeds under one label.
                merged = _rename(sub, names, f"p{pr}c{ca}")
                s = condition_summary(merged, task, f"p{pr}c{ca}")
                fe |= {k: v for k, v in s.items() if k not in ("task", "condition", "seeds")}
                fe["K"] = sorted({done[c]["chunk_size"] for c in have})
                fe["data_speedup"] = _mean(
                    [(done[c].get("compile") or {}).get("mean_speedup", math.nan) for c in have]
                )
                if s["paired_seeds"]:
                    fe["vs_original"] = paired_difference(merged, task, f"p{pr}c{ca}")
            entries.append(fe)
        rec = recommend(entries)
        fr: dict[str, Any] = {"task": task, "pairs": entries, "recommended": rec}
        if rec is not None and task in out["tasks"]:
            best = next(
                f for f in entries if (f["precision"], f["casual"]) == (rec["precision"], rec["casual"])
            )
            fr["targets_at_recommended"] = targets(out["tasks"][task], best)
        out["frontiers"].append(fr)
    return out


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
        f"espada evaluate matrix --tasks {j(spec.tasks)} --seeds {j(spec.seeds)} --conditions {j(spec.conditions)} "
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


def _cell_id(c: Cell) -> str:
    return f"{c.task}/seed{c.seed}/{c.name}"


def _read_status(root: Path) -> dict[str, Any]:
    f = Path(root) / STATUS_FILE
    if not f.is_file():
        return {}
    try:
        return dict(json.loads(f.read_text()).get("cells", {}))
    except (json.JSONDecodeError, AttributeError):
        return {}


def _only(
    rolls: RolloutSet,
    task: str,
    seed: int | None,
    names: set[str] | None = None,
    seeds: set[int] | None = None,
) -> RolloutSet:
    out = RolloutSet()
    for (t, s, c), st in rolls.strata.items():
        if t != task or (seed is not None and s != seed) or (seeds is not None and s not in seeds):
            continue
        if names is not None and c not in names:
            continue
        out.strata[(t, s, c)] = st
    return out


def _rename(rolls: RolloutSet, names: set[str], new: str) -> RolloutSet:
    out = RolloutSet()
    for (t, s, c), st in rolls.strata.items():
        out.strata[(t, s, new if c in names and c != BASELINE else c)] = st
    return out


def targets(tdoc: dict[str, Any], pair: dict[str, Any] | None = None) -> dict[str, Any]:
    """The issue's targets for one task, judged from the numbers (None where a number is missing): for
    the ``espada`` condition, or (``pair``) for a frontier factor pair against the task's other
    conditions; a pair has no ``espada-truth`` cell, so its truth gap is None."""
    by = {s["condition"]: s for s in tdoc["conditions"]}
    e = pair if pair is not None else by.get("espada")
    res: dict[str, Any] = {}
    if e is None:
        return res
    res["speedup_at_least_1.8"] = bool(e["speedup"] >= 1.8) if math.isfinite(e["speedup"]) else None
    res["speedup_ci_lower"] = e["speedup_lo"]
    vs = e.get("vs_original")
    res["success_drop_at_most_5_points"] = bool(vs["diff"] >= -0.05) if vs else None
    res["success_drop_ci_lower"] = vs["diff_lo"] if vs else None
    # espada-truth is espada with perfect labels, a reference rather than a competitor.
    # a pair (or a variant) stands in for the espada condition; other variants are no rivals
    rivals = {**{c: s for c, s in by.items() if c in TABLE_ORDER}, "espada": e}
    tps = {
        c: s["throughput"]
        for c, s in rivals.items()
        if c != "espada-truth" and math.isfinite(s.get("throughput", math.nan))
    }
    res["highest_throughput_of_original_uniform2x_entropy_espada"] = (
        bool(max(tps, key=lambda c: tps[c]) == "espada") if len(tps) > 1 and "espada" in tps else None
    )
    gap = tdoc.get("truth_gap") if pair is None else None
    res["within_3_points_of_truth"] = bool(abs(gap["diff"]) <= 0.03) if gap and gap["pairs"] else None
    return res


def recommend(frontier: list[dict[str, Any]], max_drop: float = 0.05) -> dict[str, Any] | None:
    """The factor pair with the highest throughput among those whose paired success difference against
    ``original`` is no worse than ``-max_drop`` (point estimate); None until a pair qualifies."""
    ok = [
        f
        for f in frontier
        if f.get("vs_original")
        and f["vs_original"]["diff"] >= -max_drop
        and math.isfinite(f.get("throughput", math.nan))
    ]
    if not ok:
        return None
    best = max(ok, key=lambda f: f["throughput"])
    return {
        "precision": best["precision"],
        "casual": best["casual"],
        "throughput": best["throughput"],
        "speedup": best["speedup"],
        "success_rate": best["success_rate"],
        "rule": f"highest throughput with success at most {100 * max_drop:.0f} points under original",
    }


# -- Markdown --------------------------------------------------------------------------------------------
def markdown(doc: dict[str, Any], spec: Parts, p: Params) -> str:
    parts = as_parts(spec)
    spec = parts[0]  # the SHARED settings
    ev = p.evaluate
    steps = spec.steps or ev.steps
    lines = [
        "# Policy evaluation matrix",
        "",
        f"State ACT (dim {ev.dim_model}, {ev.n_encoder_layers} encoder / {ev.n_decoder_layers} decoder layers, CVAE 4 "
        f"layers), {steps} training steps, batch {ev.batch_size}, {spec.precision}; {spec.episodes} scripted episodes "
        f"per data seed (a fresh sample per seed); {spec.rollouts} rollouts per cell from environment seeds "
        f"{ev.eval_seed} + {spec.seed_stride} x seed + i, the same for every condition of a seed, at most "
        f"{spec.max_steps or ev.max_steps} control steps at 50 Hz (success = gym-aloha's maximum reward). Intervals are 95 %: "
        "Wilson for success, paired stratified bootstrap (2,000 draws) for the rest; n is given with every number.",
        "",
    ]
    for task, t in doc["tasks"].items():
        lines += [f"## {task}", ""]
        if not t["conditions"]:
            lines += ["No finished cells.", ""]
            continue
        lines += [
            "| condition | seeds | success % [95 % CI] (k/n) | vs original, points [CI] (pairs) | mean length of "
            "successes [CI] (n) | speed-up [CI] | throughput [CI] | K' | label acc. |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for s in t["conditions"]:
            vs = s.get("vs_original")
            vs_txt = (
                f"{_f(100 * vs['diff'], '+.1f')} [{_f(100 * vs['diff_lo'], '+.1f')}, {_f(100 * vs['diff_hi'], '+.1f')}] ({vs['pairs']})"
                if vs
                else "-"
            )
            lines.append(
                f"| {s['condition']} | {len(s['seeds'])} | {_ci(s, 'success_rate', pct=True)} ({s['successes']}/{s['rollouts']}) | "
                f"{vs_txt} | {_ci(s, 'mean_length', '.1f')} ({s['mean_length_n']}) | {_ci(s, 'speedup')} | "
                f"{_ci(s, 'throughput')} | {', '.join(map(str, s['K']))} | {_f(s['label_accuracy'], '.3f')} |"
            )
        lines += ["", "Per data seed, paired on the same environment seeds:", ""]
        lines += [
            "| seed | condition | success (k/n) | vs original, points [CI] | discordant b / c | McNemar p | speed-up [CI] |",
            "|---|---|---|---|---|---|---|",
        ]
        for d in sorted(
            t["per_seed"],
            key=lambda d: (
                d["seeds"][0],
                TABLE_ORDER.index(d["condition"]) if d["condition"] in TABLE_ORDER else 99,
            ),
        ):
            lines.append(
                f"| {d['seeds'][0]} | {d['condition']} | {_f(d['success_rate'])} ({d['successes']}/{d['rollouts']}) | "
                f"{_f(100 * d['diff'], '+.1f')} [{_f(100 * d['diff_lo'], '+.1f')}, {_f(100 * d['diff_hi'], '+.1f')}] | "
                f"{d['b']} / {d['c']} | {_f(d['p_mcnemar'], '.3f')} | {_ci(d, 'speedup')} |"
            )
        gap = t.get("truth_gap")
        if gap and gap["pairs"]:
            lines += [
                "",
                f"espada - espada-truth (label error alone): {_f(100 * gap['diff'], '+.1f')} points "
                f"[{_f(100 * gap['diff_lo'], '+.1f')}, {_f(100 * gap['diff_hi'], '+.1f')}] over {gap['pairs']} paired "
                f"rollouts (seeds {', '.join(map(str, gap['seeds']))}), McNemar p = {_f(gap['p_mcnemar'], '.3f')}.",
            ]
        tg = t.get("targets") or {}
        if tg:
            lines += ["", f"Targets: {_targets_text(tg)}."]
        for name, vt in (t.get("variant_targets") or {}).items():
            lines += ["", f"Targets of variant {name} (in place of espada): {_targets_text(vt)}."]
        vs_rows = [s for s in t["conditions"] if s.get("variant")]
        if vs_rows:
            lines += ["", "Variants: " + "; ".join(
                f"`{s['variant']}`" + (" (re-rolls its base's policy, not retrained)" if s["execution_only"] else "")
                for s in vs_rows
            ) + "."]  # fmt: skip
        lines += [""]
    for fr in doc["frontiers"]:
        lines += [
            f"## Frontier: espada labels, factor pairs ({fr['task']})",
            "",
            "| precision / casual | paper | seeds | success % [CI] (k/n) | vs original, points [CI] | speed-up [CI] | "
            "throughput [CI] | K' | data speed-up |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for f in fr["pairs"]:
            if not f["seeds"]:
                lines.append(
                    f"| {f['precision']} / {f['casual']} | {'yes' if f['paper'] else ''} | 0 of {len(f['planned_seeds'])} | not run | | | | | |"
                )
                continue
            vs = f.get("vs_original")
            lines.append(
                f"| {f['precision']} / {f['casual']} | {'yes' if f['paper'] else ''} | {len(f['seeds'])} of {len(f['planned_seeds'])} | "
                f"{_ci(f, 'success_rate', pct=True)} ({f['successes']}/{f['rollouts']}) | "
                f"{(_f(100 * vs['diff'], '+.1f') + ' [' + _f(100 * vs['diff_lo'], '+.1f') + ', ' + _f(100 * vs['diff_hi'], '+.1f') + ']') if vs else '-'} | "
                f"{_ci(f, 'speedup')} | {_ci(f, 'throughput')} | {', '.join(map(str, f['K']))} | {_f(f['data_speedup'])}x |"
            )
        rec = fr.get("recommended")
        lines += [
            "",
            (
                f"Recommended for {fr['task']} (rule: {rec['rule']}): precision {rec['precision']}, casual {rec['casual']} "
                f"(throughput {rec['throughput']:.2f}, speed-up {rec['speedup']:.2f}x, success {100 * rec['success_rate']:.1f} %)."
                + (
                    f" Targets at this pair: {_targets_text(fr['targets_at_recommended'])}."
                    if fr.get("targets_at_recommended")
                    else ""
                )
                if rec
                else f"No recommendation for {fr['task']}: "
                + (
                    "every factor pair loses more than 5 points of success against original."
                    if any(f.get("vs_original") for f in fr["pairs"])
                    else "no factor pair has finished cells with a paired original yet."
                )
            ),
            "",
        ]
    lines += cost_lines(doc)
    lines += [
        "## Cells",
        "",
        "| cell | state | success | K' | seconds | CPU seconds | s/step | s/rollout |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in doc["cells"]:
        if c["state"] == "done":
            lines.append(
                f"| {c['task']}/seed{c['seed']}/{c['name']} | done | {c['successes']}/{c['rollouts']} | {c['K']} | "
                f"{c['seconds']:.0f} | {c['cpu_seconds']:.0f} | {c['seconds_per_step']:.3f} | {c['seconds_per_rollout']:.2f} |"
            )
        else:
            why = f" ({c['reason']})" if c.get("reason") else ""
            lines.append(f"| {c['task']}/seed{c['seed']}/{c['name']} | {c['state']}{why} | | | | | | |")
    n_done = sum(c["state"] == "done" for c in doc["cells"])
    lines += [
        "",
        f"{n_done} of {len(doc['cells'])} cells finished; CPU time of the finished cells: {doc['cpu_hours']:.2f} h.",
        "",
        "The whole matrix (resumable: finished cells are not trained again)"
        + (":" if len(parts) == 1 else f", in {len(parts)} parts:"),
        "",
        *(f"    {full_command(part)}" for part in parts),
        "",
        "Each cell on its own (and what it needs): the `command` column of `cells.csv`.",
        "",
    ]
    return "\n".join(lines)


def _targets_text(tg: dict[str, Any]) -> str:
    return "; ".join(
        f"{k.replace('_', ' ')}: {_f(v, '.3f') if isinstance(v, float) else v}" for k, v in tg.items()
    )


def cost_lines(doc: dict[str, Any]) -> list[str]:
    lines = [
        "## Cost per cell (means over finished cells)",
        "",
        "| task | condition | K' | train s/step | split sample / fwd / bwd / opt (ms) | s/rollout | env ms/step "
        "| policy ms/step | CPU h (all seeds) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for task, t in doc["tasks"].items():
        for s in t["conditions"]:
            sp = s["step_split"]
            lines.append(
                f"| {task} | {s['condition']} | {', '.join(map(str, s['K']))} | {_f(s['seconds_per_step'], '.3f')} | "
                f"{' / '.join(_f(1000 * sp[k], '.1f') for k in ('sample', 'forward', 'backward', 'optimizer'))} | "
                f"{_f(s['seconds_per_rollout'])} | {_f(s['env_ms_per_step'])} | {_f(s['policy_ms_per_step'])} | {_f(s['cpu_hours'])} |"
            )
    return [*lines, ""]


# -- figures ------------------------------------------------------------------------------------------
def plot_matrix(doc: dict[str, Any], out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = [t for t, d in doc["tasks"].items() if d["conditions"]]
    if not tasks:
        return None
    panels = (
        ("success_rate", "success rate"),
        ("speedup", "speed-up vs original"),
        ("throughput", "throughput"),
    )
    fig, axes = plt.subplots(len(tasks), 3, figsize=(13, 3.8 * len(tasks)), squeeze=False)
    colors = {
        "original": "#7f7f7f",
        "uniform2x": "#1f77b4",
        "entropy": "#ff7f0e",
        "espada": "#2ca02c",
        "espada-truth": "#98df8a",
    }
    for row, task in zip(axes, tasks, strict=True):
        conds = doc["tasks"][task]["conditions"]
        for ax, (key, name) in zip(row, panels, strict=True):
            for i, s in enumerate(conds):
                v, lo, hi = s[key], s[f"{key}_lo"], s[f"{key}_hi"]
                v0 = v if math.isfinite(v) else 0.0
                ax.bar(i, v0, color=colors.get(s["condition"], "#9467bd"))
                if math.isfinite(lo) and math.isfinite(hi):
                    ax.errorbar(
                        i, v0, yerr=[[max(v0 - lo, 0)], [max(hi - v0, 0)]], color="k", capsize=4, lw=1
                    )
                n = s["rollouts"] if key == "success_rate" else s[f"{key}_n"]
                ax.annotate(
                    f"{_f(v)}\nn={n}",
                    (i, max(hi, v0) if math.isfinite(hi) else v0),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                    xytext=(0, 2),
                    textcoords="offset points",
                )
            ax.set_xticks(range(len(conds)), [s["condition"] for s in conds], fontsize=8, rotation=15)
            ax.set_title(f"{task}: {name}", fontsize=9)
            if key == "success_rate":
                ax.set_ylim(0, 1.2)
            else:
                ax.set_ylim(0, ax.get_ylim()[1] * 1.15)
    fig.suptitle(
        "95 % intervals: Wilson (success), paired stratified bootstrap (speed-up, throughput); n = rollouts",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, out)


def plot_frontier(doc: dict[str, Any], out: Path) -> Path | None:
    """Speed-up against success per factor pair, one panel per frontier task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fronts = [fr for fr in doc.get("frontiers", []) if any(f.get("seeds") for f in fr["pairs"])]
    if not fronts:
        return None
    fig, axes = plt.subplots(1, len(fronts), figsize=(7.5 * len(fronts), 5.5), squeeze=False)
    for ax, fr in zip(axes[0], fronts, strict=True):
        _frontier_panel(ax, doc, fr)
    fig.tight_layout()
    return _save(fig, out)


def _frontier_panel(ax: Any, doc: dict[str, Any], fr: dict[str, Any]) -> None:
    task = fr["task"]
    base = next(
        (s for s in doc["tasks"].get(task, {}).get("conditions", []) if s["condition"] == BASELINE), None
    )
    if base:
        ax.errorbar(
            1.0,
            base["success_rate"],
            yerr=[
                [base["success_rate"] - base["success_rate_lo"]],
                [base["success_rate_hi"] - base["success_rate"]],
            ],
            fmt="s",
            color="#7f7f7f",
            capsize=3,
            label=f"original (n={base['rollouts']})",
        )
    for f in fr["pairs"]:
        if not f.get("seeds"):
            continue
        x, y = f["speedup"], f["success_rate"]
        if not math.isfinite(x):
            continue
        xerr = (
            [[max(x - f["speedup_lo"], 0)], [max(f["speedup_hi"] - x, 0)]]
            if math.isfinite(f["speedup_lo"])
            else None
        )
        yerr = [[y - f["success_rate_lo"]], [f["success_rate_hi"] - y]]
        ax.errorbar(
            x,
            y,
            xerr=xerr,
            yerr=yerr,
            fmt="*" if f["paper"] else "o",
            ms=13 if f["paper"] else 6,
            color="#d62728" if f["paper"] else "#2ca02c",
            capsize=3,
            lw=1,
        )
        ax.annotate(
            f"{f['precision']}/{f['casual']} K'={','.join(map(str, f['K']))}\nn={f['rollouts']}",
            (x, y),
            fontsize=7,
            xytext=(5, -12),
            textcoords="offset points",
        )
    rec = fr.get("recommended")
    if rec:
        ax.scatter(
            [rec["speedup"]],
            [rec["success_rate"]],
            s=300,
            facecolors="none",
            edgecolors="k",
            label=f"recommended {rec['precision']}/{rec['casual']}",
        )
    ax.scatter([], [], marker="*", s=120, color="#d62728", label="paper's settings (1/3, 2/4)")
    ax.set_xlabel("speed-up vs original (mean length of successes), 95 % bootstrap CI")
    ax.set_ylabel("success rate, 95 % Wilson CI")
    ax.set_title(f"{task}: espada labels, precision / casual factors", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    ax.grid(alpha=0.3)


def _save(fig: Any, out: Path) -> Path:
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return out


def write_report(root: Path, spec: Parts, p: Params, out: Path | None = None) -> dict[str, Any]:
    """``matrix.md``, ``summary.json``, ``cells.csv``, ``matrix.png`` and ``frontier.png`` in ``out``
    (``spec``: the matrix, or its parts; see :data:`Parts`)."""
    out = Path(out or root)
    out.mkdir(parents=True, exist_ok=True)
    doc = summarise_matrix(Path(root), spec, p)
    _write_text(out / "matrix.md", markdown(doc, spec, p))
    _write_text(out / "summary.json", json.dumps(_clean(doc), indent=1, default=_json))
    cols = [
        "task",
        "seed",
        "name",
        "variant",
        "state",
        "successes",
        "rollouts",
        "K",
        "seconds",
        "cpu_seconds",
        "seconds_per_step",
        "seconds_per_rollout",
        "reason",
        "command",
    ]
    tmp = out / f".cells.csv.tmp-{os.getpid()}"
    with tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(doc["cells"])
    os.replace(tmp, out / "cells.csv")
    plot_matrix(doc, out / "matrix.png")
    plot_frontier(doc, out / "frontier.png")
    return doc


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _clean(o: Any) -> Any:
    """NaN and infinities as null (strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json(o: Any) -> Any:
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)


PUBLISHED_FILES = ("rollouts.csv", "train.csv", "cell.json", "manifest.json")


def publish_results(
    root: Path, dest: Path, spec: MatrixSpec, p: Params, report_spec: Parts | None = None
) -> dict[str, Any]:
    """Copy every finished cell's small tables to ``dest/cells/<task>/seed<k>/<cell>/`` and write the
    report there (what ``benchmarks/results/policy_matrix`` holds); policies and data stay behind.

    ``report_spec`` is the matrix the report covers when this run is one part of it (say ``--seeds 2``
    on a second machine, or a frontier on another task), or the list of its parts: cells of the other
    parts already in ``dest`` are kept with their states in ``status.json``, and the report counts them
    (default: the run's own ``spec``). Only cells this run has finished are written there, and nothing
    is removed.
    """
    import shutil

    dest = Path(dest)
    # Checked before anything is written: a part that cannot share the folder's report changes nothing.
    parts = as_parts(report_spec) if report_spec is not None else _with_part(published_parts(dest), spec)
    done, _, _ = load_cells(Path(root), plan_cells(spec, p), spec, p)
    # Only finished cells are copied, and nothing is removed: a cell this run plans but has not (yet)
    # finished, say an `original` another part published, keeps its published copy until replaced; a
    # published copy made with other parameters is reported as not run, never counted.
    for c in done:
        target = dest / "cells" / c.task / f"seed{c.seed}" / c.name
        target.mkdir(parents=True, exist_ok=True)
        for name in PUBLISHED_FILES:
            src = c.path(root) / name
            tmp = target / f".{name}.tmp-{os.getpid()}"
            shutil.copyfile(src, tmp)
            os.replace(tmp, target / name)
    status = Path(root) / STATUS_FILE
    (dest / "cells").mkdir(parents=True, exist_ok=True)
    if status.is_file():
        doc = json.loads(status.read_text())
        try:
            before = json.loads((dest / "cells" / STATUS_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            before = {}
        for k in ("cells", "inputs"):  # the other parts' states stay
            doc[k] = {**dict(before.get(k) or {}), **dict(doc.get(k) or {})}
        tmp = dest / "cells" / f".{STATUS_FILE}.tmp-{os.getpid()}"
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
        os.replace(tmp, dest / "cells" / STATUS_FILE)
    _write_text(
        dest / "cells" / PARTS_FILE,
        json.dumps([part.model_dump(mode="json") for part in parts], indent=1) + "\n",
    )
    return write_report(dest / "cells", parts, p, out=dest)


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


def _with_part(parts: list[MatrixSpec], spec: MatrixSpec) -> tuple[MatrixSpec, ...]:
    """``parts`` and ``spec`` (once), checked to share their settings; a mismatch names the fix."""
    out = parts if spec in parts else [*parts, spec]
    try:
        return as_parts(out)
    except ValueError as exc:
        raise ValueError(
            f"{exc}. The results folder holds parts made with other settings: publish elsewhere, or name "
            "the whole matrix (report_spec / --report-spec-json)"
        ) from exc
