"""Prefect artifacts: what a run produced, shown in the Prefect UI next to its flow and task runs.

* each stage: a markdown summary (episodes, frames, rows, the stage's key figures: label fractions and
  alignment cost for propagate, replicas, mean speed-up and ``K'`` for compile) and a link to its output
  folder with the manifest's hash;
* propagate: a table of per-episode alignment cost and label fractions, worst-aligned first (the
  episodes most worth reviewing);
* long stages: a progress artifact updated as episodes finish (:func:`progress_sink`);
* the flow: a run summary keyed ``espada-run-<project>-<data folder>`` (:func:`run_key`), so successive
  scheduled runs of one deployment line up in the UI's artifact history.

Artifacts cost nothing outside a Prefect run (a plain ``espada stage`` has no run context, so nothing is
sent) and never make a stage fail: any error is logged and dropped.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _in_a_run() -> bool:
    from prefect.context import FlowRunContext, TaskRunContext

    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def slug(text: str) -> str:
    """An artifact key: lowercase letters, digits and dashes."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "x"


def _safely(what: str, fn: Callable[[], Any]) -> Any:
    try:
        if not _in_a_run():
            return None
        return fn()
    except Exception as exc:  # an artifact must never fail a stage
        log.warning("could not publish the %s artifact: %s", what, exc)
        return None


def _num(v: Any, digits: int = 3) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return "–" if v is None else str(v)


def stage_markdown(stage: str, manifest: Mapping[str, Any], state: str, out_dir: str) -> str:
    m = manifest.get("metrics", {})
    rows = [(o["path"], o["rows"]) for o in manifest.get("outputs", []) if o.get("rows") is not None]
    lines = [f"### {stage}: {'up to date (nothing ran)' if state == 'Cached' else 'ran'}", ""]
    if stage == "propagate":
        lines += [
            f"- episodes **{m.get('episodes')}**, frames **{m.get('frames')}**",
            f"- precision fraction **{_num(m.get('precision_fraction'))}**, forced by gripper events "
            f"{_num(m.get('forced_fraction'))}",
            f"- mean length-normalised DTW cost to the seed **{_num(m.get('dtw_cost_mean'), 4)}**"
            + (f", auto band mean rho {_num(m['auto_rho']['mean'])}" if m.get("auto_rho") else ""),
            f"- seeds: {manifest.get('backend', {}).get('seed_episodes')}",
        ]
    elif stage == "compile":
        lines += [
            f"- **{m.get('source_episodes')}** source episodes, {m.get('frames_in')} frames → **{m.get('replicas')}** "
            f"replicas, {m.get('frames_out')} frames",
            f"- mean speed-up **{_num(m.get('mean_speedup'), 2)}×**, recommended chunk horizon **K' = {m.get('chunk_horizon')}**",
            f"- cameras: {manifest.get('backend', {}).get('video') or 'none'}",
        ]
    else:
        figures = {k: v for k, v in m.items() if isinstance(v, int | float) and not isinstance(v, bool)}
        lines += [f"- {k}: **{_num(v)}**" for k, v in figures.items()]
    lines += [f"- table `{p}`: {n} rows" for p, n in rows]
    lines += [
        "",
        f"Output `{out_dir}`, sha256 `{manifest.get('sha256', '')[:16]}`, fingerprint `{manifest.get('fingerprint', '')[:16]}`",
    ]
    return "\n".join(lines)


def publish_stage(stage: str, manifest: Mapping[str, Any], state: str, out_dir: str) -> None:
    """The stage's markdown summary and link artifacts (and propagate's per-episode table)."""

    def go() -> None:
        from prefect.artifacts import create_link_artifact, create_markdown_artifact

        create_markdown_artifact(
            markdown=stage_markdown(stage, manifest, state, out_dir),
            key=f"espada-{slug(stage)}",
            description=f"espada stage {stage}: {state.lower()}",
        )
        create_link_artifact(
            link=Path(out_dir).resolve().as_uri(),
            link_text=f"{Path(out_dir).name} (sha256 {manifest.get('sha256', '')[:12]})",
            key=f"espada-{slug(stage)}-output",
            description=f"output folder of {stage}; manifest sha256 {manifest.get('sha256')}",
        )
        if stage == "propagate":
            table = episode_table(Path(out_dir))
            if table:
                from prefect.artifacts import create_table_artifact

                create_table_artifact(
                    table=table,
                    key="espada-propagate-episodes",
                    description="per-episode alignment cost and label fractions, worst-aligned first",
                )

    _safely(f"{stage} summary", go)


def episode_table(folder: Path, limit: int = 200) -> list[dict[str, Any]]:
    """Per episode: seed, DTW cost (``segments.parquet``'s length-normalised ``cost^2 / len(path)``, the
    cost propagate picked the seed by and the studio's overview shows), precision and forced fractions;
    worst-aligned first."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    segs = pq.read_table(folder / "segments.parquet", columns=["episode_index", "seed_episode", "dtw_cost"])
    frames = pq.read_table(folder / "frame_labels.parquet", columns=["episode_index", "label", "forced"])
    out = []
    eps = frames.column("episode_index").to_numpy()
    is_prec = pc.equal(frames.column("label"), "precision").to_numpy(zero_copy_only=False)
    forced = frames.column("forced").to_numpy(zero_copy_only=False)
    first: dict[int, tuple[Any, Any]] = {}
    for e, s, c in zip(
        *(segs.column(k).to_pylist() for k in ("episode_index", "seed_episode", "dtw_cost")), strict=True
    ):
        first.setdefault(e, (s, c))
    for e in sorted(first):
        mask = eps == e
        n = int(mask.sum())
        seed, cost = first[e]
        out.append(
            {
                "episode": e,
                "seed": seed,
                "dtw_cost": None if cost is None else round(float(cost), 3),
                "frames": n,
                "precision_fraction": round(float(is_prec[mask].mean()), 4) if n else None,
                "forced_fraction": round(float(forced[mask].mean()), 4) if n else None,
            }
        )
    out.sort(key=lambda r: -(r["dtw_cost"] if r["dtw_cost"] is not None else -1.0))
    return out[:limit]


def publish_run(record: Mapping[str, Any]) -> None:
    """The flow's run summary, keyed by the pipeline and its data folder (comparable across runs)."""

    def go() -> None:
        from prefect.artifacts import create_markdown_artifact

        create_markdown_artifact(
            markdown=run_markdown(record),
            key=run_key(record),
            description=f"espada run on {Path(str(record.get('dataset'))).name}",
        )

    _safely("run summary", go)


def run_key(record: Mapping[str, Any]) -> str:
    """``espada-run-<project>-<data folder>``: one history per pipeline (two projects whose data folders
    are both ``data`` keep theirs apart on one Prefect server)."""
    data = Path(str(record["data"]))
    project = Path(str(record.get("project") or data.parent))
    try:
        where = data.relative_to(project).as_posix()
    except ValueError:
        where = data.name
    return f"espada-run-{slug(project.name)}-{slug(where)}"[:110]


def run_markdown(record: Mapping[str, Any]) -> str:
    stages: Sequence[Mapping[str, Any]] = record["stages"]
    lines = [
        f"## espada run on `{Path(str(record.get('dataset'))).name}`",
        "",
        f"{time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(record['started']))}, "
        f"{record['finished'] - record['started']:.1f} s of stages; data folder `{record['data']}`",
        "",
        "| stage | state | seconds | key figures |",
        "|---|---|---|---|",
    ]
    for s in stages:
        m = s.get("metrics") or {}
        if s["stage"] == "propagate":
            key = f"precision {_num(m.get('precision_fraction'))}, DTW cost {_num(m.get('dtw_cost_mean'), 1)}"
        elif s["stage"] == "compile":
            key = f"{m.get('replicas')} replicas, speed-up {_num(m.get('mean_speedup'), 2)}×, K' = {m.get('chunk_horizon')}"
        elif s["state"] == "Skipped":
            key = s.get("reason") or ""
        else:
            key = ", ".join(f"{k} {v}" for k, v in (s.get("rows") or {}).items())
        lines.append(f"| {s['stage']} | {s['state']} | {_num(s.get('seconds'), 2)} | {key} |")
    dvc = record.get("dvc") or {}
    lines += ["", f"DVC: {'recorded' if dvc.get('recorded') else dvc.get('reason')}"]
    return "\n".join(lines)


@contextmanager
def progress_sink(stage: str) -> Iterator[None]:
    """While a stage runs in a Prefect task, mirror its progress bar in a progress artifact."""
    from tasks.progress import sink

    state: dict[str, Any] = {"id": None, "last": -1.0}

    def update(done: int, total: int | None, description: str) -> None:
        if not total:
            return
        pct = 100.0 * done / total
        if state["id"] is not None and pct - state["last"] < 5 and done < total:
            return

        def go() -> None:
            from prefect.artifacts import create_progress_artifact, update_progress_artifact

            if state["id"] is None:
                state["id"] = create_progress_artifact(
                    progress=pct, key=f"espada-{slug(stage)}-progress", description=description
                )
            else:
                update_progress_artifact(state["id"], pct, description=description)
            state["last"] = pct

        _safely(f"{stage} progress", go)

    with sink(update):
        yield
