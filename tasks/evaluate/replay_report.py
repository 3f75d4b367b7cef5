"""The replay grid of ``espada evaluate replay`` and its published table, plot and README.

    configs = default_configs(lag=2, espada=True)
    run_replay([Path("data/s_ins"), Path("data/s_tc")], Path("benchmarks/results/replay"), params, command)

``run_replay`` builds everything in a staging folder and publishes it whole at ``out``: ``replay.csv``
(one row per task and configuration), ``replicas.csv`` (one row per replayed replica), ``replay.md``,
``replay.png``, ``replay.json`` (the reproduction check, the measured controller lag, the configs) and
``README.md`` (the command that made them). An ``out`` that holds anything but an earlier replay is
refused.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tasks.contract import staging
from tasks.errors import InputError
from tasks.evaluate.replay import LABEL_NAMES, ReplayConfig, replay_sample, summarise
from tasks.params import Params
from tasks.progress import progress_bar

REPLAY_JSON = "replay.json"
COLUMNS = (
    "task",
    "config",
    "labels",
    "precision",
    "casual",
    "contact",
    "target",
    "lag",
    "episodes",
    "replicas",
    "success",
    "success_lo",
    "success_hi",
    "success_end",
    "fail_reward3",
    "speedup",
    "track",
    "path",
    *(f"{m}_{lab}" for m in ("track", "path") for lab in LABEL_NAMES),
    "contact_source",
    "contact_frames_oracle",
    "contact_frames_relations",
    "contact_frame_agreement",
    "contact_overlap",
    "contact_recall",
    "contact_precision",
)


def default_configs(lag: int, espada: bool, relations: bool = False) -> list[ReplayConfig]:
    """The grid: factors 1-4 uniform and per label (truth labels), the matrix's compiled conditions, each
    target mode on the compressed ones, and the contact refinement (from the relations too, ``relations``)."""
    c: list[ReplayConfig] = []
    for f in (1, 2, 3, 4):
        c.append(ReplayConfig(f"uniform{f}x" if f > 1 else "original", "truth", f, f))
    for f in (2, 3, 4):
        c.append(ReplayConfig(f"precision{f}x", "truth", f, 1))
    for f in (2, 3, 4):
        c.append(ReplayConfig(f"casual{f}x", "truth", 1, f))
    pairs = [("espada-truth 2/4", "truth", 2, 4), ("espada-truth 1/3", "truth", 1, 3)]
    if espada:
        pairs = [("espada 2/4", "espada", 2, 4), ("espada 1/3", "espada", 1, 3), *pairs]
    for name, lab, p, q in pairs:
        c.append(ReplayConfig(name, lab, p, q))
    compressed = [
        ("uniform2x", "truth", 2, 2),
        ("uniform4x", "truth", 4, 4),
        ("espada-truth 2/4", "truth", 2, 4),
    ]
    if espada:
        compressed.append(("espada 2/4", "espada", 2, 4))
    for target in ("reached", "lead"):
        for name, lab, p, q in compressed:
            c.append(ReplayConfig(f"{name} {target}", lab, p, q, target, lag))
    for name, lab, p, q in [("espada-truth 2/4", "truth", 2, 4), ("espada-truth 2/6", "truth", 2, 6)] + (
        [("espada 2/4", "espada", 2, 4)] if espada else []
    ):
        c.append(ReplayConfig(f"{name} contact1", lab, p, q, contact=1))
    c.append(ReplayConfig("espada-truth 2/4 contact1 lead", "truth", 2, 4, "lead", lag, contact=1))
    if espada:  # the propagated labels with contact frames at 1x: other distances, a faster casual
        for name, p, q, d in [
            ("espada 2/4 contact1 3cm", 2, 4, 0.03),
            ("espada 2/4 contact1 5cm", 2, 4, 0.05),
            ("espada 2/6 contact1", 2, 6, 0.04),
            ("espada 2/6 contact1 3cm", 2, 6, 0.03),
        ]:
            c.append(ReplayConfig(name, "espada", p, q, contact=1, contact_distance=d))
    if relations:  # the same refinement with the relations stage's gripper centers as tool points
        for name, lab in [("espada-truth 2/4", "truth")] + ([("espada 2/4", "espada")] if espada else []):
            c.append(
                ReplayConfig(f"{name} contact1 relations", lab, 2, 4, contact=1, contact_source="relations")
            )
    return c


def _check_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()) and not (out / REPLAY_JSON).is_file():
        raise InputError(
            f"{out}: exists and holds no {REPLAY_JSON}; refusing to replace what replay did not write"
        )


def _fmt(v: Any, spec: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def markdown(summary: Sequence[dict[str, Any]], facts: Sequence[dict[str, Any]]) -> str:
    lines = [
        "# Open-loop replay of compiled replicas",
        "",
        "Every compiled replica's actions executed from its source episode's initial state in the joint-space "
        "model that made the sample, with no policy in the loop (`espada evaluate replay`). Success: the reward "
        "reaches 4 at some step (the policy matrix's criterion; 95 % Wilson interval over replicas); at end: "
        "reward 4 at the last step; reward-3 failures: the peg touches the socket but not the pin (insertion) / "
        "(transfer cube: 3 is never the last level before success, see gym-aloha). Tracking: mean "
        "|command - reached| over the 12 arm joints (mrad). Path: mean distance of the two tool points from "
        "the demonstration's at the source frame each step stands for (mm). Per label: casual / precision / "
        "contact steps.",
        "",
    ]
    for f in facts:
        lines.append(
            f"- {f['task']}: {f['episodes']} episodes; replaying the source actions reproduces the recorded states "
            f"to {f['reproduction_max_abs_error']:.1e} rad; controller lag {f['measured_lag']} frames "
            f"(|state[t+k] - action[t]| is smallest at k = {f['measured_lag']}: "
            f"{1000 * f['lag_error_rad'][f['measured_lag']]:.1f} mrad, k = 0: {1000 * f['lag_error_rad'][0]:.1f} mrad); "
            f"{f['seconds']:.0f} s."
        )
    lines.append("")
    for task in dict.fromkeys(r["task"] for r in summary):
        lines += [
            f"## {task}",
            "",
            "| config | labels | p / c / contact | target | replicas | success % [CI] | at end % | reward-3 fails % | "
            "speed-up | tracking mrad (c / p / contact) | path mm (c / p / contact) |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in (r for r in summary if r["task"] == task):
            tr = " / ".join(
                _fmt(None if r[f"track_{lab}"] is None else 1000 * r[f"track_{lab}"], ".1f")
                for lab in LABEL_NAMES
            )
            pa = " / ".join(_fmt(r[f"path_{lab}"], ".1f") for lab in LABEL_NAMES)
            tgt = r["target"] + (f" (k={r['lag']})" if r["lag"] is not None else "")
            lines.append(
                f"| {r['config']} | {r['labels']} | {r['precision']} / {r['casual']} / {_fmt(r['contact'])} | {tgt} | "
                f"{r['replicas']} | {100 * r['success']:.1f} [{100 * r['success_lo']:.1f}, {100 * r['success_hi']:.1f}] | "
                f"{100 * r['success_end']:.1f} | {100 * r['fail_reward3']:.1f} | {r['speedup']:.2f} | {tr} | {pa} |"
            )
        lines.append("")
        for r in (r for r in summary if r["task"] == task and r.get("contact_frames_oracle") is not None):
            lines.append(
                f"- {r['config']}: contact frames from the relations {r['contact_frames_relations']}, from the "
                f"oracle {r['contact_frames_oracle']}; the two agree on {100 * r['contact_frame_agreement']:.1f} % "
                f"of frames; overlap {_fmt(r['contact_overlap'])}, recall {_fmt(r['contact_recall'])}, "
                f"precision {_fmt(r['contact_precision'])}."
            )
        lines.append("")
    return "\n".join(lines) + "\n"


def plot(summary: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in summary))
    fig, axes = plt.subplots(2, len(tasks), figsize=(7 * len(tasks), 10), squeeze=False)
    markers = {"command": "o", "reached": "s", "lead": "^"}
    for i, task in enumerate(tasks):
        rows = [r for r in summary if r["task"] == task]
        ax = axes[0, i]
        for r in rows:
            color = "tab:green" if r["contact"] else ("tab:red" if r["labels"] == "espada" else "tab:blue")
            ax.errorbar(
                r["speedup"],
                100 * r["success"],
                yerr=[
                    [max(0.0, 100 * (r["success"] - r["success_lo"]))],
                    [max(0.0, 100 * (r["success_hi"] - r["success"]))],
                ],
                fmt=markers[r["target"]],
                color=color,
                capsize=2,
            )
            ax.annotate(
                r["config"],
                (r["speedup"], 100 * r["success"]),
                fontsize=6,
                xytext=(3, 2),
                textcoords="offset points",
            )
        ax.set_xlabel("speed-up (source frames / replica steps)")
        ax.set_ylabel("replay success % (95 % CI)")
        ax.set_title(f"{task}: open-loop replay (o command, s reached, ^ lead; green contact)")
        ax.grid(alpha=0.3)
        ax = axes[1, i]
        for lab, style in (("casual", "-"), ("precision", "--")):
            for kind, color in (("uniform", "tab:blue"), (lab, "tab:orange")):
                xs, ys = [], []
                for f in (1, 2, 3, 4):
                    name = "original" if f == 1 else (f"uniform{f}x" if kind == "uniform" else f"{kind}{f}x")
                    hit = [r for r in rows if r["config"] == name and r["target"] == "command"]
                    if hit and hit[0][f"path_{lab}"] is not None:
                        xs.append(f)
                        ys.append(hit[0][f"path_{lab}"])
                if xs:
                    ax.plot(xs, ys, style, marker="o", color=color, label=f"{lab} steps, {kind} factor")
        ax.set_xlabel("factor")
        ax.set_ylabel("path error, mm")
        ax.set_title(f"{task}: tool-point path error per label (command targets)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _csv(path: Path, rows: Sequence[dict[str, Any]], cols: Sequence[str]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(cols), extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in cols})


def replay_command(
    datasets: Sequence[Path],
    labels: Sequence[Path | None],
    relations: Sequence[Path],
    out: Path,
    episodes: int | None,
    lag: int | None,
    configs: str | None,
) -> str:
    """The ``espada evaluate replay`` command line that makes these results (their ``README.md``)."""
    return "espada evaluate replay " + " ".join(
        [
            *(f"--dataset {d}" for d in datasets),
            *(f"--labels {lab}" for lab in labels if lab),
            *(f"--relations {r}" for r in relations),
            f"--out {out}",
        ]
        + ([f"--episodes {episodes}"] if episodes else [])
        + ([f"--lag {lag}"] if lag is not None else [])
        + ([f"--configs '{configs}'"] if configs else [])
    )


def run_replay(
    datasets: Sequence[Path],
    out: Path,
    params: Params,
    command: str,
    *,
    labels: Sequence[Path | None] = (),
    relations: Sequence[Path | None] = (),
    episodes: int | None = None,
    workers: int = 1,
    lag: int | None = None,
    configs: Sequence[ReplayConfig] | None = None,
    names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Replay the grid on every dataset (with its espada ``labels``, if given) and publish at ``out``."""
    from tasks.compile.targets import lag_errors
    from tasks.evaluate.replay import GRIPPERS, load_sample

    out = Path(out)
    _check_out(out)
    if labels and len(labels) != len(datasets):
        raise InputError(
            f"--labels: {len(labels)} given for {len(datasets)} --dataset; give one per dataset or none"
        )
    if relations and len(relations) != len(datasets):
        raise InputError(
            f"--relations: {len(relations)} given for {len(datasets)} --dataset; give one per dataset or none"
        )
    summary: list[dict[str, Any]] = []
    replicas: list[dict[str, Any]] = []
    facts: list[dict[str, Any]] = []
    for i, ds in enumerate(datasets):
        lab = labels[i] if labels else None
        rel = relations[i] if relations else None
        task, eps = load_sample(ds)
        n_eps = len(eps) if episodes is None else min(episodes, len(eps))
        import numpy as np

        k = lag
        if k is None:
            k = int(np.nanargmin(np.nanmean([lag_errors(e.action, e.state, GRIPPERS) for e in eps], axis=0)))
        grid = (
            list(configs)
            if configs is not None
            else default_configs(k, espada=lab is not None, relations=rel is not None)
        )
        if names is not None:
            unknown = sorted(set(names) - {c.name for c in grid})
            if unknown:
                raise InputError(
                    f"--configs {unknown}: not in the grid for {ds}; expected names among {[c.name for c in grid]}"
                )
            grid = [c for c in grid if c.name in set(names)]
        with progress_bar(f"replay {task}", n_eps) as bar:
            task, rows, fact = replay_sample(
                ds,
                grid,
                espada_labels=lab,
                relations=rel,
                workers=workers,
                episodes=episodes,
                on_episode=bar.advance,
            )
        fact["dataset"] = str(ds)
        fact["labels"] = None if lab is None else str(lab)
        fact["relations"] = None if rel is None else str(rel)
        facts.append(fact)
        summary += summarise(task, rows, grid)
        replicas += [{"task": task, **r} for r in rows]
    with staging(out) as tmp:
        _csv(tmp / "replay.csv", summary, COLUMNS)
        rcols = list(dict.fromkeys(k for r in replicas for k in r))
        _csv(tmp / "replicas.csv", replicas, rcols)
        (tmp / "replay.md").write_text(markdown(summary, facts))
        plot(summary, tmp / "replay.png")
        (tmp / REPLAY_JSON).write_text(json.dumps({"command": command, "facts": facts}, indent=1) + "\n")
        (tmp / "README.md").write_text(
            "# Replay diagnosis\n\nMade by\n\n```\n"
            + command
            + "\n```\n\n`replay.md` is the table, `replay.csv` the same numbers, `replicas.csv` one row per replayed "
            "replica, `replay.png` the plot, `replay.json` the reproduction check, the measured controller lag and "
            "every configuration. See `docs/replay.md` for what the columns mean.\n"
        )
    return {"summary": summary, "facts": facts}
