"""What one `espada evaluate` cell costs, where the time goes, and what the faster training loop buys.

    .venv/bin/python benchmarks/policy_cost.py [--task transfer_cube] [--steps 200] [--rollouts 4]
        [--block 10] [--out benchmarks/results/policy_cost]

On one freshly generated 50-episode sample (seed 0) every condition's training data is prepared as the
matrix does (``original``, ``uniform2x``, ``espada``, ``espada-truth``, ``entropy`` from a proxy ACT
trained for ``--steps``). Then, per condition, ACT trains ``--steps`` steps three ways:

- ``reference``: the loop before this change (torch's dropout, per-parameter AdamW, float32);
- ``fast fp32``: 16-bit dropout masks from 64-bit random words, fused AdamW;
- ``fast bf16``: the same with the forward pass under bf16 autocast (what the matrix runs).

The three train side by side in one process, alternating blocks of ``--block`` steps, so that a change in
the machine's load (other jobs) falls on all three alike. Reported per condition: seconds per step and
the split sample / forward / backward / optimizer, the ratio reference / fast, the final loss of each (mean of the last 20 steps, same seed), and a
control row training the *original* data at the espada chunk horizon, which shows that the per-step cost
follows the chunk horizon K, not the data. Rollouts: per control step, policy inference against the
environment (MuJoCo at 10 substeps), and the policy's cost through lerobot's ``select_action`` on every
step (before) against the chunk queue of ``TrainedPolicy.act`` (after), on the same seeds. Times are on whatever machine runs it; compare ratios.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WARMUP = 3
CONDITIONS = ("original", "uniform2x", "espada", "espada-truth", "entropy")
VARIANTS = {
    "reference": {"fast": False, "precision": "fp32"},
    "fast fp32": {"fast": True, "precision": "fp32"},
    "fast bf16": {"fast": True, "precision": "bf16"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="transfer_cube", choices=["transfer_cube", "insertion"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--block", type=int, default=10, help="Steps per alternating block.")
    ap.add_argument("--rollouts", type=int, default=4)
    ap.add_argument("--work", type=Path, default=Path("data/bench/policy_cost"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/policy_cost"))
    args = ap.parse_args()

    import numpy as np
    import torch

    from tasks.evaluate.policy import prepare_condition, save_trained
    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import PolicySpec, Trainer, load_training_data, train_policy
    from tasks.params import Params

    torch.set_num_threads(1)
    p = Params()
    ev = p.evaluate
    work = args.work / args.task
    dataset = work / "sample"
    t = time.perf_counter()
    from tasks.evaluate.matrix import make_sample

    make_sample(
        dataset,
        p.model_copy(
            update={"sample": p.sample.model_copy(update={"task": args.task, "episodes": args.episodes})}
        ),
    )
    sample_s = time.perf_counter() - t

    prepared: dict[str, Any] = {}
    for cond in CONDITIONS:
        proxy = work / "proxy_original.pt"
        if cond == "entropy" and not proxy.is_file():
            raw = load_training_data(dataset)
            proxy_act = train_policy(raw, PolicySpec("act", ev.chunk_size, ev.chunk_size), ev, args.steps, 0)
            save_trained(proxy, proxy_act)
        prepared[cond] = prepare_condition(cond, dataset, work, p, proxy_file=proxy)
        print(f"prepared {cond}: K' = {prepared[cond].horizon} in {prepared[cond].seconds:.1f} s", flush=True)

    runs: list[tuple[str, int, str]] = [(c, prepared[c].horizon, c) for c in CONDITIONS]
    runs.append(("original", prepared["espada"].horizon, "original at espada's K (control)"))
    rows: list[dict[str, Any]] = []
    for cond, horizon, label in runs:
        data = load_training_data(prepared[cond].train_root)
        spec = PolicySpec("act", horizon, horizon)
        trainers = {v: Trainer(data, spec, ev, **kw) for v, kw in VARIANTS.items()}  # type: ignore[arg-type]
        start = {}
        for v, tr in trainers.items():  # warm-up steps, not timed
            tr.run(WARMUP)
            start[v] = tr.seconds
        done = 0
        while done < args.steps:  # short alternating blocks: every variant sees the same machine load
            n = min(args.block, args.steps - done)
            for tr in trainers.values():
                tr.run(n)
            done += n
        row: dict[str, Any] = {"condition": label, "K": horizon, "frames": data.frames}
        for v, tr in trainers.items():
            trained = tr.finish()
            row[v] = {
                "s_per_step": (tr.seconds - start[v]) / args.steps,
                "phases": dict(trained.timing),
                "final_loss": float(np.mean(trained.losses[-20:])),
            }
        bf16 = trainers["fast bf16"].finish()
        row["speedup_fast_fp32"] = row["reference"]["s_per_step"] / row["fast fp32"]["s_per_step"]
        row["speedup_fast_bf16"] = row["reference"]["s_per_step"] / row["fast bf16"]["s_per_step"]
        if label == cond:  # rollouts of the bf16 policy (barely trained: mostly full length), both ways
            env = make_env(args.task, ev.max_steps)
            rs, old = [], []
            with torch.no_grad():
                for i in range(args.rollouts):
                    rs.append(rollout(env, bf16.act, bf16.reset, ev.eval_seed + i))
                    old.append(
                        rollout(env, functools.partial(legacy_act, bf16), bf16.reset, ev.eval_seed + i)
                    )
            env.close()
            steps = sum(r.length for r in rs)
            old_steps = sum(r.length for r in old)
            row["rollout"] = {
                "rollouts": len(rs),
                "control_steps": steps,
                "s_per_rollout": sum(r.seconds for r in rs) / len(rs),
                "ms_per_step_env": 1000 * sum(r.seconds - r.policy_seconds for r in rs) / steps,
                "ms_per_step_policy": 1000 * sum(r.policy_seconds for r in rs) / steps,
                "ms_per_step_policy_select_action": 1000 * sum(r.policy_seconds for r in old) / old_steps,
            }
        rows.append(row)
        print(
            f"{label}: K={horizon} ref {row['reference']['s_per_step'] * 1000:.0f} ms/step, "
            f"fast bf16 {row['fast bf16']['s_per_step'] * 1000:.0f} ms/step "
            f"({row['speedup_fast_bf16']:.2f}x)",
            flush=True,
        )
    report = {
        "task": args.task,
        "steps": args.steps,
        "block": args.block,
        "batch_size": ev.batch_size,
        "torch_threads": torch.get_num_threads(),
        "load_average": os.getloadavg(),
        "sample_seconds": sample_s,
        "prepare_seconds": {c: prepared[c].seconds for c in CONDITIONS},
        "entropy_label_seconds": (prepared["entropy"].entropy or {}).get("seconds"),
        "rows": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "cost.json").write_text(json.dumps(report, indent=2))
    (args.out / "cost.md").write_text(markdown(report))
    print(markdown(report))


def legacy_act(trained: Any, obs: dict[str, Any]) -> Any:
    """The rollout step before the chunk queue: lerobot's ``select_action`` on every control step."""
    import numpy as np
    import torch

    from tasks.evaluate.policy_train import ENV_STATE, STATE

    batch = {
        STATE: torch.from_numpy(trained.norm(STATE, obs["state"].astype(np.float32)))[None],
        ENV_STATE: torch.from_numpy(trained.norm(ENV_STATE, obs["env_state"].astype(np.float32)))[None],
    }
    a = trained.policy.select_action(batch)[0].cpu().numpy()
    return trained.norm.unnormalize_action(a).astype(np.float64)


def markdown(rep: dict[str, Any]) -> str:
    ms = lambda x: f"{1000 * x:.0f}"  # noqa: E731
    base = next(r for r in rep["rows"] if r["condition"] == "espada")["fast bf16"]["s_per_step"]
    lines = [
        f"# Cost of one evaluation cell ({rep['task']}, {rep['steps']} training steps per variant in alternating "
        f"blocks of {rep['block']}, "
        f"batch {rep['batch_size']}, {rep['torch_threads']} torch thread; load average at the end "
        f"{rep['load_average'][0]:.1f})",
        "",
        "| condition | K | ms/step reference | ms/step fast fp32 | ms/step fast bf16 | speed-up fp32 / bf16 "
        "| vs espada (bf16) | bf16 split sample / fwd / bwd / opt (ms) | final loss ref / bf16 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rep["rows"]:
        ph = r["fast bf16"]["phases"]
        lines.append(
            f"| {r['condition']} | {r['K']} | {ms(r['reference']['s_per_step'])} | "
            f"{ms(r['fast fp32']['s_per_step'])} | {ms(r['fast bf16']['s_per_step'])} | "
            f"{r['speedup_fast_fp32']:.2f}x / {r['speedup_fast_bf16']:.2f}x | "
            f"{r['fast bf16']['s_per_step'] / base:.2f}x | "
            f"{' / '.join(f'{1000 * ph[k]:.1f}' for k in ('sample', 'forward', 'backward', 'optimizer'))} | "
            f"{r['reference']['final_loss']:.3f} / {r['fast bf16']['final_loss']:.3f} |"
        )
    lines += [
        "",
        "| condition | rollouts | control steps | s per rollout | env ms/step (physics) | policy ms/step "
        "| policy ms/step via select_action (before) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rep["rows"]:
        ro = r.get("rollout")
        if ro:
            lines.append(
                f"| {r['condition']} | {ro['rollouts']} | {ro['control_steps']} | {ro['s_per_rollout']:.2f} | "
                f"{ro['ms_per_step_env']:.2f} | {ro['ms_per_step_policy']:.2f} | "
                f"{ro['ms_per_step_policy_select_action']:.2f} |"
            )
    prep = ", ".join(f"{c} {s:.1f} s" for c, s in rep["prepare_seconds"].items())
    lines += [
        "",
        f"Sample generation {rep['sample_seconds']:.1f} s (0 when reused); preparing each condition's data "
        f"(labels, compile): {prep}; of entropy's, the proxy's action entropy took "
        f"{rep['entropy_label_seconds']} s.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
