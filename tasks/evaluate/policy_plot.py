"""Bar chart of ``evaluate policy`` results: success rate, mean successful length, throughput."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


def plot_results(rows: list[dict[str, Any]], out: Path, title: str = "") -> Path:
    """Three panels, one bar per (policy, condition); undefined values are drawn as empty bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [
        r["condition"] if len({x["policy"] for x in rows}) == 1 else f"{r['policy']}\n{r['condition']}"
        for r in rows
    ]
    panels = (
        ("success_rate", "success rate"),
        ("mean_length", "mean length of successes (steps)"),
        ("throughput", "throughput (success x speed-up)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    colors = ["#7f7f7f", "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd"]
    for ax, (key, name) in zip(axes, panels, strict=True):
        vals = [0.0 if math.isnan(float(r[key])) else float(r[key]) for r in rows]
        bars = ax.bar(range(len(rows)), vals, color=[colors[i % len(colors)] for i in range(len(rows))])
        for b, r in zip(bars, rows, strict=True):
            v = float(r[key])
            ax.annotate(
                "n/a" if math.isnan(v) else f"{v:.2f}" if v < 10 else f"{v:.0f}",
                (b.get_x() + b.get_width() / 2, b.get_height()),
                ha="center",
                va="bottom",
                fontsize=8,
            )
        ax.set_xticks(range(len(rows)), labels, fontsize=8)
        ax.set_title(name, fontsize=9)
        if key == "success_rate":
            ax.set_ylim(0, 1.1)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
