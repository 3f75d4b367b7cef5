"""Timeline plot of segmentations: per episode, truth and prediction bars with the r_t curves underneath.

    plot_segments(Path("out/seed_labels"), Path("seg.png"), truth=Path("data/sample/raw"),
                  relations=Path("out/relations"), episodes=[0, 1, 2])

CLI: ``espada plot segments --segments PRED [--truth TRUTH] [--relations DIR] --out x.png [--episodes 0,1,2]``.
The r_t curves are the distances on the selected camera at each frame; null distances are gaps.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from tasks.errors import InputError
from tasks.evaluate.segments import resolve_segments
from tasks.schemas import RELATIONS_FILE, atomic_path, read_frame
from tasks.segments import Segment, read_segments, table_segments

COLOURS = {"casual": "#9ecae1", "precision": "#e6550d"}


def _bars(ax: Any, rows: list[tuple[str, list[Segment]]]) -> None:
    for y, (_, segs) in enumerate(rows):
        for s in segs:
            ax.broken_barh(
                [(s.start, s.end - s.start)],
                (y + 0.1, 0.8),
                facecolors=COLOURS[s.label],
                edgecolor="black",
                linewidth=0.4,
            )
    ax.set_yticks([y + 0.5 for y in range(len(rows))], [name for name, _ in rows])
    ax.set_ylim(0, len(rows))
    ax.invert_yaxis()


def plot_segments(
    segments: Path,
    out: Path,
    truth: Path | None = None,
    relations: Path | None = None,
    episodes: Sequence[int] | None = None,
) -> Path:
    """Write a PNG timeline of ``segments`` (optionally against ``truth`` and with r_t); return its path.
    ``out`` may not be, or lie inside, any of them (a stage output or the dataset stays as it was)."""
    from tasks.contract import check_overlap

    check_overlap(Path(out), {"segments": segments, "truth": truth, "relations": relations})
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    pred = table_segments(read_segments(segments))
    true = table_segments(read_segments(truth)) if truth is not None else {}
    rel = None
    if relations is not None:
        rpath = Path(relations) / RELATIONS_FILE if Path(relations).is_dir() else Path(relations)
        rel = read_frame(rpath, "relations").filter(pl.col("selected"))
    eps = list(episodes) if episodes is not None else sorted(pred)[:3]
    missing = [e for e in eps if e not in pred]
    if missing:
        raise InputError(
            f"{resolve_segments(segments)}: no segments for episode(s) {missing}; has {sorted(pred)}"
        )
    per = 3 if rel is not None else 1
    fig = plt.figure(figsize=(11, (1.2 + (1.8 if rel is not None else 0)) * len(eps) + 0.6))
    gs = fig.add_gridspec(
        len(eps) * per, 1, height_ratios=([1, 2, 0.35] if rel is not None else [1]) * len(eps), hspace=0.15
    )
    for k, ep in enumerate(eps):
        rows = ([("truth", true[ep])] if ep in true else []) + [("pred", pred[ep])]
        length = max(s.end for _, segs in rows for s in segs)
        ax = fig.add_subplot(gs[k * per])
        _bars(ax, rows)
        ax.set_xlim(0, length)
        ax.set_title(f"episode {ep}", loc="left", fontsize=9)
        if rel is not None:
            ax.tick_params(labelbottom=False)
            ax2 = fig.add_subplot(gs[k * per + 1], sharex=ax)
            r = rel.filter(pl.col("episode_index") == ep).sort("frame_index")
            for (g, o), grp in r.group_by(["gripper", "object"], maintain_order=True):
                curve = np.full(length, np.nan)
                f = grp["frame_index"].to_numpy()
                keep = f < length
                curve[f[keep]] = grp["distance"].to_numpy().astype(float)[keep]
                ax2.plot(np.arange(length), curve, linewidth=1, label=f"r({g}, {o})")
            ax2.set_ylabel("r_t")
            ax2.legend(fontsize=7, ncol=3, loc="upper right")
            ax2.set_xlabel("frame")
            fig.add_subplot(gs[k * per + 2]).axis("off")
        else:
            ax.set_xlabel("frame")
    fig.legend(
        handles=[Patch(color=c, label=n) for n, c in COLOURS.items()], loc="upper right", ncol=2, fontsize=8
    )
    out = Path(out)
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out
