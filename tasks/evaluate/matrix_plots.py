"""``matrix.png`` and ``frontier.png``: the evaluation matrix's summary as figures.

plot_matrix(doc, out / "matrix.png"); plot_frontier(doc, out / "frontier.png")
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from tasks.atomic import atomic_path
from tasks.evaluate.matrix_markdown import fmt
from tasks.evaluate.policy_metrics import BASELINE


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
                    f"{fmt(v)}\nn={n}",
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
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out
