"""``espada evaluate policy``: metric arithmetic, the entropy baseline's labelling, policy code paths and a
smoke run of the whole command (tiny sample, tiny policy, a few training steps, 2 rollouts)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from tasks.evaluate.entropy_labels import (
    CASUAL,
    PRECISION,
    kde_entropy,
    label_entropy,
    pooled_entropy,
    sample_prior_chunks,
    write_entropy_labels,
)
from tasks.evaluate.policy_metrics import condition_metrics, speedup, summarise, throughput
from tasks.evaluate.policy_train import PolicySpec, TrainingData, train_policy
from tasks.params import EvaluateParams
from tasks.schemas import read_table
from tests.factories import TINY_EVALUATE as TINY


# -- metrics ----------------------------------------------------------------------------------------
def test_condition_metrics_by_hand() -> None:
    m = condition_metrics([True, False, True, True], [300, 400, 280, 320])
    assert m == {"rollouts": 4.0, "successes": 3.0, "success_rate": 0.75, "mean_length": 300.0}
    none = condition_metrics([False, False], [400, 400])
    assert none["success_rate"] == 0.0 and math.isnan(none["mean_length"])
    with pytest.raises(ValueError, match="2 success flags but 1 lengths"):
        condition_metrics([True, False], [3])


def test_speedup_and_throughput_by_hand() -> None:
    assert speedup(300.0, 120.0) == pytest.approx(2.5)
    assert math.isnan(speedup(math.nan, 120.0)) and math.isnan(speedup(300.0, math.nan))
    assert throughput(0.8, 2.5) == pytest.approx(2.0)
    assert throughput(0.0, math.nan) == 0.0
    assert math.isnan(throughput(0.5, math.nan, has_baseline=False))


def test_summarise_by_hand() -> None:
    rows = []
    for cond, succ, lens in (
        ("original", [1, 1, 0, 1], [300, 310, 400, 290]),  # 0.75, mean 300
        ("espada", [1, 1, 1, 0], [150, 100, 125, 400]),  # 0.75, mean 125 -> 2.4x, throughput 1.8
        ("uniform2x", [0, 0, 0, 0], [400] * 4),  # never succeeds -> throughput 0, no speed-up
    ):
        rows += [
            {"policy": "act", "condition": cond, "success": bool(s), "length": n}
            for s, n in zip(succ, lens, strict=True)
        ]
    out = {r["condition"]: r for r in summarise(rows)}
    assert list(out) == ["original", "espada", "uniform2x"]
    assert out["original"]["speedup"] == 1.0 and out["original"]["throughput"] == 0.75
    assert out["espada"]["mean_length"] == 125.0
    assert out["espada"]["speedup"] == pytest.approx(2.4)
    assert out["espada"]["throughput"] == pytest.approx(1.8)
    assert out["uniform2x"]["throughput"] == 0.0 and math.isnan(out["uniform2x"]["speedup"])


def test_summarise_without_a_successful_original() -> None:
    rows = [
        {"policy": "act", "condition": "original", "success": False, "length": 400},
        {"policy": "act", "condition": "espada", "success": True, "length": 100},
    ]
    out = {r["condition"]: r for r in summarise(rows)}
    assert math.isnan(out["espada"]["speedup"]) and math.isnan(out["espada"]["throughput"])


# -- the entropy baseline ---------------------------------------------------------------------------
def test_kde_entropy_grows_with_spread() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal((50, 14))
    tight, wide = kde_entropy(0.1 * x), kde_entropy(3.0 * x)
    assert wide > tight
    # n identical points: p(x_i) = N(0; 0, I) exactly.
    assert kde_entropy(np.zeros((5, 2))) == pytest.approx(math.log(2 * math.pi))


def _curve(levels: list[tuple[int, float]], noise: float = 0.05, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([np.full(n, v) for n, v in levels]) + noise * rng.standard_normal(
        sum(n for n, _ in levels)
    )


def test_label_entropy_marks_the_low_entropy_plateau_precision() -> None:
    h = _curve([(120, 3.0), (60, 0.5), (120, 3.0)])
    codes = label_entropy(h, min_cluster_size=5)
    assert codes.dtype == np.int8 and codes.shape == h.shape
    assert (codes[130:170] == PRECISION).all()
    assert (codes[:110] == CASUAL).all() and (codes[190:] == CASUAL).all()


def test_label_entropy_two_dips_and_flat_and_short_curves() -> None:
    h = _curve([(80, 2.0), (40, 0.2), (80, 2.0), (40, 0.2), (60, 2.0)], seed=1)
    codes = label_entropy(h)
    assert (codes[85:115] == PRECISION).all() and (codes[205:235] == PRECISION).all()
    assert (codes[:70] == CASUAL).all()
    # No structure in a constant curve: z-scores are all 0, nothing is below the mean.
    assert (label_entropy(np.ones(100)) == CASUAL).all()
    assert (label_entropy(np.array([0.0, 1.0, 2.0])) == CASUAL).all()


def test_write_entropy_labels_is_a_compile_input(tmp_path: Path) -> None:
    ent = [_curve([(50, 3.0), (30, 0.5), (50, 3.0)]), _curve([(40, 0.3), (60, 3.0)], seed=2)]
    stats = write_entropy_labels(ent, tmp_path, min_cluster_size=5)
    table = read_table(tmp_path / "frame_labels.parquet", "frame_labels")
    assert table.num_rows == 230 and stats["frames"] == 230
    assert 0.0 < stats["precision_fraction"] < 1.0
    from tasks.compile.labels import load_frame_codes

    codes, _, schema = load_frame_codes(tmp_path, {0: 130, 1: 100})
    assert schema == "frame_labels" and (codes[0][60:75] == PRECISION).all()
    from tasks.evaluate.segments import evaluate_segments

    report = evaluate_segments(tmp_path / "segments.parquet", tmp_path / "segments.parquet")
    assert report["overall"]["frame_accuracy"] == 1.0
    z = pq.read_table(tmp_path / "entropy.parquet").column("z_entropy").to_numpy()
    assert abs(z[:130].mean()) < 1e-9


# -- policy code paths ------------------------------------------------------------------------------
def _fake_data(episodes: int = 2, length: int = 40, images: tuple[int, int] | None = None) -> TrainingData:
    rng = np.random.default_rng(0)
    d = TrainingData(
        Path("fake"),
        50.0,
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal((length, 7)).astype(np.float32) for _ in range(episodes)],
        [rng.standard_normal((length, 14)).astype(np.float32) for _ in range(episodes)],
    )
    if images:
        d.images = [rng.integers(0, 255, (length, *images, 3), dtype=np.uint8) for _ in range(episodes)]
    return d


def test_prior_sampling_gives_distinct_chunks_and_pooled_entropy() -> None:
    ev = EvaluateParams(**TINY)
    data = _fake_data()
    trained = train_policy(data, PolicySpec("act", 8, 8), ev, steps=2, log_every=0)
    chunks = sample_prior_chunks(trained, data.state[0], data.env_state[0], samples=4, batch_frames=16)
    assert chunks.shape == (40, 4, 8, 14)
    assert chunks[:, 1:].std() > 0 and not np.allclose(chunks[:, 0], chunks[:, 1])
    h = pooled_entropy(chunks, pool=3, bandwidth=1.0)
    assert h.shape == (40,) and np.isfinite(h).all()
    # The hook is removed afterwards: inference is deterministic again (zero latent).
    import torch

    from tasks.evaluate.policy_train import ENV_STATE, STATE

    b = {STATE: torch.zeros(2, 14), ENV_STATE: torch.zeros(2, 7)}
    with torch.no_grad():
        assert torch.allclose(trained.policy.model(b)[0][0], trained.policy.model(b)[0][1])


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_gpu_profile_image_policies_train_and_act_tiny(kind: str) -> None:
    """The ``gpu`` profile's code path (top-camera ACT / DP) at toy sizes, CPU-only."""
    from tasks.evaluate.policy import policy_specs

    ev = EvaluateParams(**{**TINY, "profile": "gpu", "pretrained_backbone": False, "image_size": (32, 32)})
    specs = {s.kind: s for s in policy_specs(ev, horizon=4)}
    assert specs["act"].chunk_size == 4 and specs["diffusion"].n_action_steps == 4  # 8 * 4/8
    spec = specs[kind]
    data = _fake_data(images=(32, 32))
    trained = train_policy(data, spec, ev, steps=2, log_every=0)
    assert len(trained.losses) == 2 and all(np.isfinite(trained.losses))
    trained.reset()
    obs = {"state": data.state[0][0], "env_state": data.env_state[0][0], "top": data.images[0][0]}
    a = trained.act(obs)
    assert a.shape == (14,) and np.isfinite(a).all()
    if kind == "act":  # the entropy baseline's proxy in this profile is the image ACT
        chunks = sample_prior_chunks(
            trained, data.state[0][:5], data.env_state[0][:5], 3, images=data.images[0][:5]
        )
        assert chunks.shape == (5, 3, 4, 14) and chunks.std(axis=1).max() > 0


def test_env_reads_state_and_object_pose_without_rendering() -> None:
    from tasks.evaluate.policy_rollout import make_env, rollout

    env = make_env("transfer_cube", max_steps=5)
    obs, _ = env.reset(seed=3)
    assert (
        set(obs) == {"state", "env_state"} and obs["state"].shape == (14,) and obs["env_state"].shape == (7,)
    )
    from gym_aloha.utils import sample_box_pose

    np.testing.assert_allclose(obs["env_state"][:3], sample_box_pose(3)[:3], atol=1e-6)
    hold = obs["state"].copy()
    r = rollout(env, lambda o: hold, lambda: None, seed=3)
    assert r.length == 5 and not r.success
    img = make_env("insertion", max_steps=2, image_size=(24, 32))
    obs, _ = img.reset(seed=0)
    assert obs["top"].shape == (24, 32, 3) and obs["env_state"].shape == (14,)


# -- the whole command ------------------------------------------------------------------------------
@pytest.mark.slow
def test_evaluate_policy_command_smoke(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"evaluate": TINY}))
    out = tmp_path / "eval"
    res = CliRunner().invoke(
        app,
        [
            "evaluate",
            "policy",
            "--task",
            "transfer_cube",
            "--conditions",
            "original,uniform2x,entropy,espada",
            "--profile",
            "cpu",
            "--rollouts",
            "2",
            "--steps",
            "3",
            "--episodes",
            "2",
            "--out",
            str(out),
            "--params",
            str(params),
        ],
    )
    assert res.exit_code == 0, res.output
    with (out / "results.csv").open() as fh:
        rows = {r["condition"]: r for r in csv.DictReader(fh)}
    assert list(rows) == ["original", "uniform2x", "entropy", "espada"]
    assert all(r["rollouts"] == "2.0" and r["train_steps"] == "3" for r in rows.values())
    assert rows["original"]["chunk_size"] == "8" and rows["uniform2x"]["chunk_size"] == "4"
    compiled = json.loads((out / "compiled" / "espada" / "compile.json").read_text())
    assert rows["espada"]["chunk_size"] == str(compiled["chunk_horizon"]["recommended"])
    with (out / "rollouts.csv").open() as fh:
        seeds = {(r["condition"], r["seed"]) for r in csv.DictReader(fh)}
    assert seeds == {(c, str(100_000 + i)) for c in rows for i in range(2)}
    assert (out / "results.png").stat().st_size > 1000
    assert "| act | espada |" in (out / "results.md").read_text()
    man = json.loads((out / "evaluation.json").read_text())
    names = {i["name"] for i in man["inputs"]}
    assert {
        "dataset:sample",
        "dataset:uniform2x",
        "dataset:espada",
        "labels:espada",
        "labels:entropy",
        "dataset:entropy",
        "proxy:act_original",
    } <= names
    assert (out / "labels" / "entropy" / "frame_labels.parquet").is_file()


def test_evaluate_policy_rejects_bad_conditions(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from flows.cli import app

    res = CliRunner().invoke(
        app, ["evaluate", "policy", "--conditions", "entropy,espada", "--out", str(tmp_path)]
    )
    assert res.exit_code == 2 and "needs 'original'" in res.output
    res = CliRunner().invoke(
        app, ["evaluate", "policy", "--conditions", "original,fast", "--out", str(tmp_path)]
    )
    assert res.exit_code == 2 and "expected a subset" in res.output
