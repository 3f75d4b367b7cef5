"""Execution options measured on trained matrix cells: the same policy, rolled out again with other options.

    python benchmarks/execution_options.py data/eval/matrix-6k --task insertion --seeds 0,1,2 \\
        --cell espada-contact1 --option 'ensemble=--evaluate.temporal_ensemble_coeff=0.01' \\
        --option 'replan10=--evaluate.precision_action_steps=10' --out benchmarks/results/execution_options/insertion

For every data seed it loads the cell's ``policy.pt`` and its compiled training data (the cell folder of
``espada evaluate matrix``), applies each option (``evaluate.temporal_ensemble_coeff``,
``evaluate.precision_action_steps``: :mod:`tasks.evaluate.execution_options`) to the cell's own
``evaluate`` parameters, and rolls out on the cell's own environment seeds, so every rollout is paired
with one of the cell's. Nothing is trained. ``--check`` first re-rolls with no option and requires the
cell's own successes back (the rollouts are deterministic), which shows that the pairing is exact.

Writes ``rollouts.csv`` (the cell's rollouts and every option's), ``summary.json`` and ``results.md``
(success with its Wilson interval, the paired difference against the cell with its bootstrap interval
and McNemar p, mean episode length of successes) into ``--out``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tasks.atomic import write_text  # noqa: E402
from tasks.errors import InputError, MissingInputError  # noqa: E402
from tasks.params import EvaluateParams  # noqa: E402

EXECUTION_KEYS = ("temporal_ensemble_coeff", "precision_action_steps")
COLUMNS = ("task", "seed", "condition", "rollout", "env_seed", "success", "length", "max_reward", "seconds")


def parse_option(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME=--evaluate.key=value[ --evaluate.key=value]`` -> (NAME, {key: value})."""
    name, sep, rest = text.partition("=")
    if not sep or not name or not rest.strip():
        raise InputError(f"--option {text!r}: expected NAME=--evaluate.key=value")
    update: dict[str, Any] = {}
    for item in rest.split():
        key, eq, value = item.removeprefix("--").partition("=")
        section, _, field = key.partition(".")
        if not eq or section != "evaluate" or field not in EXECUTION_KEYS:
            raise InputError(
                f"--option {text!r}: {item}: expected --evaluate.<{'|'.join(EXECUTION_KEYS)}>=value"
            )
        update[field] = None if value.lower() in ("null", "none") else json.loads(value)
    return name, update


def read_rows(path: Path) -> list[dict[str, Any]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def cell_inputs(folder: Path) -> tuple[dict[str, Any], EvaluateParams, Path]:
    """The cell's record, the ``evaluate`` parameters it rolled out with and its training data."""
    for name in ("cell.json", "manifest.json", "policy.pt", "rollouts.csv"):
        if not (folder / name).is_file():
            raise MissingInputError(f"{folder / name}: not there; expected a finished matrix cell")
    info = json.loads((folder / "cell.json").read_text())
    manifest = json.loads((folder / "manifest.json").read_text())
    ev = EvaluateParams.model_validate(manifest["params"]["evaluate"])
    data = folder / "compiled" / "data"
    if not data.is_dir():
        raise MissingInputError(f"{data}: not there; execution options need a compiled cell (not original)")
    return info, ev, data


def reroll(folder: Path, task: str, seed: int, name: str, update: dict[str, Any]) -> list[dict[str, Any]]:
    """The cell's policy rolled out on its environment seeds with ``update`` applied to its evaluate."""
    import torch
    from tqdm import tqdm

    from tasks.evaluate.execution_options import executor
    from tasks.evaluate.policy import load_trained
    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import load_training_data

    torch.set_num_threads(1)
    info, ev, root = cell_inputs(folder)
    ev = ev.model_copy(update=update)
    data = load_training_data(root)
    trained = load_trained(folder / "policy.pt", data, ev)
    act, reset = executor(trained, data, ev)
    env = make_env(task, ev.max_steps)
    first = int(info["env_seeds"][0])
    rows = []
    with torch.no_grad():
        for i in tqdm(range(int(info["rollouts"])), desc=f"{task}/seed{seed}/{name}", leave=False):
            r = rollout(env, act, reset, first + i)
            rows.append(
                {
                    "task": task,
                    "seed": seed,
                    "condition": name,
                    "rollout": i,
                    "env_seed": r.seed,
                    "success": r.success,
                    "length": r.length,
                    "max_reward": r.max_reward,
                    "seconds": round(r.seconds, 4),
                }
            )
    env.close()
    return rows


def summarise(rows: list[dict[str, Any]], task: str, cell: str, names: list[str]) -> list[dict[str, Any]]:
    from tasks.evaluate.policy_stats import RolloutSet, paired_difference, wilson

    rolls = RolloutSet.from_rows(rows)
    out = []
    for name in [cell, *names]:
        mine = [r for r in rows if r["condition"] == name]
        k = sum(str(r["success"]) in ("True", "true", "1") for r in mine)
        lengths = [int(r["length"]) for r in mine if str(r["success"]) in ("True", "true", "1")]
        lo, hi = wilson(k, len(mine))
        s: dict[str, Any] = {
            "condition": name,
            "successes": k,
            "rollouts": len(mine),
            "success": k / max(len(mine), 1),
            "success_lo": lo,
            "success_hi": hi,
            "mean_success_length": sum(lengths) / len(lengths) if lengths else None,
        }
        if name != cell:
            s["vs_cell"] = paired_difference(rolls, task, name, baseline=cell)
        out.append(s)
    return out


def markdown(task: str, cell: str, summary: list[dict[str, Any]], command: str) -> str:
    lines = [
        f"# Execution options on `{cell}` ({task})",
        "",
        "The cell's trained policies rolled out again on the same environment seeds (nothing retrained).",
        "",
        "| execution | success % [95 % CI] (k/n) | vs the cell, points [CI] (pairs, McNemar p) | mean length of successes |",
        "|---|---|---|---|",
    ]
    for s in summary:
        ci = f"{100 * s['success']:.1f} [{100 * s['success_lo']:.1f}, {100 * s['success_hi']:.1f}]"
        vs = "-"
        if "vs_cell" in s:
            d = s["vs_cell"]
            vs = (
                f"{100 * d['diff']:+.1f} [{100 * d['diff_lo']:+.1f}, {100 * d['diff_hi']:+.1f}] "
                f"({d['pairs']}, p={d['p_mcnemar']:.3f})"
            )
        length = f"{s['mean_success_length']:.1f}" if s["mean_success_length"] is not None else "-"
        name = "as trained (chunks open loop)" if s["condition"] == cell else s["condition"]
        lines.append(f"| {name} | {ci} ({s['successes']}/{s['rollouts']}) | {vs} | {length} |")
    lines += ["", "```", command, "```", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("matrix", type=Path, help="an espada evaluate matrix --out folder")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--cell", required=True, help="the cell's name (a condition or a variant)")
    ap.add_argument("--option", action="append", required=True, help="NAME=--evaluate.key=value")
    ap.add_argument("--check", action="store_true", help="re-roll with no option first; require the cell's rollouts")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    options = [parse_option(o) for o in a.option]
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    rows: list[dict[str, Any]] = []
    checked: dict[int, bool] = {}
    t0 = time.perf_counter()
    for seed in seeds:
        folder = a.matrix / a.task / f"seed{seed}" / a.cell
        cell_rows = read_rows(folder / "rollouts.csv") if (folder / "rollouts.csv").is_file() else []
        cell_inputs(folder)  # every input there before anything runs
        rows += [{k: r[k] for k in COLUMNS} | {"condition": a.cell} for r in cell_rows]
        if a.check:
            again = reroll(folder, a.task, seed, a.cell, {})
            same = [str(r["success"]) for r in again] == [str(r["success"]) for r in cell_rows]
            checked[seed] = same
            if not same:
                raise SystemExit(f"{folder}: re-rolling with no option did not reproduce rollouts.csv")
        for name, update in options:
            rows += reroll(folder, a.task, seed, name, update)
    summary = summarise(rows, a.task, a.cell, [n for n, _ in options])
    command = "python benchmarks/execution_options.py " + " ".join(
        [str(a.matrix), "--task", a.task, "--seeds", a.seeds, "--cell", a.cell]
        + [f"--option '{o}'" for o in a.option]
        + (["--check"] if a.check else [])
        + ["--out", str(a.out)]
    )
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows({k: r[k] for k in COLUMNS} for r in rows)
    a.out.mkdir(parents=True, exist_ok=True)
    write_text(a.out / "rollouts.csv", buf.getvalue())
    doc = {
        "task": a.task,
        "cell": a.cell,
        "seeds": seeds,
        "options": {n: u for n, u in options},
        "reproduced": checked,
        "summary": summary,
        "seconds": round(time.perf_counter() - t0, 1),
        "command": command,
    }
    write_text(a.out / "summary.json", json.dumps(doc, indent=1) + "\n")
    write_text(a.out / "results.md", markdown(a.task, a.cell, summary, command))
    print(markdown(a.task, a.cell, summary, command))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
