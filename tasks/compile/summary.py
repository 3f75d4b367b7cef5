"""What compile writes beside the dataset: ``compile.json`` (:func:`_summary`) and the train/val splits.

``compile.json`` holds counts, speed-up, the recommended ``K'`` and the ``lerobot-train`` flags using it:
no timings or absolute paths, so identical runs give identical files.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tasks.compile.plan import _Tally
from tasks.dataset.reader import STATE
from tasks.errors import InputError
from tasks.params import CompileParams

GEOMETRY = STATE
"""The signal Eq. 4 measures displacement on (joint space: the datasets carry no end-effector positions)."""


def write_splits(root: Path, sources: list[int], val_fraction: float) -> dict[str, Any]:
    """``meta/info.json`` ``splits`` with every replica of a source episode on the same side: the last
    ``ceil(val_fraction * sources)`` source episodes' replicas (contiguous, at the end) are ``val``."""
    import math

    order = list(dict.fromkeys(sources))
    n_val = math.ceil(val_fraction * len(order)) if val_fraction > 0 else 0
    if val_fraction > 0 and n_val >= len(order):
        raise InputError(
            f"compile.val_fraction {val_fraction} leaves no source episode for training ({len(order)} in all)"
        )
    val_sources = set(order[len(order) - n_val :])
    first_val = next((i for i, s in enumerate(sources) if s in val_sources), len(sources))
    if any(s not in val_sources for s in sources[first_val:]):
        raise RuntimeError("replicas of one source episode are not contiguous; cannot split without leaking")
    splits = {"train": f"0:{first_val}"}
    if n_val:
        splits["val"] = f"{first_val}:{len(sources)}"
    info_path = root / "meta" / "info.json"
    doc = json.loads(info_path.read_text())
    doc["splits"] = splits
    info_path.write_text(json.dumps(doc, indent=4) + "\n")
    return {
        "splits": splits,
        "train_episodes": list(range(first_val)),
        "val_source_episodes": sorted(val_sources),
    }


def _summary(
    labels_file: str,
    labels_schema: str,
    repo_id: str,
    params: CompileParams,
    fps: int,
    tally: _Tally,
    cameras: tuple[str, ...],
    skipped_cameras: dict[str, str],
    episodes: list[int],
    split: dict[str, Any] | None = None,
    tool_points: dict[str, Any] | None = None,
) -> dict[str, Any]:
    body = tally.summary()
    recommended = body["chunk_horizon"]["recommended"]
    k = recommended if recommended is not None else params.chunk_size
    # Flag names checked against lerobot 0.4.4: DatasetConfig.repo_id / root, ACTConfig.chunk_size /
    # n_action_steps (n_action_steps <= chunk_size is enforced by ACTConfig). The dataset root is added
    # where the command is printed (an absolute path is machine-specific: not in this file).
    flags = [
        f"--dataset.repo_id={repo_id}",
        "--policy.type=act",
        f"--policy.chunk_size={k}",
        f"--policy.n_action_steps={k}",
    ]
    if split is not None and "val" in split["splits"]:
        # lerobot-train has no split option: train on the train side's replica episodes only.
        flags.append(f"--dataset.episodes=[{','.join(str(e) for e in split['train_episodes'])}]")
    return {
        "labels": labels_file,
        "labels_schema": labels_schema,
        "fps": fps,
        "factors": dict(params.factors),
        "action_target": {
            "mode": params.action_target,
            "reached_lag": params.reached_lag if params.action_target != "command" else None,
        },
        "contact": None
        if params.contact_factor is None
        else {
            "factor": params.contact_factor,
            "distance_m": params.contact_distance,
            "window_frames": params.contact_window,
            "frames_in": tally.contact_in,
            "frames_out": tally.contact_out,
            **(tool_points or {}),
        },
        "chunk_size": params.chunk_size,
        "episodes": episodes,
        **body,
        "geometry": f"{GEOMETRY} (joint space; no end-effector positions in the dataset)",
        "dataset_written": params.write_dataset,
        "repo_id": repo_id if params.write_dataset else None,
        "cameras": list(cameras),
        "video": params.video if cameras else None,
        "cameras_skipped": skipped_cameras,
        "splits": split["splits"] if split else None,
        "val_source_episodes": split["val_source_episodes"] if split else [],
        "lerobot_train": {"flags": flags},
    }


def stage_metrics(summary: dict[str, Any]) -> dict[str, Any]:
    """The compile stage's manifest metrics from its ``compile.json`` summary (sharded or not)."""
    keys = ("source_episodes", "frames_in", "frames_out", "replicas", "mean_speedup")
    contact = summary.get("contact") or {}
    return (
        {key: summary[key] for key in keys}
        | {"chunk_horizon": summary["chunk_horizon"]["recommended"]}
        | ({"contact_source": contact["source"]} if "source" in contact else {})
    )
