"""Execution options measured on trained matrix cells: the same policy, rolled out again with other options.

    python benchmarks/execution_options.py data/eval/matrix-6k --task insertion --seeds 0,1,2 \\
        --cell espada-contact1 --check --option 'ens0.01=--evaluate.temporal_ensemble_coeff=0.01' \\
        --option 'prec8=--evaluate.precision_action_steps=8' --out benchmarks/results/execution_options/insertion

For every data seed it loads the cell's ``policy.pt`` and its compiled training data (the cell folder of
``espada evaluate matrix``), applies each option (``evaluate.temporal_ensemble_coeff``,
``evaluate.precision_action_steps``: :mod:`tasks.evaluate.execution_options`) to the cell's own
``evaluate`` parameters, and rolls out on the cell's own environment seeds, so every rollout is paired
with one of the cell's. Nothing is trained. ``--check`` first re-rolls with no option and requires the
cell's own rollouts back (success, length and best reward of every one: the rollouts are deterministic),
which shows that the pairing is exact; it stops at the first rollout that differs.

Writes ``rollouts.csv`` (the cell's rollouts, the check's and every option's, with each re-roll's seconds),
``summary.json``, ``results.md`` (success with its Wilson interval, the paired difference against the cell
with its bootstrap interval and McNemar p, pooled and per seed, mean episode length of successes, the
paired length difference where both succeed, seconds per rollout) and ``success.png`` into ``--out``,
after every (seed, option), each file whole. ``--resume`` keeps what an earlier run with the same
options wrote there, so adding a seed re-rolls only that seed; ``--from DIR`` keeps another run's rows
too, and ``--report`` re-rolls nothing (a merge of runs made as separate jobs).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tasks.atomic import write_bytes, write_text
from tasks.errors import InputError, MissingInputError
from tasks.params import EvaluateParams

log = logging.getLogger("espada.benchmarks.execution_options")

EXECUTION_KEYS = ("temporal_ensemble_coeff", "precision_action_steps")
COLUMNS = (
    "task", "seed", "condition", "rollout", "env_seed", "success", "length", "max_reward", "seconds",
    "policy_seconds",
)  # fmt: skip
CHECK = "check"
"""``rollouts.csv``'s condition of the ``--check`` re-roll (no option): the cell's own rollouts again."""
COMPARED = ("success", "length", "max_reward")
ORIGINAL = "original"
"""``--original``'s condition: the uncompressed policy's rollouts on the same environment seeds."""


def parse_option(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME=--evaluate.key=value[ --evaluate.key=value]`` -> (NAME, {key: value})."""
    name, sep, rest = text.partition("=")
    if not sep or not name or not rest.strip() or name == CHECK:
        raise InputError(f"--option {text!r}: expected NAME=--evaluate.key=value (NAME not {CHECK!r})")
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
    try:
        ev = EvaluateParams.model_validate(manifest["params"]["evaluate"])
    except (KeyError, TypeError) as e:
        raise InputError(f"{folder / 'manifest.json'}: no params.evaluate; expected a matrix cell's") from e
    data = folder / "compiled" / "data"
    if not data.is_dir():
        raise MissingInputError(f"{data}: not there; execution options need a compiled cell (not original)")
    return info, ev, data


def reroll(
    folder: Path,
    task: str,
    seed: int,
    name: str,
    update: dict[str, Any],
    limit: int | None = None,
    progress: Callable[[list[dict[str, Any]]], None] | None = None,
) -> list[dict[str, Any]]:
    """The cell's policy rolled out on its environment seeds (the first ``limit``) with ``update``;
    ``progress`` gets the rows so far after every rollout."""
    import torch
    from tqdm import tqdm

    from tasks.evaluate.conditions import load_trained
    from tasks.evaluate.execution_options import executor
    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import load_training_data

    torch.set_num_threads(1)  # as the matrix's workers: the same arithmetic, the same rollouts
    info, ev, root = cell_inputs(folder)
    ev = ev.model_copy(update=update)
    data = load_training_data(root)
    trained = load_trained(folder / "policy.pt", data, ev)
    act, reset = executor(trained, data, ev)
    env = make_env(task, ev.max_steps)
    first = int(info["env_seeds"][0])
    rows = []
    try:
        with torch.no_grad():
            n = int(info["rollouts"]) if limit is None else min(limit, int(info["rollouts"]))
            for i in tqdm(range(n), desc=f"{task}/seed{seed}/{name}", leave=False):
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
                        "policy_seconds": round(r.policy_seconds, 4),
                    }
                )
                if progress is not None:
                    progress(rows)
    finally:
        env.close()
    return rows


def original_rows(matrix: Path, task: str, seed: int) -> list[dict[str, Any]]:
    """The ``original`` cell's rollouts of ``seed`` under ``matrix``."""
    f = matrix / task / f"seed{seed}" / ORIGINAL / "rollouts.csv"
    if not f.is_file():
        raise MissingInputError(f"--original {matrix}: {f} not there; expected the original cell's rollouts")
    return read_rows(f)


def check_reproduced(folder: Path, again: list[dict[str, Any]], cell_rows: list[dict[str, Any]]) -> None:
    """Raise naming the first rollout whose success, length or best reward differs from the cell's."""
    if len(again) != len(cell_rows):
        raise InputError(
            f"{folder / 'rollouts.csv'}: {len(cell_rows)} rollouts, the re-roll ran {len(again)}"
        )
    for mine, theirs in zip(again, cell_rows, strict=True):
        keys = [k for k in COMPARED if k in theirs]
        if [str(mine[k]) for k in keys] != [str(theirs[k]) for k in keys]:
            raise InputError(
                f"{folder / 'rollouts.csv'}: rollout {theirs['rollout']} (env seed {theirs['env_seed']}): "
                f"re-rolled with no option {', '.join(f'{k}={mine[k]}' for k in keys)}, the cell has "
                f"{', '.join(f'{k}={theirs[k]}' for k in keys)}; expected the same (deterministic rollouts)"
            )


def _ok(v: Any) -> bool:
    return str(v) in ("True", "true", "1")


def _mean(xs: list[float]) -> float | None:
    return sum(xs) / len(xs) if xs else None


def _key(r: dict[str, Any]) -> tuple[int, int]:
    return int(r["seed"]), int(r["env_seed"])  # rows read back from a CSV hold strings


def _paired_lengths(rows: list[dict[str, Any]], cell: str, name: str) -> dict[str, Any]:
    """Mean length of ``name`` minus the cell's over the (seed, env seed) pairs where both succeed."""
    base = {_key(r): int(r["length"]) for r in rows if r["condition"] == cell and _ok(r["success"])}
    d = [
        int(r["length"]) - base[_key(r)]
        for r in rows
        if r["condition"] == name and _ok(r["success"]) and _key(r) in base
    ]
    return {"pairs_both_succeed": len(d), "length_diff": _mean([float(x) for x in d])}


def _speedup(rows: list[dict[str, Any]], name: str) -> float | None:
    """Mean length of ``original``'s successes over ``name``'s (on the seeds ``name`` has)."""
    seeds = {int(r["seed"]) for r in rows if r["condition"] == name}
    mine = [float(r["length"]) for r in rows if r["condition"] == name and _ok(r["success"])]
    base = [
        float(r["length"])
        for r in rows
        if r["condition"] == ORIGINAL and int(r["seed"]) in seeds and _ok(r["success"])
    ]
    return sum(base) / len(base) / (sum(mine) / len(mine)) if mine and base else None


def summarise(rows: list[dict[str, Any]], task: str, cell: str, names: list[str]) -> list[dict[str, Any]]:
    """Per condition (the cell first): success, its interval, lengths, cost and the paired comparison."""
    from tasks.evaluate.policy_stats import RolloutSet, paired_difference, wilson

    rolls = RolloutSet.from_rows(r for r in rows if r["condition"] != CHECK)
    out = []
    for name in [cell, *names]:
        mine = [r for r in rows if r["condition"] == name]
        if not mine:
            continue
        k = sum(_ok(r["success"]) for r in mine)
        lo, hi = wilson(k, len(mine))
        timed = [
            r for r in rows if r["condition"] == (CHECK if name == cell else name) and r["seconds"] != ""
        ]
        steps = sum(int(r["length"]) for r in timed)
        s: dict[str, Any] = {
            "condition": name,
            "seeds": sorted({int(r["seed"]) for r in mine}),
            "successes": k,
            "rollouts": len(mine),
            "success": k / len(mine),
            "success_lo": lo,
            "success_hi": hi,
            "mean_success_length": _mean([float(r["length"]) for r in mine if _ok(r["success"])]),
            "seconds_per_rollout": _mean([float(r["seconds"]) for r in timed]),
            "policy_ms_per_step": 1000 * sum(float(r["policy_seconds"]) for r in timed) / steps
            if steps
            else None,
        }
        if (task, s["seeds"][0], ORIGINAL) in rolls.strata:
            s["vs_original"] = paired_difference(rolls, task, name, baseline=ORIGINAL)
            s["speedup_vs_original"] = _speedup(rows, name)
        if name != cell:
            s["vs_cell"] = paired_difference(rolls, task, name, baseline=cell)
            s["vs_cell_per_seed"] = {
                str(sd): paired_difference(rolls, task, name, seed=sd, baseline=cell) for sd in s["seeds"]
            }
            s |= _paired_lengths(rows, cell, name)
        out.append(s)
    return out


def _pts(x: float) -> str:
    return "nan" if math.isnan(x) else f"{100 * x:+.1f}"


def _diff(d: dict[str, Any]) -> str:
    p = "-" if math.isnan(d["p_mcnemar"]) else f"{d['p_mcnemar']:.3f}"
    return f"{_pts(d['diff'])} [{_pts(d['diff_lo'])}, {_pts(d['diff_hi'])}] ({d['pairs']}, p={p})"


def _num(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def markdown(
    task: str, cell: str, summary: list[dict[str, Any]], options: dict[str, Any], command: str
) -> str:
    lines = [
        f"# Execution options on `{cell}` ({task})",
        "",
        "The cell's trained policies rolled out again on the same environment seeds (nothing retrained); "
        "each option's rollouts are paired with the cell's own.",
        "",
        "| execution | success % [95 % CI] (k/n) | vs the cell, points [95 % CI] (pairs, McNemar p) "
        "| mean length of successes | length vs the cell where both succeed (pairs) "
        "| s per rollout | policy ms per step |",
        "|---|---|---|---|---|---|---|",
    ]
    vo: list[str] = []
    for s in summary:
        ci = f"{100 * s['success']:.1f} [{100 * s['success_lo']:.1f}, {100 * s['success_hi']:.1f}]"
        vs = _diff(s["vs_cell"]) if "vs_cell" in s else "-"
        both = f"{_num(s['length_diff'], '+.1f')} ({s['pairs_both_succeed']})" if "vs_cell" in s else "-"
        name = "as trained (chunks open loop)" if s["condition"] == cell else s["condition"]
        if "vs_original" in s:
            vo.append(f"| {name} | {_diff(s['vs_original'])} | {_num(s['speedup_vs_original'], '.2f')} |")
        lines.append(
            f"| {name} | {ci} ({s['successes']}/{s['rollouts']}) | {vs} | {_num(s['mean_success_length'], '.1f')} "
            f"| {both} | {_num(s['seconds_per_rollout'], '.3f')} | {_num(s['policy_ms_per_step'], '.2f')} |"
        )
    if vo:
        lines += ["", f"Against `{ORIGINAL}` (the uncompressed policy) on the same environment seeds:", ""]
        lines += [
            "| execution | points vs original [95 % CI] (pairs, McNemar p) | speed-up (mean length of successes) |"
        ]
        lines += ["|---|---|---|", *vo]
    seeds = sorted({sd for s in summary for sd in s["seeds"]})
    if len(seeds) > 1:
        lines += ["", "Per seed, points vs the cell [95 % CI] (pairs, McNemar p):", ""]
        lines += ["| execution | " + " | ".join(f"seed {sd}" for sd in seeds) + " |"]
        lines += ["|---|" + "---|" * len(seeds)]
        for s in summary[1:]:
            per = s["vs_cell_per_seed"]
            lines.append(
                f"| {s['condition']} | "
                + " | ".join(_diff(per[str(sd)]) if str(sd) in per else "-" for sd in seeds)
                + " |"
            )
    lines += ["", "Options: " + ", ".join(f"`{n}` = {json.dumps(u)}" for n, u in options.items()) + ".", ""]
    lines += ["```", command, "```", ""]
    return "\n".join(lines)


def plot(summary: list[dict[str, Any]], title: str) -> bytes:
    """PNG: success with its Wilson interval per execution, and the paired difference with its interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s["condition"] for s in summary]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    x = range(len(summary))
    succ = [100 * s["success"] for s in summary]
    err = [
        [100 * (s["success"] - s["success_lo"]) for s in summary],
        [100 * (s["success_hi"] - s["success"]) for s in summary],
    ]
    a.bar(x, succ, yerr=err, capsize=4, color=["#7f7f7f"] + ["#1f77b4"] * (len(summary) - 1))
    a.set_xticks(list(x), names, fontsize=8, rotation=15)
    a.set_ylabel("success % (95 % Wilson CI)")
    a.set_ylim(0, 100)
    rest = summary[1:]
    d = [100 * s["vs_cell"]["diff"] for s in rest]
    derr = [
        [100 * (s["vs_cell"]["diff"] - s["vs_cell"]["diff_lo"]) for s in rest],
        [100 * (s["vs_cell"]["diff_hi"] - s["vs_cell"]["diff"]) for s in rest],
    ]
    b.errorbar(range(len(rest)), d, yerr=derr, fmt="o", capsize=4, color="#1f77b4")
    b.axhline(0, color="#7f7f7f", lw=1)
    b.set_xticks(list(range(len(rest))), [s["condition"] for s in rest], fontsize=8, rotation=15)
    b.set_ylabel("points vs the cell (paired, 95 % CI)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    return buf.getvalue()


def publish(out: Path, rows: list[dict[str, Any]], doc: dict[str, Any], md: str, figure: bool = True) -> None:
    """``rollouts.csv``, ``summary.json``, ``results.md`` and ``success.png``, each written whole."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows({k: r.get(k, "") for k in COLUMNS} for r in rows)
    out.mkdir(parents=True, exist_ok=True)
    write_text(out / "rollouts.csv", buf.getvalue())
    write_text(out / "summary.json", json.dumps(doc, indent=1) + "\n")
    write_text(out / "results.md", md)
    if figure and len(doc["summary"]) > 1:
        write_bytes(
            out / "success.png", plot(doc["summary"], f"execution options on {doc['cell']} ({doc['task']})")
        )


def previous(folders: list[Path], options: dict[str, Any]) -> tuple[list[dict[str, Any]], dict[str, bool]]:
    """What earlier runs wrote into ``folders`` that this one can keep: re-rolled rows of options with the
    same settings, and the seeds whose check passed (``--resume``, ``--from``)."""
    kept: list[dict[str, Any]] = []
    checked: dict[str, bool] = {}
    for out in folders:
        if not (out / "summary.json").is_file() or not (out / "rollouts.csv").is_file():
            continue  # --resume's first run (a --from folder without them is refused in main)
        old = json.loads((out / "summary.json").read_text())
        same = {n for n, u in old.get("options", {}).items() if options.get(n) == u} | {CHECK}
        seen = {(int(r["seed"]), r["condition"]) for r in kept}
        kept += [
            r
            for r in read_rows(out / "rollouts.csv")
            if r["condition"] in same and (int(r["seed"]), r["condition"]) not in seen
        ]
        checked |= {str(k): bool(v) for k, v in old.get("reproduced", {}).items()}
    return kept, checked


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("matrix", type=Path, help="an espada evaluate matrix --out folder")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--cell", required=True, help="the cell's name (a condition or a variant)")
    ap.add_argument("--option", action="append", required=True, help="NAME=--evaluate.key=value")
    ap.add_argument(
        "--check", action="store_true", help="re-roll with no option first; require the cell's rollouts"
    )
    ap.add_argument("--rollouts", type=int, default=None, help="re-roll only the cell's first N env seeds")
    ap.add_argument(
        "--resume", action="store_true", help="keep what an earlier run with the same options wrote"
    )
    ap.add_argument(
        "--from",
        dest="sources",
        type=Path,
        action="append",
        default=[],
        help="also keep what an earlier run with the same options wrote into this folder",
    )
    ap.add_argument(
        "--original", type=Path, help="a matrix folder with this task's original cells, to compare with"
    )
    ap.add_argument(
        "--report", action="store_true", help="re-roll nothing: report the --resume/--from rows as they are"
    )
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    options = dict(parse_option(o) for o in a.option)
    if len(options) != len(a.option):
        raise InputError("--option: two options have the same NAME")
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    folders = {seed: a.matrix / a.task / f"seed{seed}" / a.cell for seed in seeds}
    for folder in folders.values():
        cell_inputs(folder)  # every input there before anything runs
    for src in a.sources:
        if not (src / "summary.json").is_file() or not (src / "rollouts.csv").is_file():
            raise MissingInputError(f"--from {src}: no summary.json and rollouts.csv of an earlier run there")
    kept, checked = previous([a.out] * a.resume + a.sources, options)
    command = "python benchmarks/execution_options.py " + " ".join(
        [str(a.matrix), "--task", a.task, "--seeds", a.seeds, "--cell", a.cell]
        + [f"--option '{o}'" for o in a.option]
        + (["--check"] if a.check else [])
        + ([f"--rollouts {a.rollouts}"] if a.rollouts is not None else [])
        + ([f"--original {a.original}"] if a.original is not None else [])
        + [f"--from {src}" for src in a.sources]
        + (["--resume"] if a.resume else [])
        + (["--report"] if a.report else [])
        + ["--out", str(a.out)]
    )
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()

    def done(seed: int, name: str, n: int) -> list[dict[str, Any]]:
        mine = [r for r in kept if int(r["seed"]) == seed and r["condition"] == name]
        return mine if len(mine) == n else []

    def save(partial: list[dict[str, Any]] | None = None) -> None:
        """Publish the rows so far (with ``partial``: an option's rollouts up to now, no figure)."""
        got = rows + (partial or [])
        summary = summarise(got, a.task, a.cell, list(options))
        doc = {
            "task": a.task,
            "cell": a.cell,
            "seeds": sorted({int(r["seed"]) for r in got}),
            "options": options,
            "reproduced": checked,
            "summary": summary,
            "seconds": round(time.perf_counter() - t0, 1),
            "command": command,
        }
        publish(a.out, got, doc, markdown(a.task, a.cell, summary, options, command), figure=partial is None)

    for seed, folder in folders.items():
        cell_rows = read_rows(folder / "rollouts.csv")
        rows += [{k: r.get(k, "") for k in COLUMNS} | {"condition": a.cell} for r in cell_rows]
        if a.original is not None:
            rows += [
                {k: r.get(k, "") for k in COLUMNS} | {"condition": ORIGINAL}
                for r in original_rows(a.original, a.task, seed)
            ]
        if a.report:  # the kept rows as they are: a merge of earlier runs, nothing rolled out
            rows += [r for r in kept if int(r["seed"]) == seed]
            continue
        n = len(cell_rows) if a.rollouts is None else min(a.rollouts, len(cell_rows))
        if a.check:
            again = done(seed, CHECK, n) if checked.get(str(seed)) else []
            if not again:
                again = reroll(folder, a.task, seed, CHECK, {}, n)
                check_reproduced(folder, again, cell_rows[:n])
                checked[str(seed)] = True
            rows += again
            save()
            log.info("seed %d: the no-option re-roll reproduces %s", seed, folder / "rollouts.csv")
        for name, update in options.items():
            got = done(seed, name, n)
            rows += got or reroll(folder, a.task, seed, name, update, n, save)
            save()
            log.info("seed %d: %s %s", seed, name, "kept from the earlier run" if got else "re-rolled")
    save()
    print((a.out / "results.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
