"""Copy the evaluation matrix's finished cells into ``benchmarks/results/policy_matrix`` and commit them.

    .venv/bin/python benchmarks/policy_matrix_publish.py [--matrix data/eval/matrix] [--loop 600] [--commit]
        [--spec-json '{"seeds": [2], "frontier_seeds": [2]}' --report-spec-json '{}']

Each pass copies every finished cell's ``rollouts.csv``, ``train.csv`` and ``cell.json`` (not the
policies or the compiled data) to ``benchmarks/results/policy_matrix/cells/<task>/seed<k>/<cell>/`` and
rewrites ``matrix.md``, ``summary.json``, ``cells.csv``, ``matrix.png`` and ``frontier.png`` there from
those tables alone (the same as ``espada evaluate matrix --report-only --publish DIR``). With
``--commit`` the folder is committed when it changed (only that folder; a busy git index is retried
on the next pass). With ``--loop S`` it repeats every ``S`` seconds until ``status.json`` shows no cell
pending or running and the matrix process is gone.

The matrix spec is the default of ``espada evaluate matrix`` (both tasks, seeds 0-2, five conditions,
the 3 x 3 frontier on transfer cube); pass the same options as the run with ``--spec-json`` otherwise.
When the run is one part of the matrix (say ``espada evaluate matrix --seeds 2 --frontier-seeds 2`` on
a second machine or after the first part's folder is gone, or a frontier on another task), the other
parts' published cells are kept and the report covers every part published there
(``cells/parts.json``) and this one. ``--report-spec-json`` names the whole matrix instead: a spec
(``'{}'``: the default one) or a list of the parts' specs, such as the default matrix and a frontier on
insertion run later::

    --spec-json '{"tasks": ["insertion"], "conditions": ["original"], "frontier_task": "insertion",
                  "frontier_precision": [1, 2], "frontier_casual": [3]}'
    --report-spec-json '[{}, {"tasks": ["insertion"], "conditions": ["original"], "frontier_task": "insertion",
                          "frontier_precision": [1, 2], "frontier_casual": [3]}]'

Variant cells (``espada evaluate matrix --variants ...``) are published beside the cells already there:
give the run's ``--variants`` (same syntax, repeatable) with its spec, e.g. into the 6,000-step matrix::

    .venv/bin/python benchmarks/policy_matrix_publish.py --matrix data/eval/matrix_6k \
        --dest benchmarks/results/policy_matrix_6k \
        --spec-json '{"tasks": ["insertion"], "conditions": ["original"], "steps": 6000, "frontier_task": null}' \
        --variants 'contact=espada-truth --compile.contact_factor=1'

The part (with its variants) is added to ``cells/parts.json``; the report shows each variant as a row.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DEST = Path("benchmarks/results/policy_matrix")


def running(matrix: Path) -> bool:
    f = matrix / "status.json"
    if not f.is_file():
        return True
    doc = json.loads(f.read_text())
    busy = any(c["state"] in ("pending", "running") for c in doc.get("cells", {}).values())
    try:
        os.kill(int(doc.get("pid", 0)), 0)
        alive = True
    except (OSError, ValueError):
        alive = False
    return busy and alive


def publish(
    matrix: Path,
    dest: Path,
    spec_json: str | None,
    params: Path | None,
    report_json: str | None = None,
    variants: list[str] | None = None,
) -> int:
    from tasks.evaluate.matrix import MatrixSpec, parse_variants
    from tasks.evaluate.matrix_report import publish_results
    from tasks.params import load_params

    spec = MatrixSpec.model_validate(json.loads(spec_json)) if spec_json else MatrixSpec()
    if variants:
        spec = MatrixSpec.model_validate(
            {**spec.model_dump(), "variants": [*spec.variants, *parse_variants(variants)]}
        )
    report: MatrixSpec | list[MatrixSpec] | None = None
    if report_json is not None:
        whole = json.loads(report_json)
        report = (
            [MatrixSpec.model_validate(x) for x in whole]
            if isinstance(whole, list)
            else MatrixSpec.model_validate(whole)
        )
    doc = publish_results(matrix, dest, spec, load_params(params), report)
    return sum(c["state"] == "done" for c in doc["cells"])


def commit(dest: Path, done: int, total: int) -> None:
    subprocess.run(["git", "add", "--", str(dest)], check=False)
    changed = subprocess.run(["git", "diff", "--cached", "--quiet", "--", str(dest)], check=False).returncode
    if changed:
        msg = f"policy matrix results: {done} of {total} cells finished ({dest})"
        res = subprocess.run(["git", "commit", "-q", "-m", msg, "--", str(dest)], check=False)
        print(f"commit: {'ok' if res.returncode == 0 else 'failed, retried next pass'} ({msg})", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--matrix", type=Path, default=Path("data/eval/matrix"))
    ap.add_argument("--dest", type=Path, default=DEST)
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    ap.add_argument("--spec-json", default=None, help="The run's MatrixSpec as JSON (default: the default).")
    ap.add_argument(
        "--report-spec-json",
        default=None,
        help="The whole matrix's (or a list of its parts'), when the run is a part.",
    )
    ap.add_argument(
        "--variants",
        action="append",
        default=None,
        help="The run's --variants ('NAME=BASE --section.key=value ...'), added to its spec; repeatable.",
    )
    ap.add_argument("--loop", type=float, default=0.0)
    ap.add_argument("--commit", action="store_true")
    args = ap.parse_args()
    while True:
        live = running(args.matrix)
        done = publish(
            args.matrix, args.dest, args.spec_json, args.params, args.report_spec_json, args.variants
        )
        total = len(json.loads((args.dest / "summary.json").read_text())["cells"])
        print(f"{time.strftime('%H:%M:%S')} published {done} of {total} cells", flush=True)
        if args.commit:
            commit(args.dest, done, total)
        if not args.loop or not live:
            break
        time.sleep(args.loop)


if __name__ == "__main__":
    main()
