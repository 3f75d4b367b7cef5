"""Factories for small synthetic datasets written through lerobot's own API (LeRobot v3.0)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from tasks.manifest import StageManifest
    from tasks.params import Params

EPISODE_META_COLUMNS = (
    "episode_index",
    "length",
    "tasks",
    "data/chunk_index",
    "data/file_index",
    "dataset_from_index",
    "dataset_to_index",
)
"""The columns of a v3.0 dataset's ``meta/episodes`` table that hand-written datasets fill in."""


def make_v3_dataset(
    root: Path,
    lengths: Sequence[int] = (30, 45, 38),
    dim: int = 4,
    fps: int = 50,
    env_state: bool = True,
    names: list[str] | None = None,
    seed: int = 0,
    env_dim: int = 3,
) -> Path:
    """Write a tiny state-only LeRobot v3.0 dataset with smooth random trajectories; return its root."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    names = names or [f"joint_{i}" for i in range(dim - 1)] + ["gripper"]
    features = {
        "observation.state": {"dtype": "float32", "shape": (dim,), "names": names},
        "action": {"dtype": "float32", "shape": (dim,), "names": names},
    }
    if env_state:
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (env_dim,),
            "names": ["x", "y", "z"] if env_dim == 3 else [f"env_{i}" for i in range(env_dim)],
        }
    ds = LeRobotDataset.create(
        repo_id="test/synthetic", fps=fps, features=features, root=root, use_videos=False
    )
    rng = np.random.default_rng(seed)
    for length in lengths:
        q = np.cumsum(rng.normal(scale=0.02, size=(length + 1, dim)), axis=0).astype(np.float32)
        for t in range(length):
            frame = {"observation.state": q[t], "action": q[t + 1], "task": "synthetic task"}
            if env_state:
                frame["observation.environment_state"] = rng.normal(size=env_dim).astype(np.float32)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return Path(root)


# -- running stages the way every entry point does (tasks.contract.run_stage) --------------------------
def run(
    stage: str, out: Path, params: Params | None = None, episodes: list[int] | None = None, **inputs: Any
) -> StageManifest:
    """Run ``stage`` through the contract into ``out``; return its manifest."""
    from tasks.contract import run_stage
    from tasks.params import Params

    p = params if params is not None else Params()
    manifest = run_stage(stage, dict(inputs), p, out, episodes).manifest
    assert manifest is not None, f"{stage}: the contract returned no manifest"
    return manifest


def params_with(**sections: Any) -> Params:
    """``Params`` with the given sections replaced (``params_with(propagate=PropagateParams(rho=0.1))``)."""
    from tasks.params import Params

    return Params().model_copy(update=sections)


def sample_stage(out: Path, sp: Any) -> StageManifest:
    return run("sample", out, params_with(sample=sp))


def tracks_stage(
    dataset: Path, out: Path, tp: Any, episodes: list[int] | None = None, keyframes: Path | None = None
) -> StageManifest:
    return run("tracks", out, params_with(tracks=tp), episodes, dataset=dataset, keyframes=keyframes)


def relations_stage(dataset: Path, tracks: Path | None, out: Path, rp: Any) -> StageManifest:
    return run("relations", out, params_with(relations=rp), dataset=dataset, tracks=tracks)


def seed_stage(
    dataset: Path,
    relations: Path | None,
    out: Path,
    sp: Any,
    gp: Any = None,
    episodes: list[int] | None = None,
) -> StageManifest:
    from tasks.params import GripperParams

    sections = {"seed_labels": sp, "gripper": gp if gp is not None else GripperParams()}
    return run("seed_labels", out, params_with(**sections), episodes, dataset=dataset, relations=relations)


def propagate_stage(
    dataset: Path, seed_labels: Path, out: Path, pp: Any = None, episodes: list[int] | None = None
) -> StageManifest:
    from tasks.params import PropagateParams

    return run(
        "propagate",
        out,
        params_with(propagate=pp or PropagateParams()),
        episodes,
        dataset=dataset,
        seed_labels=seed_labels,
    )


def frame_labels(lengths: list[int], precision: tuple[int, int] = (20, 40)) -> dict[str, list[Any]]:
    """``frame_labels`` columns for episodes of ``lengths``: precision on frames ``[precision[0],
    precision[1])`` of every episode, casual elsewhere, nothing forced."""
    rows: dict[str, list[Any]] = {"episode_index": [], "frame_index": [], "label": [], "forced": []}
    for e, n in enumerate(lengths):
        for t in range(n):
            rows["episode_index"].append(e)
            rows["frame_index"].append(t)
            rows["label"].append("precision" if precision[0] <= t < precision[1] else "casual")
            rows["forced"].append(False)
    return rows


TINY_EVALUATE: dict[str, Any] = {
    "dim_model": 16,
    "dim_feedforward": 32,
    "n_heads": 2,
    "n_encoder_layers": 1,
    "batch_size": 4,
    "chunk_size": 8,
    "steps": 3,
    "rollouts": 2,
    "max_steps": 40,
    "entropy_samples": 3,
    "entropy_pool": 2,
}
"""``evaluate`` parameters of a toy ACT (seconds to train and roll out on a CPU)."""


TINY_ACT_TRAIN: tuple[str, ...] = (
    "--policy.device=cpu",
    "--policy.dim_model=32",
    "--policy.dim_feedforward=64",
    "--policy.n_heads=2",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.latent_dim=8",
    "--steps=2",
    "--batch_size=2",
    "--num_workers=0",
    "--wandb.enable=false",
    "--save_checkpoint=false",
    "--eval_freq=0",
)
"""``lerobot-train`` flags of a tiny image ACT for two CPU steps, nothing saved (appended to the command
espada prints, which itself turns pushing off and, offline, the pretrained backbone)."""


def espada_stage(stage: str, **options: object) -> Any:
    """``espada stage STAGE --key value ...`` in this process, through typer's test runner (its
    ``Result``); an option's underscores are dashes (``seed_labels=`` is ``--seed-labels``)."""
    from typer.testing import CliRunner

    from flows.cli import app

    args = ["stage", stage]
    for key, value in options.items():
        args += [f"--{key.replace('_', '-')}", str(value)]
    return CliRunner().invoke(app, args)


def make_noise_video_dataset(
    root: Path, repo_id: str, lengths: Sequence[int], seed: int, camera: str = "observation.images.top"
) -> tuple[Path, Path]:
    """A v3.0 dataset written by stock lerobot whose camera frames are noise (every frame differs), all
    episodes in one MP4, with frame labels precision on frames 6-12: ``(root/raw, root/labels)``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from tasks.schemas import write_table

    features = {
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a", "b"]},
        camera: {"dtype": "video", "shape": (32, 48, 3), "names": ["height", "width", "channels"]},
    }
    ds = LeRobotDataset.create(repo_id, fps=50, features=features, root=root / "raw", use_videos=True)
    rng = np.random.default_rng(seed)
    for n in lengths:
        for t in range(n):
            ds.add_frame(
                {
                    "observation.state": np.array([t, 0], np.float32),
                    "action": np.array([t + 1, 0], np.float32),
                    camera: rng.integers(0, 256, (32, 48, 3), dtype=np.uint8),
                    "task": "video task",
                }
            )
        ds.save_episode()
    ds.finalize()
    write_table(
        frame_labels(list(lengths), (6, 12)), root / "labels" / "frame_labels.parquet", "frame_labels"
    )
    return root / "raw", root / "labels"
