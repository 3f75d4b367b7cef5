"""Tables and figures of the evaluation matrix from whatever cells have finished.

    report = write_report(root, spec, params, out=root)     # matrix.md, matrix.png, frontier.png, cells.csv

Reads the published cell folders under ``root`` (``<task>/seed<k>/<cell>/cell.json`` and
``rollouts.csv``), never anything a cell did not publish; cells of the plan without a folder are listed
as *not run* (or as failed, with the flow's reason from ``status.json``), never filled in. Every number
states its ``n``. Statistics are those of :mod:`tasks.evaluate.policy_stats`.

The report's parts: which cells and parts it covers (:mod:`tasks.evaluate.matrix_cells`), their
statistics (:mod:`tasks.evaluate.matrix_stats`), the markdown (:mod:`tasks.evaluate.matrix_markdown`)
and the figures (:mod:`tasks.evaluate.matrix_plots`). :func:`publish_results` is the one way results
are published (``espada evaluate matrix --publish DIR``; ``benchmarks/policy_matrix_publish.py`` runs
that command in a loop).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from tasks.atomic import atomic_path, write_json, write_text
from tasks.evaluate.matrix import MatrixSpec, cell_record_path, plan_cells
from tasks.evaluate.matrix_cells import (  # noqa: F401  (re-exported: the report's one import)
    PARTS_FILE,
    STATUS_FILE,
    Parts,
    as_parts,
    load_cells,
    published_parts,
    stale_reason,
    with_part,
)
from tasks.evaluate.matrix_markdown import markdown
from tasks.evaluate.matrix_plots import plot_frontier, plot_matrix
from tasks.evaluate.matrix_stats import summarise_matrix
from tasks.params import Params


def write_report(root: Path, spec: Parts, p: Params, out: Path | None = None) -> dict[str, Any]:
    """``matrix.md``, ``summary.json``, ``cells.csv``, ``matrix.png`` and ``frontier.png`` in ``out``
    (``spec``: the matrix, or its parts; see :data:`Parts`)."""
    out = Path(out or root)
    out.mkdir(parents=True, exist_ok=True)
    doc = summarise_matrix(Path(root), spec, p)
    write_text(out / "matrix.md", markdown(doc, spec, p))
    write_text(out / "summary.json", json.dumps(_clean(doc), indent=1, default=_json))
    cols = [
        "task",
        "seed",
        "name",
        "variant",
        "state",
        "successes",
        "rollouts",
        "K",
        "seconds",
        "cpu_seconds",
        "seconds_per_step",
        "seconds_per_rollout",
        "reason",
        "command",
    ]
    with atomic_path(out / "cells.csv") as tmp, tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(doc["cells"])
    plot_matrix(doc, out / "matrix.png")
    plot_frontier(doc, out / "frontier.png")
    return doc


def _clean(o: Any) -> Any:
    """NaN and infinities as null (strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json(o: Any) -> Any:
    if isinstance(o, np.integer | np.floating):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return str(o)


PUBLISHED_FILES = ("rollouts.csv", "train.csv", "cell.json", "manifest.json")


def copy_file(src: Path, dst: Path) -> Path:
    """Copy ``src`` to ``dst`` atomically (a reader never sees half a file)."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)
    return dst


def publish_results(
    root: Path, dest: Path, spec: MatrixSpec, p: Params, report_spec: Parts | None = None
) -> dict[str, Any]:
    """Copy every finished cell's small tables to ``dest/cells/<task>/seed<k>/<cell>/`` and write the
    report there (what ``benchmarks/results/policy_matrix`` holds); policies and data stay behind.

    ``report_spec`` is the matrix the report covers when this run is one part of it (say ``--seeds 2``
    on a second machine, or a frontier on another task), or the list of its parts: cells of the other
    parts already in ``dest`` are kept with their states in ``status.json``, and the report counts them
    (default: the run's own ``spec``). Only cells this run has finished are written there, and nothing
    is removed.
    """
    dest = Path(dest)
    # Checked before anything is written: a part that cannot share the folder's report changes nothing.
    parts = as_parts(report_spec) if report_spec is not None else with_part(published_parts(dest), spec)
    done, _, _ = load_cells(Path(root), plan_cells(spec, p), spec, p)
    # Only finished cells are copied, and nothing is removed: a cell this run plans but has not (yet)
    # finished, say an `original` another part published, keeps its published copy until replaced; a
    # published copy made with other parameters is reported as not run, never counted.
    for c in done:
        target = dest / "cells" / c.task / f"seed{c.seed}" / c.name
        target.mkdir(parents=True, exist_ok=True)
        for name in PUBLISHED_FILES:
            copy_file(c.path(root) / name, target / name)
        record = cell_record_path(c.path(root))  # what it cost (its timings), beside it as in the run
        if record is not None and record.is_file():
            copy_file(record, target.parent / record.parent.parent.name / record.parent.name / record.name)
    status = Path(root) / STATUS_FILE
    (dest / "cells").mkdir(parents=True, exist_ok=True)
    if status.is_file():
        doc = json.loads(status.read_text())
        try:
            before = json.loads((dest / "cells" / STATUS_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            before = {}
        for k in ("cells", "inputs"):  # the other parts' states stay
            doc[k] = {**dict(before.get(k) or {}), **dict(doc.get(k) or {})}
        write_json(dest / "cells" / STATUS_FILE, doc, indent=1)
    write_text(
        dest / "cells" / PARTS_FILE,
        json.dumps([part.model_dump(mode="json") for part in parts], indent=1) + "\n",
    )
    return write_report(dest / "cells", parts, p, out=dest)
