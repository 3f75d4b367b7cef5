"""A project's file layout: the folder and file names ``espada run``, ``dvc.yaml`` and the studio share.

A module of names only (no project or DVC logic), so that :mod:`flows.project` and :mod:`flows.dvc`, which
use each other's names, import these from here instead of from each other.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tasks.params import Params

SOURCE = "00_source"
"""The dataset's identity folder under the data folder (the ``source`` stage of ``dvc.yaml``)."""
METRICS = "metrics.json"
PLOTS = "plots"
SPEEDUP_PLOT = f"{PLOTS}/speedup.csv"
COST_PLOT = f"{PLOTS}/episode_cost.csv"


def part_file(part: str) -> str:
    """The identity file of a dataset part (``sim/oracle.parquet`` -> ``sim__oracle.parquet.sha256``)."""
    return part.replace("/", "__") + ".sha256"


def data_folder(params: Params) -> str:
    """The data folder relative to the project: ``data`` for the sample, ``data/<name>`` for a dataset."""
    name = params.dataset.name
    return "data" if name is None else f"data/{name}"
