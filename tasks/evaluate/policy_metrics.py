"""Rollout metrics of ``evaluate policy``: success rate, length, speed-up and throughput (paper §Experiments).

    rows = summarise(rollouts)     # rollouts: dicts with policy, condition, success, length

Per (policy, condition): ``success_rate`` = successes / rollouts; ``mean_length`` = mean episode length
of the *successful* rollouts (control steps; undefined without a success); ``speedup`` =
``mean_length(original) / mean_length(condition)`` of the same policy; ``throughput`` =
``success_rate x speedup`` (the ESPADA paper's "success rate x normalised execution speed"; for
``original`` it is its success rate). A condition with no success has throughput 0 and no speed-up;
when ``original`` itself never succeeds no speed-up or throughput is defined (NaN).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

BASELINE = "original"


def condition_metrics(successes: Iterable[bool], lengths: Iterable[int]) -> dict[str, float]:
    """``rollouts``, ``successes``, ``success_rate`` and ``mean_length`` of successful rollouts."""
    s, n = list(successes), list(lengths)
    if len(s) != len(n):
        raise ValueError(f"{len(s)} success flags but {len(n)} lengths")
    ok = [length for flag, length in zip(s, n, strict=True) if flag]
    return {
        "rollouts": float(len(s)),
        "successes": float(len(ok)),
        "success_rate": len(ok) / len(s) if s else math.nan,
        "mean_length": sum(ok) / len(ok) if ok else math.nan,
    }


def speedup(baseline_length: float, length: float) -> float:
    """``baseline_length / length``; NaN when either is undefined."""
    if not (baseline_length > 0 and length > 0):  # NaN compares False
        return math.nan
    return baseline_length / length


def throughput(success_rate: float, speed: float, has_baseline: bool = True) -> float:
    """Success rate x normalised speed; 0 for a condition that never succeeds (if a baseline exists)."""
    if not has_baseline:
        return math.nan
    if success_rate == 0:
        return 0.0
    return success_rate * speed


def summarise(rollouts: Iterable[Mapping[str, Any]], baseline: str = BASELINE) -> list[dict[str, Any]]:
    """One row per (policy, condition) in first-seen order, with the metrics of the module doc."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in rollouts:
        groups.setdefault((str(r["policy"]), str(r["condition"])), []).append(r)
    rows: list[dict[str, Any]] = []
    for (pol, cond), rs in groups.items():
        m = condition_metrics([bool(r["success"]) for r in rs], [int(r["length"]) for r in rs])
        rows.append({"policy": pol, "condition": cond, **m})
    for row in rows:
        base = next((r for r in rows if r["policy"] == row["policy"] and r["condition"] == baseline), None)
        has_base = base is not None and not math.isnan(base["mean_length"])
        sp = speedup(base["mean_length"], row["mean_length"]) if has_base and base else math.nan
        row["speedup"] = sp
        row["throughput"] = throughput(row["success_rate"], sp, has_base)
    return rows
