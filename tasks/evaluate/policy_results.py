"""What ``espada evaluate policy`` writes once every condition is done: its tables, report and record.

write_results(out_dir, "transfer_cube", results, dataset, params, started)  # -> evaluation.json
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

from tasks.atomic import atomic_path, write_text
from tasks.code import closure_files, files_sha256
from tasks.evaluate.policy_metrics import summarise
from tasks.hashing import tree_sha256
from tasks.params import EvaluateParams, Params

STAGE = "evaluate_policy"


TRAIN_COLUMNS = (
    "chunk_size",
    "n_action_steps",
    "train_episodes",
    "train_frames",
    "train_steps",
    "train_seconds",
    "final_loss",
)
"""What each results row carries from its policy's training record."""


def write_results(
    out_dir: Path, task: str, results: list[dict[str, Any]], dataset: Path, params: Params, started: float
) -> dict[str, Any]:
    ev = params.evaluate
    records = [r for res in results for r in res["records"]]
    trains = [t for res in results for t in res["trains"]]
    rows = summarise(records)
    tinfo = {(t["policy"], t["condition"]): t for t in trains}
    for row in rows:
        t = tinfo[(row["policy"], row["condition"])]
        row.update({k: t[k] for k in TRAIN_COLUMNS})
    cols = [
        "policy",
        "condition",
        "rollouts",
        "successes",
        "success_rate",
        "mean_length",
        "speedup",
        "throughput",
        *TRAIN_COLUMNS,
    ]
    _write_csv(out_dir / "results.csv", rows, cols)
    _write_csv(out_dir / "rollouts.csv", records, list(records[0]))
    _write_csv(
        out_dir / "train.csv",
        [
            {"policy": t["policy"], "condition": t["condition"], "step": i + 1, "loss": v}
            for t in trains
            for i, v in enumerate(t["losses"])
        ],
        ["policy", "condition", "step", "loss"],
    )
    compiles = {res["condition"]: res.get("compile") for res in results}
    entropy_json = out_dir / "labels" / "entropy" / "entropy.json"
    ent = json.loads(entropy_json.read_text()) if entropy_json.is_file() else None
    write_text(out_dir / "results.md", results_markdown(task, rows, compiles, ev, ent))
    from tasks.evaluate.policy_plot import plot_results

    plot_results(rows, out_dir / "results.png", title=f"{task}: {ev.profile} profile, {ev.rollouts} rollouts")
    inputs = [{"name": "dataset:sample", "path": str(dataset), "sha256": tree_sha256(dataset)}]
    seen = {str(dataset)}
    for res in results:
        for name, pth in res["inputs"]:
            if pth not in seen and Path(pth).exists():
                inputs.append({"name": name, "path": str(pth), "sha256": tree_sha256(Path(pth))})
                seen.add(pth)
    files = [out_dir / f for f in ("results.csv", "results.md", "results.png", "rollouts.csv", "train.csv")]
    files += sorted((out_dir / "policies").glob("*.pt"))
    metrics = {
        f"{r['policy']}/{r['condition']}": {
            k: _num(r[k]) for k in ("success_rate", "mean_length", "speedup", "throughput")
        }
        for r in rows
    }
    import lerobot

    doc = {
        "stage": STAGE,
        "params": {
            "task": task,
            "evaluate": ev.model_dump(mode="json"),
            "compile": params.compile.model_dump(mode="json"),
        },
        "code": files_sha256(closure_files(__name__)),
        "inputs": inputs,
        "outputs": [{"path": f.relative_to(out_dir).as_posix(), "sha256": tree_sha256(f)} for f in files],
        "backend": {
            "lerobot": getattr(lerobot, "__version__", "0.4.4"),
            "torch_threads": 1,
            "seconds": {res["condition"]: res["seconds"] for res in results},
        },
        "metrics": metrics,
        "started": started,
        "finished": time.time(),
    }
    write_text(out_dir / "evaluation.json", json.dumps(doc, indent=2, sort_keys=True) + "\n")
    return doc


def _num(x: Any) -> Any:
    return None if isinstance(x, float) and math.isnan(x) else x


def _write_csv(path: Path, rows: list[dict[str, Any]], cols: list[str]) -> None:
    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        w = csv.DictWriter(fh, cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(
                {k: ("" if isinstance(r.get(k), float) and math.isnan(r[k]) else r.get(k)) for k in cols}
            )


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def results_markdown(
    task: str,
    rows: list[dict[str, Any]],
    compiles: dict[str, Any],
    ev: EvaluateParams,
    entropy: dict[str, Any] | None,
) -> str:
    lines = [
        f"# Policy evaluation: {task} ({ev.profile} profile)",
        "",
        f"{ev.rollouts} rollouts per condition (env seeds {ev.eval_seed}..{ev.eval_seed + ev.rollouts - 1}, the "
        f"same for every condition), at most {ev.max_steps} control steps at the dataset rate (50 Hz); "
        f"{ev.steps} training steps per policy, batch {ev.batch_size}, lr {ev.lr:g}, seed {ev.seed}.",
        "",
        "| policy | condition | success | mean len (succ.) | speed-up | throughput | K' (chunk) | n_action_steps "
        "| train frames | final loss |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['condition']} | {_fmt(r['success_rate'], '.2f')} ({int(r['successes'])}/"
            f"{int(r['rollouts'])}) | {_fmt(r['mean_length'], '.1f')} | {_fmt(r['speedup'], '.2f')}{'' if math.isnan(r['speedup']) else 'x'} | "
            f"{_fmt(r['throughput'], '.2f')} | {r['chunk_size']} | {r['n_action_steps']} | {r['train_frames']} | "
            f"{_fmt(r['final_loss'], '.3f')} |"
        )
    lines += [
        "",
        "Metrics: success = rollouts reaching gym-aloha's maximum reward (4) within the step limit; mean len = "
        "mean steps to success over successful rollouts; speed-up = mean len(original) / mean len(condition) "
        "of the same policy; throughput = success x speed-up (success rate x normalised speed).",
        "",
        "## Chunk horizons (geometric consistency)",
        "",
        f"`original` uses K = {ev.chunk_size}. `uniform2x` uses K/2 (a uniform 2x halves the steps over the "
        "same path). `espada` and `entropy` use the recommended K' of their compile (Eq. 4 per compiled frame "
        "on the joint-space state, median over frames). Every ACT executes n_action_steps = its chunk size, "
        "no temporal ensembling.",
        "",
        "| condition | factors | replicas | frames in -> out | mean speed-up of data | recommended K' |",
        "|---|---|---|---|---|---|",
    ]
    for cond, c in compiles.items():
        if not c:
            continue
        f = ", ".join(f"{k} {v}" for k, v in sorted(c["factors"].items()))
        lines.append(
            f"| {cond} | {f} | {c['replicas']} | {c['frames_in']} -> {c['frames_out']} | "
            f"{c['mean_speedup']:.2f}x | {c['chunk_horizon']['recommended']} |"
        )
    if entropy:
        lines += [
            "",
            f"Entropy baseline labels: precision fraction {entropy['precision_fraction']:.3f} over "
            f"{entropy['frames']} frames ({entropy['episodes']} episodes), {ev.entropy_samples} prior "
            f"samples x {ev.entropy_pool} pooled chunk starts per frame, KDE bandwidth "
            f"{ev.entropy_bandwidth:g}, HDBSCAN min_cluster_size {ev.min_cluster_size}.",
        ]
    lines += [
        "",
        "## Environment",
        "",
        "gym-aloha 0.1.5 joint-space env (`gym_aloha/AlohaTransferCube-v0` / `AlohaInsertion-v0`, obs_type "
        "`pixels_agent_pos`). Its observation has no environment state (obs_type `state` is not implemented), "
        "so the state policy reads the object poses from the physics (`task.get_env_state`, qpos[16:]), the "
        "same quantity the sample stage records; the CPU profile renders nothing.",
        "",
    ]
    return "\n".join(lines)
