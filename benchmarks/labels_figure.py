"""Figure and tables of issue 30's label benchmarks, from the JSON the two benchmarks wrote.

    .venv/bin/python benchmarks/labels_figure.py [--results benchmarks/results/labels]

Reads ``g1.json`` (benchmarks/g1_propagation.py) and ``sim.json`` (benchmarks/sim_propagation.py),
rewrites their markdown/CSV tables, writes ``summary.md`` (one table: every setting against every
protocol and dataset, frame accuracy / macro segment IoU / boundary MAE / slivers in each cell, the
issue's targets in its first row) and draws ``labels_summary.png``: frame accuracy and boundary MAE of
every setting, G1 one seed / two seeds and the simulator's ``rules`` seed per dataset, with the issue's
targets as dashed lines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from tasks.evaluate.propagation import write_results

ROOT = Path(__file__).resolve().parents[1]
G1_PROTOCOLS = (
    "one seed",
    "two seeds",
    "one + suggested",
    "one + lowest q10",
    "one + costliest",
    "three seeds",
)
SIM_PROTOCOLS = ("rules seed", "two rules seeds", "three rules seeds", "truth seed")
SUMMARY_G1 = ("one seed", "two seeds", "three seeds", "one + suggested")
SUMMARY_SIM = (
    ("transfer_cube j0.3", "rules seed"),
    ("insertion j0.3", "rules seed"),
    ("transfer_cube j0.5", "rules seed"),
    ("insertion j0.5", "rules seed"),
    ("variant transfer_cube s11 j0.4 pn0.05", "rules seed"),
    ("transfer_cube j0.3", "two rules seeds"),
    ("insertion j0.3", "two rules seeds"),
    ("transfer_cube j0.3", "three rules seeds"),
    ("insertion j0.3", "three rules seeds"),
)
TARGETS = {
    "G1 one seed": ">= 0.85, MAE <= 8, 0 slivers",
    "G1 two seeds": "MAE <= 8, 0 slivers",
    "G1 one + suggested": ">= 0.88, MAE <= 8",
    "transfer_cube j0.3 rules seed": ">= 0.96",
    "insertion j0.3 rules seed": ">= 0.96",
    "transfer_cube j0.5 rules seed": ">= today at j0.3 (0.942)",
    "insertion j0.5 rules seed": ">= today at j0.3 (0.938)",
}


def _cell(r: dict[str, Any] | None) -> str:
    if r is None:
        return "–"
    return f"{r['frame_accuracy']:.3f} / {r['segment_iou']:.3f} / {r['boundary_mae']:.1f} / {r['slivers']}"


def summary_table(g1: dict[str, Any], sim: dict[str, Any]) -> str:
    """``summary.md``: settings x (G1 protocols, simulator datasets), ``acc / IoU / MAE / slivers``."""
    cols = [f"G1 {p}" for p in SUMMARY_G1] + [
        f"{d.split(' s11')[0]} {p}" if d.startswith("variant") else f"{d} {p}" for d, p in SUMMARY_SIM
    ]
    settings = list(dict.fromkeys([*g1, *(k.split(" | ")[1] for k in sim)]))
    if "new default" in settings:  # last, as in the benchmarks
        settings = [s for s in settings if s != "new default"] + ["new default"]
    lines = [
        "| setting | " + " | ".join(cols) + " |",
        "|---" * (len(cols) + 1) + "|",
        "| **target** | " + " | ".join(TARGETS.get(c, "") for c in cols) + " |",
    ]
    for name in settings:
        cells = [_cell(g1.get(name, {}).get(p)) for p in SUMMARY_G1]
        cells += [_cell(sim.get(f"{d} | {name}", {}).get(p)) for d, p in SUMMARY_SIM]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", type=Path, default=ROOT / "benchmarks/results/labels")
    args = ap.parse_args()
    g1 = json.loads((args.results / "g1.json").read_text())
    sim = json.loads((args.results / "sim.json").read_text())
    write_results(
        g1,
        args.results,
        "g1",
        "G1 propagation against hand labels (benchmarks/g1_propagation.py)",
        G1_PROTOCOLS,
    )
    write_results(
        sim,
        args.results,
        "sim",
        "Simulator propagation against sim/phases.parquet (benchmarks/sim_propagation.py)",
        SIM_PROTOCOLS,
        ("dataset", "setting"),
    )
    (args.results / "summary.md").write_text(
        "# Issue 30: every setting, frame accuracy / macro segment IoU / boundary MAE (frames) / slivers\n\n"
        + summary_table(g1, sim)
    )
    datasets = list(dict.fromkeys(k.split(" | ")[0] for k in sim))
    fig, axes = plt.subplots(2, 2, figsize=(15, 10), constrained_layout=True)
    settings = list(g1)
    y = range(len(settings))
    for col, metric, label in (
        (0, "frame_accuracy", "frame accuracy"),
        (1, "boundary_mae", "boundary MAE (frames)"),
    ):
        ax = axes[0, col]
        for k, proto in enumerate(("one seed", "two seeds", "one + suggested")):
            ax.barh(
                [v + 0.27 * (k - 1) for v in y], [g1[s][proto][metric] for s in settings], 0.27, label=proto
            )
        ax.set_yticks(list(y), settings, fontsize=8)
        ax.invert_yaxis()
        ax.set_title(f"G1 hand labels: {label}")
        if metric == "frame_accuracy":
            ax.set_xlim(0.55, 0.95)
            for target in (0.85, 0.88):
                ax.axvline(target, ls="--", c="k", lw=0.8)
        else:
            ax.axvline(8, ls="--", c="k", lw=0.8)
        ax.legend(fontsize=8)
        ax = axes[1, col]
        sim_settings = list(dict.fromkeys(k.split(" | ")[1] for k in sim))
        width = 0.8 / max(len(datasets), 1)
        for k, ds in enumerate(datasets):
            vals = [
                sim.get(f"{ds} | {s}", {}).get("rules seed", {}).get(metric, float("nan"))
                for s in sim_settings
            ]
            ax.barh(
                [v + width * (k - (len(datasets) - 1) / 2) for v in range(len(sim_settings))],
                vals,
                width,
                label=ds,
            )
        ax.set_yticks(list(range(len(sim_settings))), sim_settings, fontsize=8)
        ax.invert_yaxis()
        ax.set_title(f"simulator, rules seed on episode 0: {label}")
        if metric == "frame_accuracy":
            ax.set_xlim(0.8, 1.0)
            ax.axvline(0.96, ls="--", c="k", lw=0.8)
        ax.legend(fontsize=7)
    png = args.results / "labels_summary.png"
    fig.savefig(png, dpi=110)
    print(png)


if __name__ == "__main__":
    main()
