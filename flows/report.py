"""``espada report``: one self-contained HTML page per pipeline run, for a person to read in a minute.

From a run record (``DATA/.runs/*.json``, written by every ``espada run``) and the stage folders it
names: one sentence on what the run produced and what it cost; the stages that ran, came from the
cache or were skipped (with the reason), with their time inside the stage and orchestration overhead;
label timelines of the seed and the worst-aligned episodes, drawn by the studio's own timeline code
(``flows/studio/static/timeline.js``, inlined); the distributions of per-episode speed-up and of the
chunk horizon ``K'`` (a matplotlib PNG) with the ``lerobot-train`` command; and the lineage of the
final artefact. The page is rendered from ``flows/studio/templates/report.html`` (Jinja2); nothing is
fetched from outside the file.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from flows.lineage import lineage
from tasks.schemas import LABELS

STUDIO = Path(__file__).resolve().parent / "studio"
TEMPLATES = STUDIO / "templates"
TIMELINE_JS = STUDIO / "static" / "timeline.js"


def latest_run(data: Path) -> Path:
    from tasks.errors import MissingInputError

    runs = sorted((Path(data) / ".runs").glob("*.json"))
    if not runs:
        raise MissingInputError(
            f"{Path(data) / '.runs'}: no run records; run `espada run` first (or give --data / --run)"
        )
    return runs[-1]


RECORD_KEYS = ("run_id", "stages", "started", "finished")


def read_record(path: Path, keys: Sequence[str] = RECORD_KEYS) -> dict[str, Any]:
    """A run record, or an error naming the file and what it lacks."""
    from tasks.errors import InputError, MissingInputError

    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"{path}: no such run record")
    try:
        record = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a run record (not JSON: {exc})") from None
    missing = [k for k in keys if not isinstance(record, dict) or k not in record]
    if missing:
        raise InputError(f"{path}: not a run record (no {', '.join(missing)})")
    return dict(record)


def _png(fig: Any) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _secs(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def stage_rows(record: Mapping[str, Any]) -> list[dict[str, Any]]:
    longest = max((s.get("seconds") or 0.0 for s in record["stages"]), default=0.0) or 1.0
    rows = []
    for s in record["stages"]:
        seconds = s.get("seconds") or 0.0
        inside = s.get("stage_seconds")
        overhead = s.get("overhead") or 0.0
        rows_text = ", ".join(f"{k}: {v:,}" for k, v in (s.get("rows") or {}).items() if v is not None)
        if s["state"] == "Skipped":
            note = s.get("reason") or ""
        elif s["state"] == "Cached":
            note = "cache hit: inputs, params and code unchanged"
        else:
            shards = [t for t in s.get("tasks", []) if "shard" in t.get("name", "")]
            note = f"{len(shards)} shards + merge" if shards else ""
        rows.append(
            {
                "stage": s["stage"],
                "state": s["state"],
                "seconds_text": "" if s["state"] == "Skipped" else _secs(seconds),
                "bar_stage": round(220 * (inside or 0.0) / longest),
                "bar_overhead": round(220 * (overhead if inside is not None else seconds) / longest),
                "rows_text": rows_text,
                "note": note,
            }
        )
    return rows


def timeline_rows(
    prop: Path, seed: Path | None, max_episodes: int, truth: Path | None = None
) -> dict[str, Any] | None:
    """The seed episodes, then the episodes with the highest DTW cost, as the studio's strip rows."""
    from flows.studio.sources import load_propagated, runs
    from tasks.schemas import read_table
    from tasks.segments import merge_adjacent, table_segments

    p = load_propagated(prop)
    if p is None or not p.codes:
        return None
    seeds = table_segments(read_table(seed / "segments.parquet", "segments")) if seed else {}
    true = table_segments(read_table(truth, "segments")) if truth is not None and truth.is_file() else {}
    by_cost = sorted(
        (e for e in p.codes if e not in seeds),
        key=lambda e: -(p.dtw_cost.get(e) or 0.0),
    )
    chosen = [e for e in sorted(seeds) if e in p.codes][:max_episodes]
    chosen += by_cost[: max(0, max_episodes - len(chosen))]
    rows: list[dict[str, Any]] = []
    for ep in chosen:
        cost = p.dtw_cost.get(ep)
        title = f"ep {ep} · seed" if ep in seeds else f"ep {ep} · cost {(cost or 0.0):.3g}"
        rows.append(
            {
                "title": title,
                "length": len(p.codes[ep]),
                "seed": runs(seeds[ep]) if ep in seeds else None,
                "truth": runs(merge_adjacent(true[ep])) if ep in true else None,
                "prop": runs(p.segments[ep]),
                "forced": p.forced.get(ep),
            }
        )
    n = len(p.codes)
    caption = (
        f"{len(rows)} of {n} episodes: the seed episode(s) (top strip: the seed's labels), then the episodes "
        "with the highest length-normalised DTW cost to their seed, the ones most worth a look "
        "(`espada studio` shows them all). Strips: seed labels, ground truth where the dataset has it, "
        "propagated labels."
    )
    return {
        "json": json.dumps({"rows": rows, "frames": max(int(r["length"]) for r in rows)}),
        "caption": caption,
    }


def compile_section(folder: Path) -> dict[str, Any] | None:
    doc_path = folder / "compile.json"
    if not doc_path.is_file():
        return None
    doc = json.loads(doc_path.read_text())
    k = doc.get("chunk_horizon", {})
    text = (
        f"{doc.get('source_episodes')} episodes ({doc.get('frames_in'):,} frames) became {doc.get('replicas')} "
        f"replicas ({doc.get('frames_out'):,} frames) with RBD factors "
        + ", ".join(f"{lab} {doc['factors'][lab]}" for lab in LABELS if lab in doc.get("factors", {}))
        + f"; mean speed-up {doc.get('mean_speedup', 0):.2f}×. Recommended chunk horizon K' = {k.get('recommended')} "
        f"(median of the per-frame K' that keeps the original horizon K = {doc.get('chunk_size')}'s joint-space "
        "displacement, Eq. 4)."
    )
    figure = None
    replicas = folder / "replicas.parquet"
    if replicas.is_file():
        figure = _compile_figure(replicas, k.get("recommended"))
    return {
        "text": text,
        "figure": figure,
        "command": _train_command(folder, doc),
        "mean_speedup": doc.get("mean_speedup"),
        "recommended": k.get("recommended"),
        "doc": doc,
    }


def _train_command(folder: Path, doc: Mapping[str, Any]) -> str:
    """The ``lerobot-train`` command ``espada run`` printed for this compile output ("" without a dataset)."""
    from flows.lerobot_commands import train_commands
    from flows.video_backend import video_backend_here

    if not doc.get("dataset_written") or not (folder / "meta" / "info.json").is_file():
        return ""
    from flows.lerobot_commands import NO_POLICY

    return train_commands(folder, video_backend_here()).get("act", NO_POLICY)


def per_episode_speedup(replicas: Path) -> dict[int, float]:
    """Source episode -> its length over the mean length of its replicas."""
    t = pq.read_table(replicas, columns=["replica_episode", "source_episode", "source_frame"]).to_pydict()
    src = np.asarray(t["source_episode"])
    rep = np.asarray(t["replica_episode"])
    frame = np.asarray(t["source_frame"])
    out = {}
    for ep in np.unique(src):
        m = src == ep
        length = int(frame[m].max()) + 1
        out[int(ep)] = length / (m.sum() / len(np.unique(rep[m])))
    return out


def _compile_figure(replicas: Path, recommended: int | None) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speed = np.asarray(list(per_episode_speedup(replicas).values()))
    k = (
        pq.read_table(replicas, columns=["chunk_horizon"])
        .column("chunk_horizon")
        .to_numpy(zero_copy_only=False)
    )
    k = np.asarray([v for v in k if v is not None and np.isfinite(v)], dtype=float)
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 2.8))
    a.hist(speed, bins=min(30, max(5, len(speed))), color="#9ecae1", edgecolor="#3182bd")
    a.axvline(float(np.mean(speed)), color="#e6550d", linewidth=1.5, label=f"mean {np.mean(speed):.2f}×")
    a.set_xlabel("speed-up per episode (length / mean replica length)")
    a.set_ylabel("episodes")
    a.legend(fontsize=8)
    if k.size:
        b.hist(k, bins=30, color="#c7e9c0", edgecolor="#31a354")
        if recommended is not None:
            b.axvline(recommended, color="#e6550d", linewidth=1.5, label=f"recommended K' = {recommended}")
            b.legend(fontsize=8)
    b.set_xlabel("K' per compiled frame")
    b.set_ylabel("frames")
    fig.tight_layout()
    return _png(fig)


def lineage_rows(final: Path, data: Path | None) -> list[dict[str, Any]]:
    out = []
    for node in lineage(final):
        m = node.manifest
        path = node.path
        if data is not None:
            with contextlib.suppress(ValueError):
                path = Path(node.path).resolve().relative_to(Path(data).resolve())
        if m is None:
            out.append(
                {
                    "stage": "raw",
                    "path": str(path),
                    "sha": (node.sha256 or "?")[:12],
                    "code": "",
                    "time": "",
                    "params": "",
                }
            )
            continue
        params = json.dumps(m.params, indent=1, sort_keys=True, default=str) if m.params else ""
        short = ", ".join(list(m.params)[:4]) + ("…" if len(m.params) > 4 else "")
        run = node.run or {}
        when = (
            time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(run["finished"])) + f" ({run['seconds']:.1f} s)"
            if run
            else "computed elsewhere (no run record here)"
        )
        out.append(
            {
                "stage": m.stage,
                "path": str(path),
                "sha": m.sha256[:12],
                "code": f"{(run.get('git_commit') or '?')[:10]} / {m.code[:10]}",
                "time": when,
                "params": params,
                "params_short": short or "params",
            }
        )
    return out


def _summary(record: Mapping[str, Any], comp: dict[str, Any] | None) -> str:
    stages = record["stages"]
    ran = [s["stage"] for s in stages if s["state"] == "Completed"]
    cached = [s["stage"] for s in stages if s["state"] == "Cached"]
    skipped = [s["stage"] for s in stages if s["state"] == "Skipped"]
    timing = record.get("timing") or {}
    total = timing.get("total", record["finished"] - record["started"])
    body = record["finished"] - record["started"]
    name = Path(str(record.get("dataset"))).name
    if comp is not None:
        d = comp["doc"]
        what = (
            f"This run turned {name} ({d.get('source_episodes')} episodes, {d.get('frames_in'):,} frames) into an "
            f"accelerated dataset of {d.get('replicas')} replicas ({d.get('frames_out'):,} frames): mean speed-up "
            f"{d.get('mean_speedup', 0):.2f}×, train with chunk horizon K' = {comp['recommended']}."
        )
    else:
        what = f"This run processed {name}; the compile stage did not run."
    cost = (
        f" It took {total:.1f} s: stages {body:.1f} s"
        + (
            f", Prefect start-up {timing['prefect_startup']:.1f} s"
            if timing.get("prefect_startup") is not None
            else (", no Prefect server (nothing to run)" if "prefect_startup" in timing else "")
        )
        + f". {len(ran)} stage(s) ran ({', '.join(ran) or 'none'}), {len(cached)} came from the cache"
        + (f" ({', '.join(cached)})" if cached else "")
        + (f", {len(skipped)} skipped ({', '.join(skipped)})" if skipped else "")
        + "."
    )
    return what + cost


def render_report(record_path: Path, out: Path, max_episodes: int = 4) -> Path:
    """Write the HTML page of the run recorded at ``record_path`` to ``out``; return ``out``."""
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    from tasks.contract import check_overlap

    record = read_record(record_path, ("stages",))
    stages = {s["stage"]: s for s in record["stages"]}
    # the page is written beside the data, never into the dataset or a stage's output
    dataset = record.get("dataset")
    check_overlap(
        Path(out),
        {"dataset": Path(dataset) if dataset else None}
        | {s["stage"]: Path(s["out_dir"]) for s in record["stages"] if s.get("out_dir")},
    )

    read_record(record_path)  # the rest of the page needs a whole run record

    def folder(name: str) -> Path | None:
        s = stages.get(name)
        return Path(s["out_dir"]) if s and s.get("out_dir") and Path(s["out_dir"]).exists() else None

    prop, seed, comp_dir = folder("propagate"), folder("seed_labels"), folder("compile")
    comp = compile_section(comp_dir) if comp_dir else None
    phases = Path(str(record.get("dataset"))) / "sim" / "phases.parquet"
    timelines = timeline_rows(prop, seed, max_episodes, phases) if prop is not None else None
    final = Path(record["final"]) if record.get("final") else None
    cards = []
    if comp is not None:
        d = comp["doc"]
        cards += [
            {"name": "mean speed-up", "value": f"{d.get('mean_speedup', 0):.2f}×"},
            {"name": "chunk horizon K'", "value": comp["recommended"]},
            {"name": "frames in → out", "value": f"{d.get('frames_in'):,} → {d.get('frames_out'):,}"},
        ]
    timing = record.get("timing") or {}
    cards.append(
        {
            "name": "seconds in all",
            "value": f"{timing.get('total', record['finished'] - record['started']):.1f}",
        }
    )
    cards.append(
        {
            "name": "stages ran / cached",
            "value": f"{sum(s['state'] == 'Completed' for s in record['stages'])} / "
            f"{sum(s['state'] == 'Cached' for s in record['stages'])}",
        }
    )
    env = Environment(loader=FileSystemLoader(str(TEMPLATES)), autoescape=select_autoescape(["html"]))
    page = env.get_template("report.html").render(
        run={
            "id8": record["run_id"][:8],
            "record": record.get("record", str(record_path)),
            "started_text": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(record["started"])),
            "final": record.get("final"),
        },
        summary=_summary(record, comp),
        cards=cards,
        stages=stage_rows(record),
        cost_note=_cost_note(record),
        timelines=timelines,
        timeline_js=TIMELINE_JS.read_text(),
        compile=comp,
        lineage=lineage_rows(final, record.get("data")) if final is not None and final.exists() else None,
    )
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from tasks.atomic import atomic_path

    with atomic_path(out) as tmp:
        tmp.write_text(page)
    return out


def _cost_note(record: Mapping[str, Any]) -> str:
    timing = record.get("timing") or {}
    parts: Sequence[tuple[str, str]] = (
        ("python start and imports", "process_to_command"),
        ("Prefect start-up", "prefect_startup"),
        ("shutdown", "flow_shutdown"),
    )
    known = [f"{name} {timing[key]:.1f} s" for name, key in parts if timing.get(key) is not None]
    return ("Outside the stages: " + ", ".join(known) + ".") if known else ""
