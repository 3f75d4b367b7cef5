"""The evaluation matrix's statistics: per task and condition, success with its interval, the paired
difference against ``original``, the frontier and its recommendation, as plain data.

    doc = summarise_matrix(root, spec, params)  # what summary.json holds, what matrix.md shows
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from tasks.evaluate.matrix import (
    PAPER_FACTORS,
    Cell,
)
from tasks.evaluate.matrix_cells import (
    TABLE_ORDER,
    Parts,
    as_parts,
    cell_id,
    frontier_plan,
    load_cells,
    ordered,
    plan_parts,
    read_status,
    reproduce_command,
)
from tasks.evaluate.policy_metrics import BASELINE
from tasks.evaluate.policy_stats import RolloutSet, condition_summary, paired_difference
from tasks.params import Params


def mean(xs: list[float]) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else math.nan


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
    status = read_status(root)
    out: dict[str, Any] = {"tasks": {}, "frontiers": [], "cells": [], "cpu_hours": 0.0}
    tasks = ordered(t for part in parts for t in part.tasks)
    conditions = {c for part in parts for c in part.conditions}
    variants = {v.name: v for part in parts for v in part.variants}
    for c in plan:
        info = done.get(c)
        st = status.get(cell_id(c), {}).get("state", "not run")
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
            entry["reason"] = status.get(cell_id(c), {}).get("reason")
        if info:
            cost = info["cost"]
            entry |= {
                "successes": info["successes"],
                "rollouts": info["rollouts"],
                "K": info["chunk_size"],
                "seconds": cost.get("seconds", math.nan),
                "cpu_seconds": cost.get("cpu_seconds", math.nan),
                "seconds_per_step": cost.get("seconds_per_step", math.nan),
                "seconds_per_rollout": cost.get("seconds_per_rollout", math.nan),
            }
            out["cpu_hours"] += cost.get("cpu_seconds", math.nan) / 3600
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
            s["seconds_per_step"] = mean([done[c]["cost"].get("seconds_per_step", math.nan) for c in cells])
            s["seconds_per_rollout"] = mean(
                [done[c]["cost"].get("seconds_per_rollout", math.nan) for c in cells]
            )
            s["env_ms_per_step"] = mean([done[c]["cost"].get("env_ms_per_step", math.nan) for c in cells])
            s["policy_ms_per_step"] = mean(
                [done[c]["cost"].get("policy_ms_per_step", math.nan) for c in cells]
            )
            s["train_frames"] = mean([done[c]["train_frames"] for c in cells])
            s["label_accuracy"] = mean([done[c].get("label_frame_accuracy") or math.nan for c in cells])
            split = [done[c]["cost"].get("step_split") or {} for c in cells]
            s["step_split"] = {
                k: mean([d.get(k, math.nan) for d in split])
                for k in ("sample", "forward", "backward", "optimizer")
            }
            s["cpu_hours"] = sum(done[c]["cost"].get("cpu_seconds", math.nan) for c in cells) / 3600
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
                fe["data_speedup"] = mean(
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
