"""The five conditions of a policy evaluation: each one's labels, compiled training data and policy.

    prep = prepare_condition("espada", dataset, work, params, factors={"precision": 2, "casual": 4})
    prep.train_root, prep.horizon          # what to train on, with which chunk horizon K'

Conditions (all trained for the same number of steps, same seed, same architecture) are described in
:mod:`tasks.evaluate.policy`; :func:`save_trained` / :func:`load_trained` keep a trained policy.
Used by ``espada evaluate policy`` and by the evaluation matrix (:mod:`tasks.evaluate.matrix`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tasks.atomic import atomic_path, write_json
from tasks.contract import run_stage
from tasks.errors import InputError, MissingInputError
from tasks.execution import execution
from tasks.params import CompileParams, EvaluateParams, Params

CONDITIONS = ("original", "uniform2x", "entropy", "espada", "espada-truth")
POLICIES = {"cpu": ("act",), "gpu": ("act", "diffusion")}
DP_HORIZON, DP_ACTION_STEPS = 16, 8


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
            write_json(labels / "entropy.json", entropy_stats)  # deterministic: no seconds in it
            entropy_stats["seconds"] = round(time.perf_counter() - te, 1)
        else:
            entropy_stats = json.loads((labels / "entropy.json").read_text())
        inputs = [(f"labels:{cond}", labels), ("proxy:act_original", Path(proxy_file))]
    summary = compile_condition(dataset, labels, compiled, _compile_params(p, ev, factors))
    horizon = summary["chunk_horizon"]["recommended"] or ev.chunk_size
    inputs.append((f"dataset:{cond}", compiled))
    return Prepared(cond, compiled, int(horizon), summary, inputs, time.perf_counter() - t0, entropy_stats)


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
