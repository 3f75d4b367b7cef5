"""``matrix.md``: the evaluation matrix's summary (:func:`tasks.evaluate.matrix_stats.summarise_matrix`)
as markdown tables, every number with its n and interval.

    text = markdown(doc, spec, params)
"""

from __future__ import annotations

import math
from typing import Any

from tasks.evaluate.matrix_cells import TABLE_ORDER, Parts, as_parts, full_command
from tasks.params import Params


def fmt(x: Any, spec: str = ".2f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec)


def ci(s: dict[str, Any], key: str, spec: str = ".2f", pct: bool = False) -> str:
    v, lo, hi = s.get(key), s.get(f"{key}_lo"), s.get(f"{key}_hi")
    if pct:
        return f"{fmt(100 * v, '.1f') if v is not None else '-'} [{fmt(100 * lo, '.1f') if lo is not None else '-'}, {fmt(100 * hi, '.1f') if hi is not None else '-'}]"
    return f"{fmt(v, spec)} [{fmt(lo, spec)}, {fmt(hi, spec)}]"


# -- Markdown --------------------------------------------------------------------------------------------
def markdown(doc: dict[str, Any], spec: Parts, p: Params) -> str:
    parts = as_parts(spec)
    spec = parts[0]  # the SHARED settings
    ev = p.evaluate
    steps = spec.steps or ev.steps
    lines = [
        "# Policy evaluation matrix",
        "",
        f"State ACT (dim {ev.dim_model}, {ev.n_encoder_layers} encoder / {ev.n_decoder_layers} decoder layers, CVAE 4 "
        f"layers), {steps} training steps, batch {ev.batch_size}, {spec.precision}; {spec.episodes} scripted episodes "
        f"per data seed (a fresh sample per seed); {spec.rollouts} rollouts per cell from environment seeds "
        f"{ev.eval_seed} + {spec.seed_stride} x seed + i, the same for every condition of a seed, at most "
        f"{spec.max_steps or ev.max_steps} control steps at 50 Hz (success = gym-aloha's maximum reward). Intervals are 95 %: "
        "Wilson for success, paired stratified bootstrap (2,000 draws) for the rest; n is given with every number.",
        "",
    ]
    for task, t in doc["tasks"].items():
        lines += [f"## {task}", ""]
        if not t["conditions"]:
            lines += ["No finished cells.", ""]
            continue
        lines += [
            "| condition | seeds | success % [95 % CI] (k/n) | vs original, points [CI] (pairs) | mean length of "
            "successes [CI] (n) | speed-up [CI] | throughput [CI] | K' | label acc. |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for s in t["conditions"]:
            vs = s.get("vs_original")
            vs_txt = (
                f"{fmt(100 * vs['diff'], '+.1f')} [{fmt(100 * vs['diff_lo'], '+.1f')}, {fmt(100 * vs['diff_hi'], '+.1f')}] ({vs['pairs']})"
                if vs
                else "-"
            )
            lines.append(
                f"| {s['condition']} | {len(s['seeds'])} | {ci(s, 'success_rate', pct=True)} ({s['successes']}/{s['rollouts']}) | "
                f"{vs_txt} | {ci(s, 'mean_length', '.1f')} ({s['mean_length_n']}) | {ci(s, 'speedup')} | "
                f"{ci(s, 'throughput')} | {', '.join(map(str, s['K']))} | {fmt(s['label_accuracy'], '.3f')} |"
            )
        lines += ["", "Per data seed, paired on the same environment seeds:", ""]
        lines += [
            "| seed | condition | success (k/n) | vs original, points [CI] | discordant b / c | McNemar p | speed-up [CI] |",
            "|---|---|---|---|---|---|---|",
        ]
        for d in sorted(
            t["per_seed"],
            key=lambda d: (
                d["seeds"][0],
                TABLE_ORDER.index(d["condition"]) if d["condition"] in TABLE_ORDER else 99,
            ),
        ):
            lines.append(
                f"| {d['seeds'][0]} | {d['condition']} | {fmt(d['success_rate'])} ({d['successes']}/{d['rollouts']}) | "
                f"{fmt(100 * d['diff'], '+.1f')} [{fmt(100 * d['diff_lo'], '+.1f')}, {fmt(100 * d['diff_hi'], '+.1f')}] | "
                f"{d['b']} / {d['c']} | {fmt(d['p_mcnemar'], '.3f')} | {ci(d, 'speedup')} |"
            )
        gap = t.get("truth_gap")
        if gap and gap["pairs"]:
            lines += [
                "",
                f"espada - espada-truth (label error alone): {fmt(100 * gap['diff'], '+.1f')} points "
                f"[{fmt(100 * gap['diff_lo'], '+.1f')}, {fmt(100 * gap['diff_hi'], '+.1f')}] over {gap['pairs']} paired "
                f"rollouts (seeds {', '.join(map(str, gap['seeds']))}), McNemar p = {fmt(gap['p_mcnemar'], '.3f')}.",
            ]
        tg = t.get("targets") or {}
        if tg:
            lines += ["", f"Targets: {_targets_text(tg)}."]
        for name, vt in (t.get("variant_targets") or {}).items():
            lines += ["", f"Targets of variant {name} (in place of espada): {_targets_text(vt)}."]
        vs_rows = [s for s in t["conditions"] if s.get("variant")]
        if vs_rows:
            lines += ["", "Variants: " + "; ".join(
                f"`{s['variant']}`" + (" (re-rolls its base's policy, not retrained)" if s["execution_only"] else "")
                for s in vs_rows
            ) + "."]  # fmt: skip
        lines += [""]
    for fr in doc["frontiers"]:
        lines += [
            f"## Frontier: espada labels, factor pairs ({fr['task']})",
            "",
            "| precision / casual | paper | seeds | success % [CI] (k/n) | vs original, points [CI] | speed-up [CI] | "
            "throughput [CI] | K' | data speed-up |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for f in fr["pairs"]:
            if not f["seeds"]:
                lines.append(
                    f"| {f['precision']} / {f['casual']} | {'yes' if f['paper'] else ''} | 0 of {len(f['planned_seeds'])} | not run | | | | | |"
                )
                continue
            vs = f.get("vs_original")
            lines.append(
                f"| {f['precision']} / {f['casual']} | {'yes' if f['paper'] else ''} | {len(f['seeds'])} of {len(f['planned_seeds'])} | "
                f"{ci(f, 'success_rate', pct=True)} ({f['successes']}/{f['rollouts']}) | "
                f"{(fmt(100 * vs['diff'], '+.1f') + ' [' + fmt(100 * vs['diff_lo'], '+.1f') + ', ' + fmt(100 * vs['diff_hi'], '+.1f') + ']') if vs else '-'} | "
                f"{ci(f, 'speedup')} | {ci(f, 'throughput')} | {', '.join(map(str, f['K']))} | {fmt(f['data_speedup'])}x |"
            )
        rec = fr.get("recommended")
        lines += [
            "",
            (
                f"Recommended for {fr['task']} (rule: {rec['rule']}): precision {rec['precision']}, casual {rec['casual']} "
                f"(throughput {rec['throughput']:.2f}, speed-up {rec['speedup']:.2f}x, success {100 * rec['success_rate']:.1f} %)."
                + (
                    f" Targets at this pair: {_targets_text(fr['targets_at_recommended'])}."
                    if fr.get("targets_at_recommended")
                    else ""
                )
                if rec
                else f"No recommendation for {fr['task']}: "
                + (
                    "every factor pair loses more than 5 points of success against original."
                    if any(f.get("vs_original") for f in fr["pairs"])
                    else "no factor pair has finished cells with a paired original yet."
                )
            ),
            "",
        ]
    lines += cost_lines(doc)
    lines += [
        "## Cells",
        "",
        "| cell | state | success | K' | seconds | CPU seconds | s/step | s/rollout |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in doc["cells"]:
        if c["state"] == "done":
            lines.append(
                f"| {c['task']}/seed{c['seed']}/{c['name']} | done | {c['successes']}/{c['rollouts']} | {c['K']} | "
                f"{c['seconds']:.0f} | {c['cpu_seconds']:.0f} | {c['seconds_per_step']:.3f} | {c['seconds_per_rollout']:.2f} |"
            )
        else:
            why = f" ({c['reason']})" if c.get("reason") else ""
            lines.append(f"| {c['task']}/seed{c['seed']}/{c['name']} | {c['state']}{why} | | | | | | |")
    n_done = sum(c["state"] == "done" for c in doc["cells"])
    lines += [
        "",
        f"{n_done} of {len(doc['cells'])} cells finished; CPU time of the finished cells: {doc['cpu_hours']:.2f} h.",
        "",
        "The whole matrix (resumable: finished cells are not trained again)"
        + (":" if len(parts) == 1 else f", in {len(parts)} parts:"),
        "",
        *(f"    {full_command(part)}" for part in parts),
        "",
        "Each cell on its own (and what it needs): the `command` column of `cells.csv`.",
        "",
    ]
    return "\n".join(lines)


def _targets_text(tg: dict[str, Any]) -> str:
    return "; ".join(
        f"{k.replace('_', ' ')}: {fmt(v, '.3f') if isinstance(v, float) else v}" for k, v in tg.items()
    )


def cost_lines(doc: dict[str, Any]) -> list[str]:
    lines = [
        "## Cost per cell (means over finished cells)",
        "",
        "| task | condition | K' | train s/step | split sample / fwd / bwd / opt (ms) | s/rollout | env ms/step "
        "| policy ms/step | CPU h (all seeds) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for task, t in doc["tasks"].items():
        for s in t["conditions"]:
            sp = s["step_split"]
            lines.append(
                f"| {task} | {s['condition']} | {', '.join(map(str, s['K']))} | {fmt(s['seconds_per_step'], '.3f')} | "
                f"{' / '.join(fmt(1000 * sp[k], '.1f') for k in ('sample', 'forward', 'backward', 'optimizer'))} | "
                f"{fmt(s['seconds_per_rollout'])} | {fmt(s['env_ms_per_step'])} | {fmt(s['policy_ms_per_step'])} | {fmt(s['cpu_hours'])} |"
            )
    return [*lines, ""]
