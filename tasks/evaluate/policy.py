"""``espada evaluate policy``: train one lerobot policy per condition and compare them in gym-aloha.

    from tasks.evaluate.policy import evaluate_policy
    man = evaluate_policy("transfer_cube", ["original", "uniform2x", "entropy", "espada"],
                          Path("data/eval/tc"), params.evaluate, params)

or ``espada evaluate policy --task transfer_cube --conditions original,uniform2x,entropy,espada
--out data/eval/tc [--profile cpu|gpu] [--rollouts N] [--steps S] [--dataset DIR]``.

Conditions (all trained for the same number of steps, same seed, same architecture):

* ``original``: the raw sample, chunk horizon ``K`` (``evaluate.chunk_size``).
* ``uniform2x``: the compile stage with factor 2 on every frame; ``K' = K / 2`` (geometric
  consistency for a uniform 2x: half the steps cover the same path).
* ``entropy``: DemoSpeedup's labels (:mod:`tasks.evaluate.entropy_labels`) from the ``original`` policy
  as proxy, compiled with ESPADA's factors (``compile.factors``); ``K'`` = that compile's recommended
  horizon (Eq. 4, median over compiled frames).
* ``espada``: this pipeline: relations (``world``) -> seed labels (rules, seed episode) -> propagate ->
  compile with ``compile.factors``; ``K'`` = the compile's recommended horizon.
* ``espada-truth``: the same compile from the simulator's ground-truth phases (``sim/phases.parquet``):
  what ``espada`` would reach with perfect labels, which separates label error from the method.

Every policy executes ``n_action_steps = chunk_size`` actions per inference (ACT's default, no temporal
ensembling) at the dataset's control rate (50 Hz), so a compiled data set's policy moves faster in
wall-clock time and its episodes are shorter in steps.

Profiles: ``cpu`` trains a reduced-width ACT on state (``observation.state`` + the object poses
``observation.environment_state``); ``gpu`` trains the paper's image-based ACT and Diffusion Policy on
the ``top`` camera (the sample is rendered; DP keeps its horizon 16 and scales ``n_action_steps`` 8 by
``K'/K``).

Outputs in ``out_dir``: ``results.csv``, ``results.md``, ``results.png``, ``rollouts.csv`` (one row per
rollout), ``train.csv`` (loss curves), the intermediate folders (``sample/`` unless ``--dataset``,
``labels/<condition>/``, ``compiled/<condition>/``, ``policies/<policy>_<condition>.pt``) and
``evaluation.json`` whose inputs are the data sets and labels each policy was trained on.

Conditions train in ``workers`` processes (one torch thread each: on two shared cores two one-thread
trainings finish sooner than one two-thread training); ``entropy`` starts once ``original`` is trained.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from tasks.atomic import atomic_path
from tasks.code import closure_files, files_sha256
from tasks.contract import OutputError, check_overlap, run_stage
from tasks.errors import InputError, MissingInputError
from tasks.evaluate.policy_metrics import BASELINE, summarise
from tasks.execution import execution
from tasks.hashing import tree_sha256
from tasks.params import CompileParams, EvaluateParams, Params, SampleParams

log = logging.getLogger(__name__)

STAGE = "evaluate_policy"
CONDITIONS = ("original", "uniform2x", "entropy", "espada", "espada-truth")
POLICIES = {"cpu": ("act",), "gpu": ("act", "diffusion")}
DP_HORIZON, DP_ACTION_STEPS = 16, 8


@dataclass(frozen=True)
class Job:
    """One condition's work in a worker process: labels, compiled data, training and rollouts."""

    condition: str
    task: str
    dataset: str
    out_dir: str
    params: dict[str, Any]
    """``Params`` as JSON (frozen pydantic models travel to workers as plain data)."""
    rollouts: int


def _params(job: Job) -> Params:
    return Params.model_validate(job.params)


def _setup_worker() -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")


# -- labels and compiled data per condition ---------------------------------------------------------
def espada_labels(dataset: Path, out: Path, p: Params) -> Path:
    """relations (world) -> seed labels (rules) -> propagate; returns the propagate folder (each stage
    through the contract: up to date outputs are reused)."""
    rel, seed, prop = out / "relations", out / "seed_labels", out / "propagate"
    world = p.model_copy(update={"relations": p.relations.model_copy(update={"source": "world"})})
    with execution(workers=1, progress=False):
        run_stage("relations", {"dataset": dataset}, world, rel)
        run_stage("seed_labels", {"dataset": dataset, "relations": rel}, p, seed)
        run_stage("propagate", {"dataset": dataset, "seed_labels": seed}, p, prop)
    return prop


def compile_condition(
    dataset: Path, labels: Path, out: Path, compile_params: CompileParams
) -> dict[str, Any]:
    params = Params(compile=compile_params)
    with execution(workers=1, progress=False):
        run_stage("compile", {"dataset": dataset, "labels": labels}, params, out)
    return dict(json.loads((out / "compile.json").read_text()))


def _compile_params(p: Params, ev: EvaluateParams, factors: dict[str, int]) -> CompileParams:
    return p.compile.model_copy(
        update={
            "factors": factors,
            "chunk_size": ev.chunk_size,
            "video": ev.profile == "gpu",
            "write_dataset": True,
        }
    )


def policy_specs(ev: EvaluateParams, horizon: int) -> list[Any]:
    """Per policy of the profile, the spec for a condition whose ACT chunk horizon is ``horizon``."""
    from tasks.evaluate.policy_train import PolicySpec

    image = ev.profile == "gpu"
    specs = [PolicySpec("act", horizon, horizon, image)]
    if ev.profile == "gpu":
        steps = max(1, min(DP_HORIZON, round(DP_ACTION_STEPS * horizon / ev.chunk_size)))
        specs.append(PolicySpec("diffusion", DP_HORIZON, steps, image))
    return specs


@dataclass
class Prepared:
    """A condition's training data: where it is, its chunk horizon and what it was made from."""

    condition: str
    train_root: Path
    horizon: int
    compile: dict[str, Any] | None
    inputs: list[tuple[str, Path]]
    seconds: float
    entropy: dict[str, Any] | None = None


def truth_labels(dataset: Path) -> Path:
    """The simulator's ground-truth phases of a sample (``espada sample aloha`` writes them)."""
    phases = Path(dataset) / "sim" / "phases.parquet"
    if not phases.is_file():
        raise MissingInputError(
            f"{phases}: condition 'espada-truth' compiles from the simulator's ground-truth phases; "
            "this dataset has none (use a sample made by `espada sample aloha`)"
        )
    return phases


def prepare_condition(
    cond: str,
    dataset: Path,
    work: Path,
    p: Params,
    *,
    labels: Path | None = None,
    proxy_file: Path | None = None,
    factors: dict[str, int] | None = None,
    name: str | None = None,
) -> Prepared:
    """Labels and compiled data of one condition under ``work`` (``labels/``, ``compiled/<name>``).

    ``labels``: an existing espada propagate output (else it is computed under ``work/labels/espada``);
    ``proxy_file``: the trained ``original`` ACT (``entropy`` only); ``factors``: RBD factors for
    ``espada`` / ``espada-truth`` / ``entropy`` (default ``compile.factors``); ``name``: the compiled
    folder's name (default the condition).
    """
    from tasks.evaluate.entropy_labels import action_entropy, write_entropy_labels
    from tasks.evaluate.policy_train import load_training_data

    ev = p.evaluate
    t0 = time.perf_counter()
    gpu = ev.profile == "gpu"
    cams = ("observation.images.top",) if gpu else ()
    size: tuple[int, int] | None = (ev.image_size[0], ev.image_size[1]) if gpu else None
    factors = {str(k): int(v) for k, v in (factors or p.compile.factors).items()}
    compiled = work / "compiled" / (name or cond)
    if cond not in CONDITIONS:
        raise InputError(f"condition {cond!r}: expected one of {CONDITIONS}")
    if cond == "original":
        return Prepared(
            cond, dataset, ev.chunk_size, None, [("dataset:original", dataset)], time.perf_counter() - t0
        )
    if cond == "uniform2x":
        labels = labels or espada_labels(dataset, work / "labels" / "espada", p)  # any cover will do
        summary = compile_condition(
            dataset, labels, compiled, _compile_params(p, ev, {"precision": 2, "casual": 2})
        )
        horizon = max(1, ev.chunk_size // 2)
        return Prepared(
            cond, compiled, horizon, summary, [(f"dataset:{cond}", compiled)], time.perf_counter() - t0
        )
    entropy_stats = None
    if cond in ("espada", "espada-truth"):
        if cond == "espada":
            labels = labels or espada_labels(dataset, work / "labels" / "espada", p)
        else:
            labels = truth_labels(dataset)
        inputs = [(f"labels:{cond}", labels)]
    else:  # entropy
        if proxy_file is None or not Path(proxy_file).is_file():
            raise MissingInputError(
                f"{proxy_file}: the entropy baseline needs the trained original ACT first"
            )
        labels = work / "labels" / cond
        if not (labels / "frame_labels.parquet").is_file():
            raw = load_training_data(dataset, cams, size)
            proxy = load_trained(Path(proxy_file), raw, ev)
            te = time.perf_counter()
            ent = action_entropy(proxy, raw, ev.entropy_samples, ev.entropy_pool, ev.entropy_bandwidth)
            entropy_stats = write_entropy_labels(ent, labels, ev.min_cluster_size)
            entropy_stats["seconds"] = round(time.perf_counter() - te, 1)
            (labels / "entropy.json").write_text(json.dumps(entropy_stats, indent=2))
        else:
            entropy_stats = json.loads((labels / "entropy.json").read_text())
        inputs = [(f"labels:{cond}", labels), ("proxy:act_original", Path(proxy_file))]
    summary = compile_condition(dataset, labels, compiled, _compile_params(p, ev, factors))
    horizon = summary["chunk_horizon"]["recommended"] or ev.chunk_size
    inputs.append((f"dataset:{cond}", compiled))
    return Prepared(cond, compiled, int(horizon), summary, inputs, time.perf_counter() - t0, entropy_stats)


def run_condition(job: Job) -> dict[str, Any]:
    """Labels -> compiled data -> train every policy of the profile -> rollouts; returns plain records."""
    import torch

    from tasks.evaluate.execution_options import executor
    from tasks.evaluate.policy_rollout import make_env, rollout
    from tasks.evaluate.policy_train import load_training_data, train_policy

    p = _params(job)
    ev = p.evaluate
    out, dataset = Path(job.out_dir), Path(job.dataset)
    cond = job.condition
    t0 = time.perf_counter()
    gpu = ev.profile == "gpu"
    cams = ("observation.images.top",) if gpu else ()
    size: tuple[int, int] | None = (ev.image_size[0], ev.image_size[1]) if gpu else None
    prep = prepare_condition(cond, dataset, out, p, proxy_file=out / "policies" / f"act_{BASELINE}.pt")
    train_root, horizon = prep.train_root, prep.horizon
    info: dict[str, Any] = {"condition": cond, "inputs": list(prep.inputs)}
    if prep.compile is not None:
        info["compile"] = prep.compile
    info["prepare_seconds"] = round(time.perf_counter() - t0, 1)

    data = load_training_data(train_root, cams, size)
    env = make_env(job.task, ev.max_steps, size)
    records, trains = [], []
    for spec in policy_specs(ev, int(horizon)):
        trained = train_policy(data, spec, ev, name=f"{spec.kind}/{cond}", log_every=max(1, ev.steps // 10))
        save_trained(out / "policies" / f"{spec.kind}_{cond}.pt", trained)
        trains.append(
            {
                "policy": spec.kind,
                "condition": cond,
                "chunk_size": spec.chunk_size,
                "n_action_steps": spec.n_action_steps,
                "train_frames": data.frames,
                "train_episodes": len(data.action),
                "train_steps": trained.steps,
                "train_seconds": round(trained.seconds, 1),
                "final_loss": float(np.mean(trained.losses[-max(1, len(trained.losses) // 20) :])),
                "losses": trained.losses,
            }
        )
        act, reset = executor(trained, data, ev)
        with torch.no_grad():
            for i in range(job.rollouts):
                r = rollout(env, act, reset, ev.eval_seed + i)
                records.append(
                    {
                        "policy": spec.kind,
                        "condition": cond,
                        "rollout": i,
                        "seed": r.seed,
                        "success": r.success,
                        "length": r.length,
                        "max_reward": r.max_reward,
                        "seconds": round(r.seconds, 3),
                    }
                )
        rate = np.mean([r["success"] for r in records if r["policy"] == spec.kind])
        log.info("%s/%s: success %.2f over %d rollouts", spec.kind, cond, rate, job.rollouts)
    env.close()
    info.update(
        records=records,
        trains=trains,
        seconds=round(time.perf_counter() - t0, 1),
        inputs=[(n, str(pth)) for n, pth in info["inputs"]],
    )
    return info


def save_trained(path: Path, trained: Any) -> None:
    import torch

    with atomic_path(path) as tmp:
        torch.save(
            {
                "state_dict": trained.policy.state_dict(),
                "spec": trained.spec.__dict__,
                "shift": trained.norm.shift,
                "scale": trained.norm.scale,
                "steps": trained.steps,
            },
            tmp,
        )


def load_trained(path: Path, data: Any, ev: EvaluateParams) -> Any:
    """Rebuild a policy saved by :func:`save_trained` (the architecture comes from ``ev`` and ``spec``)."""
    import torch

    from tasks.evaluate.policy_train import DEVICE, Normalizer, PolicySpec, TrainedPolicy, build_policy

    blob = torch.load(path, weights_only=False, map_location=DEVICE)
    spec = PolicySpec(**blob["spec"])
    policy = build_policy(data, spec, ev.model_copy(update={"pretrained_backbone": False}))
    policy.load_state_dict(blob["state_dict"])
    policy.to(DEVICE).eval()
    return TrainedPolicy(policy, Normalizer(blob["shift"], blob["scale"]), spec, [], 0.0, int(blob["steps"]))


# -- the whole comparison ---------------------------------------------------------------------------
WRITES = frozenset(
    {"sample", "labels", "compiled", "policies", "evaluation.json", "train.csv", "rollouts.csv"}
    | {f"results.{ext}" for ext in ("csv", "md", "png")}
)
"""What ``evaluate_policy`` writes at the top of its ``--out`` (and nothing else)."""


def check_evaluation_out(out_dir: Path, dataset: Path | None) -> None:
    """``--out`` must not overlap ``--dataset``, and a non-empty ``--out`` must hold only what an earlier
    (possibly interrupted) ``espada evaluate policy`` wrote there: nothing else is ever overwritten."""
    check_overlap(out_dir, {"dataset": dataset})
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder; refusing to replace it")
    foreign = sorted(p.name for p in out.iterdir() if p.name not in WRITES) if out.is_dir() else []
    if foreign:
        raise OutputError(
            f"--out {out}: holds {', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}, which "
            "espada evaluate policy did not write; refusing to write there. Choose a new or empty folder"
        )


def evaluate_policy(
    task: str,
    conditions: list[str],
    out_dir: Path,
    params: Params,
    dataset: Path | None = None,
    workers: int = 2,
    episodes: int | None = None,
) -> dict[str, Any]:
    """Run the comparison (see the module doc); returns the manifest written to ``out_dir``."""
    started = time.time()
    out_dir = Path(out_dir)
    ev = params.evaluate
    bad = [c for c in conditions if c not in CONDITIONS]
    if bad or not conditions:
        raise InputError(f"--conditions {','.join(conditions)}: expected a subset of {','.join(CONDITIONS)}")
    if "entropy" in conditions and BASELINE not in conditions:
        raise InputError("--conditions: 'entropy' needs 'original' (its proxy policy is the original ACT)")
    check_evaluation_out(out_dir, dataset)
    out_dir.mkdir(parents=True, exist_ok=True)
    if dataset is None:
        dataset = out_dir / "sample"
        sp = params.sample.model_copy(
            update={
                "task": task,
                "render": "top" if ev.profile == "gpu" else "none",
                **({"episodes": episodes} if episodes else {}),
                **({"image_height": 480, "image_width": 640} if ev.profile == "gpu" else {}),
            }
        )
        SampleParams.model_validate(sp.model_dump())
        with execution(workers=workers, progress=False):
            run_stage("sample", {}, params.model_copy(update={"sample": sp}), dataset)
    dataset = Path(dataset)
    pjson = params.model_dump(mode="json")
    jobs = {c: Job(c, task, str(dataset), str(out_dir), pjson, ev.rollouts) for c in conditions}
    # original first (entropy waits for it), then the cheapest-to-prepare conditions.
    order = [c for c in ("original", "espada", "espada-truth", "uniform2x", "entropy") if c in conditions]
    results: dict[str, dict[str, Any]] = {}
    if workers <= 1:
        _setup_worker()
        for c in order:
            results[c] = run_condition(jobs[c])
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_setup_worker) as pool:
            running: dict[Future[dict[str, Any]], str] = {}
            todo = list(order)
            while todo or running:
                for c in list(todo):
                    if len(running) >= workers:
                        break
                    if c == "entropy" and BASELINE not in results:
                        continue
                    running[pool.submit(run_condition, jobs[c])] = c
                    todo.remove(c)
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    finished = running.pop(f)
                    results[finished] = f.result()
                    log.info("condition %s done in %.0f s", finished, results[finished]["seconds"])
    return write_results(out_dir, task, [results[c] for c in conditions], dataset, params, started)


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
        row.update(
            {
                k: t[k]
                for k in (
                    "chunk_size",
                    "n_action_steps",
                    "train_episodes",
                    "train_frames",
                    "train_steps",
                    "train_seconds",
                    "final_loss",
                )
            }
        )
    cols = [
        "policy",
        "condition",
        "rollouts",
        "successes",
        "success_rate",
        "mean_length",
        "speedup",
        "throughput",
        "chunk_size",
        "n_action_steps",
        "train_episodes",
        "train_frames",
        "train_steps",
        "train_seconds",
        "final_loss",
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
    (out_dir / "results.md").write_text(results_markdown(task, rows, compiles, ev, ent))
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
    (out_dir / "evaluation.json").write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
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


def _write_rows_json(path: Path, rows: list[dict[str, Any]]) -> None:  # pragma: no cover - debugging aid
    path.write_text(json.dumps([{k: _num(v) for k, v in r.items()} for r in rows], indent=2))
