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

import logging
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from tasks.contract import OutputError, check_overlap, run_stage
from tasks.errors import InputError
from tasks.evaluate.conditions import (  # noqa: F401  (re-exported for callers of this module)
    CONDITIONS,
    POLICIES,
    Prepared,
    compile_condition,
    espada_labels,
    load_trained,
    policy_specs,
    prepare_condition,
    save_trained,
    truth_labels,
)
from tasks.evaluate.policy_metrics import BASELINE
from tasks.evaluate.policy_results import STAGE, results_markdown, write_results  # noqa: F401
from tasks.execution import execution
from tasks.params import Params, SampleParams

log = logging.getLogger(__name__)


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
