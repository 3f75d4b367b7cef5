"""One source episode's compiled replicas (RBD, stride-end actions, Eq. 4 ``K'``) and the run's tally.

:func:`plan_episode` turns an episode's label codes and state into the replicas compile writes;
:func:`replica_rows` is their ``replicas.parquet`` rows; :class:`_Tally` keeps the counts and ``K'``
histograms over the whole run (bounded memory) that ``compile.json`` reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from tasks.compile.contact import CONTACT
from tasks.compile.rbd import (
    Replica,
    action_frames,
    chunk_horizons,
    plan_replicas,
    recommend_horizon,
    replica_count,
)
from tasks.params import CompileParams
from tasks.schemas import LABELS

_LABEL_NAMES = pa.array(LABELS, pa.string())


def person_codes(codes: np.ndarray) -> np.ndarray:
    """Label codes as the person's labels: a contact frame (:data:`~tasks.compile.contact.CONTACT`) is a
    precision frame whose factor was refined; ``replicas.parquet``'s ``factor`` column shows it."""
    out = np.asarray(codes).astype(np.int64)
    out[out == CONTACT] = LABELS.index("precision")
    return out


def replica_rows(replica_episode: int, source_episode: int, cr: CompiledReplica) -> pa.Table:
    """Rows of ``replicas.parquet`` for one compiled episode (undefined ``K'`` is null)."""
    rep, kh = cr.replica, cr.chunk_horizon
    n = rep.frames.size
    return pa.table(
        {
            "replica_episode": pa.array(np.full(n, replica_episode, dtype=np.int64)),
            "replica_frame": pa.array(np.arange(n, dtype=np.int64)),
            "source_episode": pa.array(np.full(n, source_episode, dtype=np.int64)),
            "source_frame": pa.array(rep.frames),
            "action_frame": pa.array(cr.action_frames),
            "replica": pa.array(np.full(n, rep.m, dtype=np.int32)),
            "label": _LABEL_NAMES.take(pa.array(person_codes(cr.codes))),
            "factor": pa.array(rep.factors),
            "chunk_horizon": pa.array(kh, mask=kh < 0),
        }
    )


@dataclass(frozen=True)
class CompiledReplica:
    """One compiled episode before writing: which source frames, which actions, and ``K'`` per frame."""

    replica: Replica
    action_frames: np.ndarray
    chunk_horizon: np.ndarray
    """``K'`` per kept frame; ``-1`` where undefined (no motion over the original horizon)."""
    codes: np.ndarray
    """Label code per kept frame."""


def plan_episode(
    codes: np.ndarray, state: np.ndarray, factor_of: dict[int, int], params: CompileParams
) -> tuple[list[CompiledReplica], int, int]:
    """Compiled replicas of one source episode, with the counts of replicas left out.

    Returns ``(replicas, empty_or_duplicate, too_short)``: RBD replicas that keep at least
    ``params.min_replica_frames`` frames, each with its stride-end action frames and Eq. 4 ``K'``.
    """
    n = codes.size
    planned = plan_replicas(codes, factor_of)
    skipped = replica_count(codes, factor_of) - len(planned)
    out, short = [], 0
    for rep in planned:
        if rep.frames.size < params.min_replica_frames:
            short += 1
            continue
        out.append(
            CompiledReplica(
                rep,
                action_frames(rep.frames, n),
                chunk_horizons(state, rep.frames, params.chunk_size),
                codes[rep.frames],
            )
        )
    return out, skipped, short


def _horizon_summary(hist: np.ndarray, chunk_size: int) -> dict[str, Any]:
    total = int(hist.sum())
    if total == 0:
        return {"frames": 0, "median": None, "mean": None, "p10": None, "p90": None}
    cum = np.cumsum(hist)

    def q(p: float) -> int:
        return int(np.searchsorted(cum, max(1, int(np.ceil(p * total)))))

    return {
        "frames": total,
        "median": recommend_horizon(hist, chunk_size),
        "mean": round(float((np.arange(hist.size) * hist).sum() / total), 3),
        "p10": q(0.10),
        "p90": q(0.90),
    }


@dataclass
class _Tally:
    """Counts and ``K'`` histograms over the whole run (bounded: one bin per possible ``K'``)."""

    chunk_size: int
    counts: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            (
                "source_episodes",
                "frames_in",
                "frames_out",
                "replicas",
                "replicas_empty_or_duplicate",
                "replicas_too_short",
                "frames_uncovered",
            ),
            0,
        )
    )
    label_in: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABELS, 0))
    label_out: dict[str, int] = field(default_factory=lambda: dict.fromkeys(LABELS, 0))
    undefined: int = 0
    contact_in: int = 0
    contact_out: int = 0
    speedup_sum: float = 0.0
    hist: np.ndarray = field(init=False)
    hist_by_label: dict[str, np.ndarray] = field(init=False)

    def __post_init__(self) -> None:
        self.hist = np.zeros(self.chunk_size + 1, dtype=np.int64)
        self.hist_by_label = {lab: np.zeros(self.chunk_size + 1, dtype=np.int64) for lab in LABELS}

    def add_episode(
        self, codes: np.ndarray, compiled: list[CompiledReplica], skipped: int, short: int
    ) -> None:
        n = codes.size
        covered = np.zeros(n, dtype=bool)
        for cr in compiled:
            covered[cr.replica.frames] = True
        self.counts["source_episodes"] += 1
        self.counts["frames_in"] += n
        self.counts["replicas_empty_or_duplicate"] += skipped
        self.counts["replicas_too_short"] += short
        self.counts["frames_uncovered"] += int(n - covered.sum())
        self.contact_in += int((codes == CONTACT).sum())
        for code, lab in enumerate(LABELS):
            self.label_in[lab] += int((person_codes(codes) == code).sum())
        for cr in compiled:
            kh, ok = cr.chunk_horizon, cr.chunk_horizon > 0
            self.hist += np.bincount(kh[ok], minlength=self.chunk_size + 1)
            self.contact_out += int((cr.codes == CONTACT).sum())
            pc = person_codes(cr.codes)
            for code, lab in enumerate(LABELS):
                mine = pc == code
                self.hist_by_label[lab] += np.bincount(kh[ok & mine], minlength=self.chunk_size + 1)
                self.label_out[lab] += int(mine.sum())
            self.undefined += int((~ok).sum())
            self.counts["replicas"] += 1
            self.counts["frames_out"] += int(cr.replica.frames.size)
            self.speedup_sum += n / cr.replica.frames.size

    def summary(self) -> dict[str, Any]:
        reps = self.counts["replicas"]
        return {
            **self.counts,
            "label_frames_in": self.label_in,
            "label_frames_out": self.label_out,
            "contact_frames_in": self.contact_in,
            "contact_frames_out": self.contact_out,
            "mean_speedup": round(self.speedup_sum / reps, 4) if reps else None,
            "chunk_horizon": {
                "recommended": recommend_horizon(self.hist, self.chunk_size),
                "rule": "median of the per-frame K' of all compiled frames, rounded, clipped to [1, chunk_size]",
                "undefined_frames": self.undefined,
                **_horizon_summary(self.hist, self.chunk_size),
                "by_label": {
                    lab: _horizon_summary(h, self.chunk_size) for lab, h in self.hist_by_label.items()
                },
            },
        }
