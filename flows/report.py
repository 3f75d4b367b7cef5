"""``espada report``: one self-contained HTML page per pipeline run.

From a run record (``DATA/.runs/*.json``, written by every ``espada run``) and the stage folders it
names: stage timings, cache hits and Prefect overhead; per-episode label timelines (propagated labels,
gripper-forced frames, the seed episode's own labels) with the ``r_t`` gripper–object distances under
them, as PNGs embedded in the page; the compile stage's compression figures (``compile.json``); and the
lineage table of the final artefact. Nothing is fetched from outside the file.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from flows.lineage import lineage
from tasks.errors import MissingInputError
from tasks.schemas import LABELS

COLOURS = {"casual": "#9ecae1", "precision": "#e6550d"}
CSS = """
body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:14px}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
th{background:#f3f3f3}.Cached{color:#31a354}.Completed{color:#3182bd}.Skipped{color:#999}
code{font-size:12px}.mono{font-family:monospace;font-size:12px}img{max-width:100%}
"""


def latest_run(data: Path) -> Path:
    runs = sorted((Path(data) / ".runs").glob("*.json"))
    if not runs:
        raise MissingInputError(f"{Path(data) / '.runs'}: no run records; run `espada run` first")
    return runs[-1]


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _esc(v: Any) -> str:
    return html.escape(str(v))


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], raw: Sequence[int] = ()) -> str:
    out = ["<table><tr>", *(f"<th>{_esc(h)}</th>" for h in header), "</tr>"]
    for row in rows:
        out.append(
            "<tr>" + "".join(f"<td>{c if i in raw else _esc(c)}</td>" for i, c in enumerate(row)) + "</tr>"
        )
    out.append("</table>")
    return "".join(out)


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def stage_section(record: Mapping[str, Any]) -> str:
    rows = []
    for s in record["stages"]:
        tasks = ", ".join(f"{t['name']}: {t['state']}" for t in s.get("tasks", []))
        rows.append(
            [
                s["stage"],
                f"<span class='{s['state']}'>{s['state']}</span>",
                _fmt(s.get("seconds")),
                _fmt(s.get("stage_seconds")),
                _fmt(s.get("overhead")),
                ", ".join(f"{k}: {v}" for k, v in (s.get("rows") or {}).items()),
                s.get("reason") or tasks,
            ]
        )
    hits = sum(s["state"] == "Cached" for s in record["stages"])
    ran = sum(s["state"] == "Completed" for s in record["stages"])
    startup = record["started"] - record.get("process_started", record["started"])
    head = (
        f"<p>{ran} stage(s) ran, {hits} cache hit(s), "
        f"{sum(s['state'] == 'Skipped' for s in record['stages'])} skipped; flow body "
        f"{record['finished'] - record['started']:.2f} s after {startup:.2f} s of start-up "
        "(imports and Prefect's API).</p>"
    )
    return head + _table(
        ["stage", "state", "wall s", "in stage s", "overhead s", "rows", "tasks / reason"], rows, raw=(1,)
    )


def _episode_frames(table: Any, ep: int) -> Any:
    return table.filter(pc.equal(table.column("episode_index"), ep))


def timeline_figure(
    frame_labels: Path, relations: Path | None, seed_segments: Path | None, episodes: Sequence[int]
) -> str:
    """Per episode: the label strip (forced frames hatched) above ``r_t`` for every gripper–object pair."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    labels = pq.read_table(frame_labels)
    rel = pq.read_table(relations) if relations is not None and relations.is_file() else None
    seeds = pq.read_table(seed_segments) if seed_segments is not None and seed_segments.is_file() else None
    n = len(episodes)
    fig, axes = plt.subplots(
        2 * n, 1, figsize=(11, 2.2 * n), squeeze=False, gridspec_kw={"height_ratios": [1, 2] * n}
    )
    for k, ep in enumerate(episodes):
        ax_l, ax_r = axes[2 * k, 0], axes[2 * k + 1, 0]
        t = _episode_frames(labels, ep)
        frames = t.column("frame_index").to_numpy()
        lab = np.array(t.column("label").to_pylist())
        forced = t.column("forced").to_numpy(zero_copy_only=False)
        for name in LABELS:
            m = lab == name
            ax_l.bar(frames[m], np.ones(m.sum()), width=1.0, color=COLOURS[name], linewidth=0)
        if forced.any():
            ax_l.bar(frames[forced], np.full(forced.sum(), 0.35), width=1.0, color="black", linewidth=0)
        if seeds is not None:
            s = _episode_frames(seeds, ep)
            for a, b, name in zip(
                s.column("start").to_pylist(),
                s.column("end").to_pylist(),
                s.column("label").to_pylist(),
                strict=True,
            ):
                ax_l.plot([a, b], [1.15, 1.15], color=COLOURS[name], linewidth=6, solid_capstyle="butt")
        ax_l.set_ylim(0, 1.3)
        ax_l.set_yticks([])
        ax_l.set_xticks([])
        ax_l.set_ylabel(f"ep {ep}", rotation=0, ha="right", va="center")
        ax_l.set_xlim(0, max(int(frames.max()) + 1 if frames.size else 1, 1))
        if rel is not None:
            r = _episode_frames(rel, ep)
            r = r.filter(r.column("selected"))
            pairs = sorted(
                set(zip(r.column("gripper").to_pylist(), r.column("object").to_pylist(), strict=True))
            )
            for g, o in pairs:
                m = pc.and_(pc.equal(r.column("gripper"), g), pc.equal(r.column("object"), o))
                rr = r.filter(m)
                d = rr.column("distance").to_numpy(zero_copy_only=False).astype(float)
                ax_r.plot(rr.column("frame_index").to_numpy(), d, linewidth=1, label=f"r_t({g}, {o})")
            if pairs:
                ax_r.legend(fontsize=7, loc="upper right")
        else:
            ax_r.text(
                0.5, 0.5, "no relations (skipped stage)", ha="center", va="center", transform=ax_r.transAxes
            )
        ax_r.set_xlim(ax_l.get_xlim())
        ax_r.set_ylabel("r_t")
    axes[-1, 0].set_xlabel("frame")
    handles = [Patch(color=COLOURS[n], label=n) for n in LABELS] + [
        Patch(color="black", label="gripper-forced")
    ]
    fig.legend(handles=handles, loc="upper center", ncol=3, fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    return _png(fig)


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out += _flatten(v, key + ".")
        elif isinstance(v, list) and len(v) > 12:
            out.append((key, f"[{len(v)} values]"))
        else:
            out.append((key, v))
    return out


def compression_section(compile_json: Path) -> str:
    if not compile_json.is_file():
        return "<p>No compile.json (the compile stage did not run).</p>"
    doc = json.loads(compile_json.read_text())
    return _table(["figure", "value"], _flatten(doc))


def lineage_section(final: Path) -> str:
    rows = []
    for node in lineage(final):
        m = node.manifest
        if m is None:
            rows.append(["raw", _esc(node.path), (node.sha256 or "?")[:12], "", "", "", ""])
            continue
        params = json.dumps(m.params, sort_keys=True)
        inputs = "<br>".join(f"{_esc(i.name)}: {i.sha256[:12]}" for i in m.inputs)
        backend = _esc(json.dumps(m.backend, sort_keys=True)[:300])
        rows.append(
            [
                m.stage,
                _esc(node.path),
                m.sha256[:12],
                f"{((node.run or {}).get('git_commit') or '?')[:10]} / {m.code[:12]}",
                f"<span class='mono'>{_esc(params[:400])}</span>",
                f"<span class='mono'>{backend}</span>",
                inputs + (f"<br>{node.run['seconds']:.2f} s" if node.run else ""),
            ]
        )
    return _table(
        ["stage", "folder", "output sha256", "git / code sha256", "params", "backend", "inputs, time"],
        rows,
        raw=(1, 4, 5, 6),
    )


def render_report(record_path: Path, out: Path, max_episodes: int = 4) -> Path:
    """Write the HTML page of the run recorded at ``record_path`` to ``out``; return ``out``."""
    record = json.loads(Path(record_path).read_text())
    stages = {s["stage"]: s for s in record["stages"]}

    def folder(name: str) -> Path | None:
        s = stages.get(name)
        return Path(s["out_dir"]) if s and s.get("out_dir") else None

    parts = [
        f"<html><head><meta charset='utf-8'><title>ESPADA run {_esc(record['run_id'][:8])}</title>"
        f"<style>{CSS}</style></head><body>",
        f"<h1>ESPADA pipeline run <code>{_esc(record['run_id'])}</code></h1>",
        f"<p>dataset <code>{_esc(record['dataset'])}</code>, data folder <code>{_esc(record['data'])}</code>, "
        f"params <code>{_esc(record.get('params'))}</code>, {record.get('shards')} shard(s); "
        f"DVC: {_esc(record.get('dvc'))}</p>",
        "<h2>Stages</h2>",
        stage_section(record),
    ]
    prop = folder("propagate")
    if prop is not None and (prop / "frame_labels.parquet").is_file():
        eps = sorted(
            set(
                pq.read_table(prop / "frame_labels.parquet", columns=["episode_index"])
                .column("episode_index")
                .to_pylist()
            )
        )[:max_episodes]
        rel = folder("relations")
        seed = folder("seed_labels")
        img = timeline_figure(
            prop / "frame_labels.parquet",
            rel / "relations.parquet" if rel else None,
            seed / "segments.parquet" if seed else None,
            eps,
        )
        parts += [
            "<h2>Labels and r_t</h2>",
            "<p>Per episode: propagated labels (forced frames in black, seed labels as the top line), "
            "and the gripper–object distances r_t on the selected camera.</p>",
            f"<img src='{img}'>",
        ]
    comp = folder("compile")
    parts += ["<h2>Compression</h2>", compression_section(comp / "compile.json") if comp else "<p>-</p>"]
    final = Path(record["final"]) if record.get("final") else None
    if final is not None and final.exists():
        parts += ["<h2>Lineage</h2>", lineage_section(final)]
    parts.append("</body></html>")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts))
    return out
