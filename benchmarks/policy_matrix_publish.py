"""Publish a running evaluation matrix's finished cells as they finish, and commit them.

    .venv/bin/python benchmarks/policy_matrix_publish.py [--loop 600] [--commit] -- \
        --out data/eval/matrix --publish benchmarks/results/policy_matrix [espada evaluate matrix options]

A thin loop around the one publish path, ``espada evaluate matrix --report-only --publish DIR`` (the
options after ``--`` are that command's, the same as the run's: ``--tasks``, ``--seeds``, ``--variants``,
...). Each pass runs that command, which copies every finished cell's ``rollouts.csv``, ``train.csv``,
``cell.json``, ``manifest.json`` and run record to ``DIR/cells/<task>/seed<k>/`` and rewrites the report
there. With ``--commit`` the folder is committed when it changed (only that folder; a busy git index is
retried on the next pass). With ``--loop S`` it repeats every ``S`` seconds until the matrix's
``status.json`` shows no cell pending or running and the matrix process is gone.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def running(matrix: Path) -> bool:
    """The matrix process is alive and has cells pending or running."""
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


def option(args: list[str], name: str, default: str | None = None) -> str | None:
    """The value of ``--name VALUE`` or ``--name=VALUE`` in ``args`` (the last one given)."""
    found = default
    for i, a in enumerate(args):
        if a == name and i + 1 < len(args):
            found = args[i + 1]
        elif a.startswith(name + "="):
            found = a.partition("=")[2]
    return found


def publish(args: list[str]) -> int:
    """One pass: ``espada evaluate matrix --report-only ARGS``; returns its exit status."""
    espada = Path(sys.executable).parent / "espada"
    return subprocess.run([str(espada), "evaluate", "matrix", "--report-only", *args], check=False).returncode


def commit(dest: Path) -> None:
    subprocess.run(["git", "add", "--", str(dest)], check=False)
    changed = subprocess.run(["git", "diff", "--cached", "--quiet", "--", str(dest)], check=False).returncode
    if changed:
        summary = json.loads((dest / "summary.json").read_text())
        done = sum(c["state"] == "done" for c in summary["cells"])
        msg = f"policy matrix results: {done} of {len(summary['cells'])} cells finished ({dest})"
        res = subprocess.run(["git", "commit", "-q", "-m", msg, "--", str(dest)], check=False)
        print(f"commit: {'ok' if res.returncode == 0 else 'failed, retried next pass'} ({msg})", flush=True)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ours, _, matrix_args = _split(argv)
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    ap.add_argument("--loop", type=float, default=0.0, help="Repeat every S seconds while the matrix runs.")
    ap.add_argument("--commit", action="store_true", help="git commit the published folder when it changed.")
    args = ap.parse_args(ours)
    dest = option(matrix_args, "--publish")
    if dest is None:
        ap.error("after --, give the matrix's options with --publish DIR (and its --out)")
    matrix = Path(option(matrix_args, "--out", "data/eval/matrix") or "data/eval/matrix")
    while True:
        live = running(matrix)
        rc = publish(matrix_args)
        print(f"{time.strftime('%H:%M:%S')} published {matrix} -> {dest} (exit {rc})", flush=True)
        if rc == 0 and args.commit:
            commit(Path(dest))
        if not args.loop or not live:
            return rc
        time.sleep(args.loop)


def _split(argv: list[str]) -> tuple[list[str], str, list[str]]:
    if "--" not in argv:
        return argv, "", []
    i = argv.index("--")
    return argv[:i], "--", argv[i + 1 :]


if __name__ == "__main__":
    sys.exit(main())
