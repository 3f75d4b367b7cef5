"""Factories for small synthetic datasets written through lerobot's own API (LeRobot v3.0)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def make_v3_dataset(
    root: Path,
    lengths: list[int] = (30, 45, 38),  # type: ignore[assignment]
    dim: int = 4,
    fps: int = 50,
    env_state: bool = True,
    names: list[str] | None = None,
    seed: int = 0,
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
            "shape": (3,),
            "names": ["x", "y", "z"],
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
                frame["observation.environment_state"] = rng.normal(size=3).astype(np.float32)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()
    return Path(root)
