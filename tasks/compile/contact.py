"""Graded speed inside precision: the ``contact`` frames of a precision span keep their own factor.

A precision span covers an approach and its end (the descent onto an object and the grasp, the carry
to the socket and the push). ESPADA's two labels give the whole span one factor. ``contact_codes``
marks, inside precision runs only, the frames that are the *last centimetres*: where the grippers'
remaining tool-point path to the end of the run is below ``distance`` metres, plus the frames within
``window`` frames of a gripper event (a gripper command crossing halfway between its extremes). Those frames get code
:data:`CONTACT` (2), the rest of the run stays precision, casual frames are untouched, so a person's
labels still decide casual against precision and RBD's cover invariant holds (a third code is only a
third factor, every frame is still in some replica).

    codes2 = contact_codes(codes, tools, gripper_cmd, distance=0.02, window=5)
    plan_replicas(codes2, {0: 4, 1: 2, 2: 1})

``tools`` is ``(T, G, 3)`` world positions of the grippers' tool points (a simulated sample's
``sim/oracle.parquet``, or the relations stage's 3D centers of the gripper entities).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tasks.compile.rbd import label_runs
from tasks.errors import EspadaError, MissingInputError

CONTACT = 2
"""Code of a contact frame (after casual 0 and precision 1 of :data:`tasks.schemas.LABELS`)."""
PRECISION = 1
GRIPPER_ENTITIES = ("left_gripper", "right_gripper")


class ContactError(EspadaError, ValueError):
    """The tool positions the contact refinement needs do not fit the dataset."""


def gripper_events(gripper: np.ndarray, level: float | None = None) -> np.ndarray:
    """Frames where any gripper command crosses ``level`` (the first frame on the new side), shape ``(k,)``.

    ``level`` ``None``: per gripper, halfway between its smallest and largest command in the episode (a
    gripper whose command never moves has no event)."""
    g = np.asarray(gripper, dtype=np.float64)
    if g.ndim == 1:
        g = g[:, None]
    if g.shape[0] < 2 or g.shape[1] == 0:
        return np.zeros(0, dtype=np.int64)
    lo, hi = g.min(axis=0), g.max(axis=0)
    mid = (lo + hi) / 2 if level is None else np.full(g.shape[1], level)
    side = g > mid
    moving = (hi - lo) > 1e-6
    change = np.any((side[1:] != side[:-1]) & moving, axis=1)
    return np.flatnonzero(change) + 1


def contact_codes(
    codes: np.ndarray,
    tools: np.ndarray,
    gripper: np.ndarray,
    distance: float = 0.02,
    window: int = 5,
) -> np.ndarray:
    """``codes`` with the contact frames of every precision run set to :data:`CONTACT` (see module doc)."""
    codes = np.asarray(codes)
    tools = np.asarray(tools, dtype=np.float64)
    n = codes.size
    if tools.shape[0] != n:
        raise ValueError(f"tools has {tools.shape[0]} frames, labels {n}")
    if distance < 0 or window < 0:
        raise ValueError(f"contact distance {distance} and window {window} must be >= 0")
    out = codes.astype(np.int8, copy=True)
    step = np.linalg.norm(np.diff(tools, axis=0), axis=2).max(axis=1) if n > 1 else np.zeros(0)
    near = np.zeros(n, dtype=bool)
    for e in gripper_events(gripper):
        near[max(0, e - window) : min(n, e + window + 1)] = True
    for run in label_runs(codes):
        if run.code != PRECISION:
            continue
        # remaining path of the faster-moving gripper from frame t to the run's last frame
        seg = step[run.start : run.end - 1]
        remaining = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])
        mark = (remaining < distance) | near[run.start : run.end]
        out[run.start : run.end][mark] = CONTACT
    return out


def oracle_tool_points(dataset: Path, lengths: Mapping[int, int]) -> dict[int, np.ndarray]:
    """Per episode, ``(T, 2, 3)`` world tool points of ``left_gripper`` / ``right_gripper`` from a simulated
    sample's ``sim/oracle.parquet``; raises naming the file and episode when they are missing."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from tasks.schemas import ORACLE_FILE, WORLD_CAMERA

    path = Path(dataset) / ORACLE_FILE
    if not path.is_file():
        raise MissingInputError(
            f"{path}: compile.contact_factor needs the grippers' 3D tool points; this dataset has no simulator "
            "oracle (only samples from `espada sample aloha` have one). Set compile.contact_factor: null"
        )
    t = pq.read_table(path, columns=["episode_index", "frame_index", "camera", "entity", "x", "y", "z"])
    t = t.filter(pc.equal(t["camera"], WORLD_CAMERA))
    ep = t["episode_index"].to_numpy()
    fr = t["frame_index"].to_numpy()
    ent = np.asarray(t["entity"].to_pylist(), dtype=object)
    xyz = np.stack([t[c].to_numpy(zero_copy_only=False) for c in ("x", "y", "z")], axis=1)
    out: dict[int, np.ndarray] = {}
    for e, n in lengths.items():
        tools = np.full((n, len(GRIPPER_ENTITIES), 3), np.nan)
        for g, name in enumerate(GRIPPER_ENTITIES):
            m = (ep == e) & (ent == name)
            f = fr[m]
            if f.size != n or f.min(initial=0) < 0 or f.max(initial=0) >= n:
                raise ContactError(
                    f"{path}: episode {e}: {int(f.size)} world rows for {name!r}, expected one per frame ({n})"
                )
            tools[f, g] = xyz[m]
        if np.isnan(tools).any():
            raise ContactError(f"{path}: episode {e}: null world positions for the grippers")
        out[e] = tools
    return out
